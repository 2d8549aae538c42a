"""Split evaluation over HOPS-layout tiles: accumulation per sensor, Table III output, JSON and CSV."""

from __future__ import annotations

import csv
import json

import numpy as np
import pytest

from orchard_yield.cloud import PointCloud
from orchard_yield.errors import InputError
from orchard_yield.io.hops import write_tile
from orchard_yield.labels import APPLE, CANOPY, GROUND, POLE, TRUNK, VOID
from orchard_yield.training.evaluate import evaluate_split, report_csv, results_table, write_report


def _tile(seed: int) -> PointCloud:
    """A small labelled tile: ground, canopy, pole, void, 2 trees (trunk + 3 apples each)."""
    rng = np.random.default_rng(seed)
    sem, inst, tree = [], [], []

    def add(n, s, i=0, t=0):
        sem.extend([s] * n)
        inst.extend([i] * n)
        tree.extend([t] * n)

    add(40, GROUND)
    add(50, CANOPY)
    add(10, POLE)
    add(5, VOID)
    nid = 300  # ids above 255 stay intact
    for t in (1, 2):
        add(12, TRUNK, nid, t)
        nid += 1
        for _ in range(3):
            add(6, APPLE, nid, t)
            nid += 1
    n = len(sem)
    xyz = rng.uniform(0, 3, (n, 3))
    rgb = rng.integers(0, 256, (n, 3), dtype=np.uint8)
    return PointCloud(xyz, np.zeros(3), rgb, {"semantic": sem, "instance": inst, "tree": tree})


@pytest.fixture()
def root(tmp_path):
    tiles = {}
    for sensor, k in (("TLS", 2), ("UAV", 1)):
        for j in range(k):
            c = _tile(len(tiles))
            p = tmp_path / "test" / sensor / f"tile_{j:02d}.ply"
            write_tile(p, c)
            tiles[(sensor, p.name)] = c
    return tmp_path, tiles


def oracle(tiles):
    """A predictor that looks the tile up by its coordinates and returns its ground truth."""
    by_key = {c.xyz[:, 0].astype(np.float32).tobytes(): c for c in tiles.values()}

    def predict(cloud):
        assert not cloud.fields, "labels must be stripped before prediction"
        gt = by_key[cloud.xyz[:, 0].astype(np.float32).tobytes()]
        return gt.fields["semantic"], gt.fields["instance"] + 7, gt.fields["tree"] * 3

    return predict


def test_oracle_scores_one_everywhere(root, tmp_path):
    data, tiles = root
    rep = evaluate_split(data, "test", predictor=oracle(tiles))
    assert list(rep.per_sensor) == ["TLS", "UAV"]
    assert rep.per_sensor["TLS"].n_tiles == 2 and rep.per_sensor["UAV"].n_tiles == 1
    for m in rep.per_sensor.values():
        assert m.miou == pytest.approx(1.0) and m.pq == pytest.approx(1.0) and m.pq_tree == pytest.approx(1.0)
    assert rep.average == {"miou": pytest.approx(1.0), "mpq": pytest.approx(1.0)}
    assert len(rep.tiles) == 3


def test_degraded_prediction_and_outputs(root, tmp_path):
    data, tiles = root
    base = oracle(tiles)

    def merged_trees(cloud):
        # Every tree point in one predicted tree: each GT tree (30 pts) has IoU 30/60 = 0.5 -> no match.
        sem, inst, tree = base(cloud)
        return sem, inst, np.where(tree > 0, 1, 0)

    rep = evaluate_split(data, "test", sensors=["tls"], predictor=merged_trees, model_name="merged")
    m = rep.per_sensor["TLS"]
    assert list(rep.per_sensor) == ["TLS"]
    assert m.pq_tree == 0.0 and m.pq == pytest.approx(1.0) and m.mpq == pytest.approx(0.5)
    assert m.counts["tree"] == {"tp": 0, "fp": 2, "fn": 4, "iou_sum": 0.0}
    # Average of one sensor: mPQ = mean(PQ, PQ_T).
    assert rep.average["mpq"] == pytest.approx(0.5)

    out = tmp_path / "eval"
    paths = write_report(rep, out)
    js = json.loads(paths[0].read_text())
    assert js["per_sensor"]["TLS"]["pq_tree"] == 0.0 and js["model"] == "merged"
    rows = list(csv.DictReader(paths[1].open()))
    assert [r["sensor"] for r in rows] == ["TLS", "Average", "all"]
    assert float(rows[0]["mpq"]) == pytest.approx(0.5)
    assert float(rows[1]["mpq"]) == pytest.approx(0.5)
    assert report_csv(rep) == paths[1].read_text()  # deterministic text

    from rich.console import Console

    con = Console(record=True, width=200)
    con.print(results_table(rep))
    text = con.export_text()
    assert "TLS" in text and "PQ_T" in text and "Average" in text and "50.0" in text


def test_bad_roots_are_clear_errors(tmp_path):
    with pytest.raises(InputError, match="does not exist"):
        evaluate_split(tmp_path / "nope", "test", predictor=lambda c: None)
    (tmp_path / "test" / "TLS").mkdir(parents=True)
    with pytest.raises(InputError, match="no .ply tiles"):
        evaluate_split(tmp_path, "test", predictor=lambda c: None)


def test_missing_model_is_a_clear_cli_error(root, tmp_path):
    from typer.testing import CliRunner

    from orchard_yield.cli import app

    data, _ = root
    res = CliRunner().invoke(app, ["evaluate", "--data", str(data), "--model", str(tmp_path / "none.pt")])
    assert res.exit_code == 2
    assert "none.pt" in res.output and "Traceback" not in res.output
    # --fruit-verifier: only with --through-stages; a bad file is one line before any tile runs
    res = CliRunner().invoke(app, ["evaluate", "--data", str(data), "--fruit-verifier", str(tmp_path / "v.json")])
    assert res.exit_code == 2 and "--through-stages" in res.output
    res = CliRunner().invoke(app, ["evaluate", "--data", str(data), "--through-stages", "--work", str(tmp_path / "w"),
                                   "--fruit-verifier", str(tmp_path / "v.json")])  # fmt: skip
    assert res.exit_code == 2 and "v.json" in res.output and "Traceback" not in res.output
    assert not (tmp_path / "w").exists()


def test_cli_evaluates_a_saved_model_end_to_end(root, tmp_path):
    torch = pytest.importorskip("torch")
    from typer.testing import CliRunner

    from orchard_yield.cli import app
    from orchard_yield.nn.config import ModelConfig
    from orchard_yield.nn.inference import save_model
    from orchard_yield.nn.model import HAPT3D

    torch.manual_seed(0)
    cfg = ModelConfig(width=0.125, stem_kernel=3, voxel_size=0.2)
    save_model(tmp_path / "m.pt", HAPT3D(cfg), cfg)
    data, _ = root
    out = tmp_path / "ev"
    res = CliRunner().invoke(app, ["evaluate", "--data", str(data), "--split", "test", "--model",
                                   str(tmp_path / "m.pt"), "--out", str(out), "--device", "cpu"])
    assert res.exit_code == 0, res.output
    assert "Average" in res.output and "UAV" in res.output
    js = json.loads((out / "evaluation.json").read_text())
    assert set(js["per_sensor"]) == {"TLS", "UAV"}
    for m in js["per_sensor"].values():
        assert 0.0 <= m["miou"] <= 1.0 and 0.0 <= m["pq"] <= 1.0 and 0.0 <= m["pq_tree"] <= 1.0
    assert js["all_tiles"]["n_tiles"] == 3


# ----------------------------------------------------------------------------- through the stages
def test_through_stages_with_an_oracle_scores_perfectly(tmp_path):
    """The stitching scene (two rows of 5 trees, apples on the 8 m grid's y = 0 line) as a HOPS cloud
    without trees.csv; an oracle segmenter through tile -> segment -> count must score 1 everywhere."""
    from test_stitch import OraclePredictor, make_scene

    from orchard_yield.training.evaluate import evaluate_through_stages, staged_markdown, write_staged_report

    scene = make_scene()
    write_tile(tmp_path / "data" / "test" / "TLS" / "rows.ply", scene)
    rep = evaluate_through_stages(tmp_path / "data", tmp_path / "work", predictor=OraclePredictor())
    s = rep.per_sensor["TLS"]
    t, f = s["trees"], s["fruits"]
    assert (t["trees_true"], t["trees_predicted"], t["trees_matched"]) == (10, 10, 10)
    assert t["per_tree_mae"] == 0.0 and t["per_tree_mape"] == 0.0 and t["block_total_error"] == 0.0
    assert (f["fruits_true"], f["fruits_predicted"], f["tp"], f["tp_centre"]) == (100, 100, 100, 100)
    assert f["f1"] == 1.0 and f["false_by_cause"] == {} and f["missed_by_cause"] == {}
    assert (tmp_path / "work" / "TLS" / "rows" / "count" / "manifest.json").is_file()
    paths = write_staged_report(rep, tmp_path / "out")
    rows = list(csv.DictReader(paths[1].open()))
    assert [r["sensor"] for r in rows] == ["TLS", "all"] and float(rows[0]["fruit_f1"]) == 1.0
    md = paths[2].read_text()
    assert md == staged_markdown(rep) and "| TLS | 1 | 10 / 10 | 100 % | 100 % | 0.0 | 0 % | 100 / 100 | +0 % |" in md


def test_cli_through_stages_on_a_tiny_synth_split(tmp_path):
    """Two small synth tiles through the real stages with the shipped model: files, and numbers that
    agree with the count stage's own outputs."""
    pytest.importorskip("torch")
    import pandas as pd
    from typer.testing import CliRunner

    from orchard_yield.cli import app
    from orchard_yield.synth.generate import generate

    generate(tmp_path / "d", sensor="TLS", tiles=2, seed=7, split="test", n_points=60_000)
    out = tmp_path / "ev"
    res = CliRunner().invoke(app, ["evaluate", "--data", str(tmp_path / "d"), "--through-stages", "--out", str(out),
                                   "--device", "cpu"])  # fmt: skip
    assert res.exit_code == 0, res.output
    assert "fruit P / R / F1" in res.output
    js = json.loads((out / "evaluation_stages.json").read_text())
    s = js["per_sensor"]["TLS"]
    fruit_tables = [pd.read_parquet(p) for p in sorted((out / "stages" / "TLS").glob("*/count/fruits.parquet"))]
    counted = sum(len(t) for t in fruit_tables)  # instances
    counted_k = sum(int(t["fruit_count_k"].sum()) for t in fruit_tables)  # fruits: a merged instance counts k
    truth = sum(int(pd.read_csv(p)["apples_visible"].sum()) for p in (tmp_path / "d" / "test" / "TLS").glob("*.csv"))
    f = s["fruits"]  # a counted fruit matching a true apple of < 5 points is neither right nor wrong
    assert s["clouds"] == 2 and f["fruits_predicted"] + f["ignored_predictions"] == counted
    assert counted_k == s["trees"]["fruits_predicted"]
    assert f["fruits_true"] == truth == s["trees"]["fruits_observable"]
    assert f["tp"] + f["false"] == f["fruits_predicted"] and f["tp"] + f["missed"] == f["fruits_true"]
    assert sum(f["false_by_cause"].values()) == f["false"] and sum(f["missed_by_cause"].values()) == f["missed"]
    assert 0.2 < f["f1"] <= 1.0 and 0 < s["trees"]["tree_recall"] <= 1.0
    assert (out / "evaluation_stages.md").read_text().count("| TLS |") == 3


def test_through_stages_bad_input_is_one_line(root, tmp_path):
    from typer.testing import CliRunner

    from orchard_yield.cli import app

    data, _ = root
    (tmp_path / "afile").write_text("x")
    res = CliRunner().invoke(app, ["evaluate", "--data", str(data), "--through-stages", "--work",
                                   str(tmp_path / "afile")])  # fmt: skip
    assert res.exit_code == 2 and "is a file" in res.output and "Traceback" not in res.output
    res = CliRunner().invoke(app, ["evaluate", "--data", str(tmp_path / "none"), "--through-stages"])
    assert res.exit_code == 2 and "does not exist" in res.output


def test_cloud_truth_of_a_fruitless_tile(tmp_path) -> None:
    """A tile without a single apple (synth --random's fruitless scenes) has no true fruit, not one empty one."""
    from orchard_yield.training.evaluate import cloud_truth

    c = _tile(5)
    sem = np.asarray(c.fields["semantic"]).copy()
    inst = np.asarray(c.fields["instance"]).copy()
    inst[sem == APPLE] = 0
    sem[sem == APPLE] = CANOPY
    p = tmp_path / "fruitless.ply"
    write_tile(p, PointCloud(c.xyz, c.offset, c.rgb, {**c.fields, "semantic": sem, "instance": inst}))
    t = cloud_truth(p)
    assert len(t.fruit_ids) == 0 and t.fruit_centres.shape == (0, 3) and int(t.trees_observable.sum()) == 0
    assert len(t.trees_xy) == 2  # the two trunks are still trees
