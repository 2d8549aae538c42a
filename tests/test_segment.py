"""The `segment` stage end to end: tiling, per-tile units, stitching, outputs, resume, workers, errors.

Stitching is checked with an oracle predictor (ground truth renumbered per tile); the network
path with a small randomly initialised model when ``orchard_yield.nn.inference`` exists."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from test_stitch import OraclePredictor, canonical, make_scene
from typer.testing import CliRunner

from orchard_yield.cli import app
from orchard_yield.cloud import PointCloud
from orchard_yield.errors import InputError
from orchard_yield.io import read_cloud, write_cloud
from orchard_yield.labels import CLASS_COLORS, LAS_CLASSIFICATION
from orchard_yield.stages.segment import SegmentOptions, run_segment
from orchard_yield.stages.tile import TileOptions

HAS_NN = importlib.util.find_spec("orchard_yield.nn.inference") is not None
OUTPUTS = ("labeled.ply", "labeled.laz", "instances.parquet", "preview_semantic.ply", "preview_instances.ply")
TILES = TileOptions(tile_size=2.0, overlap=0.5)


def scene_file(tmp: Path) -> tuple[Path, PointCloud]:
    """The scene with one NaN point (dropped by `tile`, still one row of the labeled output)."""
    c = make_scene()
    xyz = c.xyz.copy()
    xyz[5] = np.nan
    c = PointCloud(xyz + [360000.0, 5600010.0, 100.0], np.zeros(3), c.rgb, dict(c.fields))  # UTM-like
    path = tmp / "scene.ply"
    write_cloud(path, c)
    return path, c


class FailingOracle(OraclePredictor):
    """The oracle that dies on a tile with more than ``limit`` points (an interrupted run)."""

    def __init__(self, limit: int) -> None:
        self.limit = limit

    def __call__(self, xyz_local, rgb, ground_z=None):
        if len(xyz_local) > self.limit:
            raise KeyboardInterrupt
        return super().__call__(xyz_local, rgb, ground_z)


@pytest.fixture(scope="module")
def segmented(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("seg")
    path, cloud = scene_file(tmp)
    ws = tmp / "ws"
    plan = run_segment(ws, SegmentOptions(), cloud=path, tile_options=TILES, predictor=OraclePredictor())
    assert plan.run
    return ws, cloud, path


def test_outputs_every_point_in_input_order_with_stitched_labels(segmented) -> None:
    ws, cloud, _ = segmented
    d = ws / "segment"
    for name in OUTPUTS + ("manifest.json",):
        assert (d / name).exists(), name
    out = read_cloud(d / "labeled.ply")
    n = len(cloud)
    assert len(out) == n
    a, b = out.absolute, cloud.absolute
    ok = np.all(np.isfinite(b), axis=1)
    assert not ok[5] and ok.sum() == n - 1
    assert np.allclose(a[ok], b[ok], atol=1e-6) and np.all(np.isnan(a[5]))
    f = out.fields
    gt = {k: v.copy() for k, v in cloud.fields.items()}
    for k in gt:
        gt[k][5] = 0  # the dropped point has no prediction
    assert f["semantic"][5] == 0 and f["instance"][5] == 0 and f["confidence"][5] == 0
    assert np.array_equal(f["semantic"], gt["semantic"])
    assert np.array_equal(f["instance"], canonical(gt["instance"]))
    # trees come from the delineation along the rows (numbered by row, then along it): the same trees
    assert np.array_equal(canonical(f["tree"]), canonical(gt["tree"]))
    assert f["confidence"].dtype == np.float32
    m = json.loads((d / "manifest.json").read_text())
    assert m["counts"]["trees"] == 10 and m["counts"]["merged_instances"] > 10 and m["counts"]["tiles"] >= 6
    assert m["extra"]["points_per_s"] > 0 and set(m["extra"]["phases"]) >= {
        "load",
        "network",
        "stitching",
        "write",
    }


def test_stitched_equals_untiled_through_the_stage(segmented, tmp_path) -> None:
    ws, cloud, path = segmented
    ws1 = tmp_path / "ws1"
    run_segment(ws1, SegmentOptions(), cloud=path, tile_options=TileOptions(tile_size=50.0, overlap=0.5),
                predictor=OraclePredictor())  # fmt: skip
    assert len(pd.read_parquet(ws1 / "tile" / "tiles.parquet")) == 1
    tiled = read_cloud(ws / "segment" / "labeled.ply").fields
    whole = read_cloud(ws1 / "segment" / "labeled.ply").fields
    for k in ("semantic", "instance", "tree"):
        assert np.array_equal(tiled[k], whole[k]), k
    assert (ws / "segment" / "instances.parquet").read_bytes() == (
        ws1 / "segment" / "instances.parquet"
    ).read_bytes()


def test_tile_borders_through_trees_give_the_per_tree_counts_of_no_border(segmented, tmp_path) -> None:
    """2 m tiles put a border through every tree (trees at x = 1..5, rows at y = 0 and 2); one 50 m tile
    cuts nothing: the per-tree counts, positions and rows are the same."""
    from orchard_yield.stages.count import run_count

    ws, cloud, path = segmented
    ws1 = tmp_path / "whole"
    run_segment(ws1, SegmentOptions(), cloud=path, tile_options=TileOptions(tile_size=50.0, overlap=0.5),
                predictor=OraclePredictor())  # fmt: skip
    tables = []
    for w in (ws, ws1):
        run_count(w)
        tables.append(pd.read_csv(w / "count" / "per_tree.csv"))
    a, b = tables
    assert len(a) == 10 and a["row"].nunique() == 2
    for col in ("tree_id", "row", "n_fruits", "n_fruits_low", "n_fruits_high", "tree_source"):
        assert a[col].tolist() == b[col].tolist(), col
    assert np.allclose(a[["x", "y"]], b[["x", "y"]], atol=1e-6)
    assert (a["n_fruits"] == 10).all()  # every apple of the scene on its own tree
    for name in ("trees.parquet", "rows.parquet"):
        assert (ws / "segment" / name).read_bytes() == (ws1 / "segment" / name).read_bytes()


def test_tree_map_fixes_the_trees_and_their_ids(segmented, tmp_path) -> None:
    from orchard_yield.stages.count import run_count

    ws, cloud, path = segmented
    off = np.array([360000.0, 5600010.0])
    ids = [501, 502, 503, 504, 505, 601, 602, 603, 604, 605]
    xy = [(x, y) for y in (0.0, 2.0) for x in (1.0, 2.0, 3.0, 4.0, 5.0)]
    tm = tmp_path / "trees.csv"
    tm.write_text("x,y,tree_id\n" + "".join(f"{x + off[0] + 0.03},{y + off[1] - 0.02},{i}\n" for (x, y), i in zip(xy, ids)))
    w = tmp_path / "mapped"
    run_segment(w, SegmentOptions(tree_map=str(tm)), cloud=path, tile_options=TILES, predictor=OraclePredictor())
    run_count(w)
    pt = pd.read_csv(w / "count" / "per_tree.csv")
    assert sorted(pt["tree_id"]) == ids and (pt["tree_source"] == "map").all()
    assert (pt["n_fruits"] == 10).all()
    lab = read_cloud(w / "segment" / "labeled.ply").fields["tree"]
    assert set(np.unique(lab[lab > 0]).tolist()) == set(ids)  # the labeled cloud carries the map's ids
    m = json.loads((w / "segment" / "manifest.json").read_text())
    assert "tree_map" in m["inputs"]


def test_bad_tree_map_is_one_line_exit_2(segmented, tmp_path) -> None:
    """In process (a real process on the same exit path: test_malformed::test_real_subprocess_prints_no_traceback)."""
    ws, *_ = segmented
    before = (ws / "segment" / "manifest.json").read_bytes()
    r = CliRunner()
    for text, msg in (("x,y,tree_id\n1,2,7\n3,4,7\n", "duplicate tree_id 7"), ("x,y\n0,0\n", "none of its 1 trees")):
        bad = tmp_path / "map.csv"
        bad.write_text(text)
        res = r.invoke(app, ["segment", "-w", str(ws), "--tree-map", str(bad)])
        out = " ".join(res.output.split())  # rich wraps long lines
        assert res.exit_code == 2 and msg in out and "Traceback" not in out, res.output
    res = r.invoke(app, ["segment", "-w", str(ws), "--tree-map", str(tmp_path / "nope.csv")])
    assert res.exit_code == 2 and "does not exist" in " ".join(res.output.split())
    assert (ws / "segment" / "manifest.json").read_bytes() == before


def test_laz_and_instances_table(segmented) -> None:
    import laspy

    ws, cloud, _ = segmented
    d = ws / "segment"
    ply = read_cloud(d / "labeled.ply")
    las = laspy.read(d / "labeled.laz")
    assert len(las.points) == len(ply)
    for k in ("semantic", "instance", "tree"):
        assert np.array_equal(np.asarray(las[k]), ply.fields[k])
    ok = np.isfinite(ply.xyz[:, 0])
    assert np.allclose(np.stack([las.x, las.y, las.z], axis=1)[ok], ply.absolute[ok], atol=2e-4)
    assert np.array_equal(
        np.asarray(las.classification), [LAS_CLASSIFICATION[s] for s in ply.fields["semantic"]]
    )
    df = pd.read_parquet(d / "instances.parquet")
    assert list(df.columns[:4]) == ["id", "kind", "tree_id", "points"]
    assert df["id"].tolist() == sorted(df["id"]) and df["id"].is_unique
    apples, trunks = df[df.kind == "apple"], df[df.kind == "trunk"]
    assert len(trunks) == 10 and len(apples) == 100
    # apples were 8 cm spheres; each trunk and its apples share one tree
    assert np.allclose(apples["diameter"], 0.08, atol=0.005)
    assert trunks["diameter"].isna().all()
    assert sorted(trunks["tree_id"]) == list(range(1, 11))
    assert apples.groupby("tree_id").size().tolist() == [10] * 10
    inst = ply.fields["instance"]
    row = df.iloc[0]
    pts = ply.absolute[inst == row["id"]]
    assert row["points"] == len(pts) and np.allclose([row.cx, row.cy, row.cz], pts.mean(axis=0))
    assert np.isclose(row.xmin, pts[:, 0].min()) and np.isclose(row.zmax, pts[:, 2].max())


def test_previews_open_as_coloured_ply(segmented) -> None:
    ws, _, _ = segmented
    d = ws / "segment"
    assert (d / "preview_semantic.ply").read_bytes()[:60].startswith(b"ply\nformat binary_little_endian 1.0")
    sem = read_cloud(d / "preview_semantic.ply")
    ins = read_cloud(d / "preview_instances.ply")
    assert sem.rgb is not None and len(sem) == len(ins) > 0
    assert np.array_equal(sem.rgb, CLASS_COLORS[sem.fields["semantic"]])
    has = ins.fields["instance"] > 0
    assert np.all(ins.rgb[~has] == 200) and len(np.unique(ins.rgb[has], axis=0)) > 50


def test_up_to_date_then_resume_after_interruption(segmented, tmp_path) -> None:
    ws, cloud, path = segmented
    again = run_segment(ws, SegmentOptions(), predictor=OraclePredictor())
    assert not again.run and again.reason == "up to date"
    ref = {n: (ws / "segment" / n).read_bytes() for n in OUTPUTS}
    ws2 = tmp_path / "ws2"
    with pytest.raises(KeyboardInterrupt):
        run_segment(ws2, SegmentOptions(), cloud=path, tile_options=TILES, predictor=FailingOracle(5000))
    units = list((ws2 / "segment" / ".work").glob("*/units/*.npz"))
    assert units and not (ws2 / "segment" / "manifest.json").exists()
    plan = run_segment(ws2, SegmentOptions(), predictor=OraclePredictor())
    assert plan.reason == "resuming an interrupted run"
    events = [json.loads(x) for x in (ws2 / "logs" / "segment.jsonl").read_text().splitlines()]
    assert sum(e["event"] == "skip_unit" for e in events) == len(units)
    for n in OUTPUTS:
        assert (ws2 / "segment" / n).read_bytes() == ref[n], n
    assert not (ws2 / "segment" / ".work").exists()


def test_workers_give_identical_bytes(segmented, tmp_path) -> None:
    ws, _, path = segmented
    ws2 = tmp_path / "ws2"
    run_segment(ws2, SegmentOptions(workers=2), cloud=path, tile_options=TILES, predictor=OraclePredictor())
    for n in OUTPUTS:
        assert (ws2 / "segment" / n).read_bytes() == (ws / "segment" / n).read_bytes(), n


class BrokenOracle(OraclePredictor):
    """The oracle that raises (a bad tile, a worker error) on tiles with more than ``limit`` points."""

    def __init__(self, limit: int) -> None:
        self.limit = limit

    def __call__(self, xyz_local, rgb, ground_z=None):
        if len(xyz_local) > self.limit:
            raise ValueError("this tile is broken")
        return super().__call__(xyz_local, rgb, ground_z)


def test_dask_failing_tile_fails_alone_and_is_retried(segmented, tmp_path) -> None:
    from distributed import Client, LocalCluster

    from orchard_yield.errors import ProcessingError

    ws, _, path = segmented
    ws2 = tmp_path / "ws2"
    with LocalCluster(n_workers=2, threads_per_worker=1, processes=False, dashboard_address=None) as cluster, \
            Client(cluster) as client:  # fmt: skip
        import pandas as pd

        tiles = pd.read_parquet(ws / "tile" / "tiles.parquet")
        sizes = sorted(int(n) for n in tiles["points"])
        limit = sizes[-2]  # the largest tile fails
        n_fail = sum(n > limit for n in sizes)
        with pytest.raises(ProcessingError, match=rf"{n_fail} of {len(sizes)} tiles failed on the cluster.*broken"):
            run_segment(ws2, SegmentOptions(), cloud=path, tile_options=TILES, predictor=BrokenOracle(limit),
                        executor=client.get_executor())  # fmt: skip
        units = sorted((ws2 / "segment" / ".work").glob("*/units/*.npz"))
        assert len(units) == len(sizes) - n_fail and not (ws2 / "segment" / "manifest.json").exists()
        kept = {u.name: u.read_bytes() for u in units}
        plan = run_segment(ws2, SegmentOptions(), predictor=OraclePredictor(), executor=client.get_executor())
    assert plan.reason == "resuming an interrupted run"
    events = [json.loads(x) for x in (ws2 / "logs" / "segment.jsonl").read_text().splitlines()]
    assert sum(e["event"] == "skip_unit" for e in events) == len(kept)
    assert sum(e["event"] == "unit" for e in events) == len(sizes)  # the first run's units + the retried ones
    for n in OUTPUTS:
        assert (ws2 / "segment" / n).read_bytes() == (ws / "segment" / n).read_bytes(), n


def test_bad_input_is_one_line_and_exit_2(tmp_path) -> None:
    r = CliRunner()
    empty = tmp_path / "empty"
    empty.mkdir()
    res = r.invoke(app, ["segment", "-w", str(empty), "--device", "cpu"])
    assert res.exit_code == 2 and "no tiles" in res.output and "Traceback" not in res.output
    res = r.invoke(app, ["segment", "-w", str(tmp_path / "nope")])
    assert res.exit_code == 2 and "does not exist" in res.output
    res = r.invoke(app, ["segment", "-w", str(empty), "--workers", "0"])
    assert res.exit_code == 2 and "--workers" in res.output
    with pytest.raises(InputError, match="no tiles"):
        run_segment(empty, SegmentOptions(), predictor=OraclePredictor())


@pytest.fixture(scope="module")
def tiled_ws(tmp_path_factory, segmented):
    """A workspace with tiles only (copied from the segmented one)."""
    import shutil

    ws, _, _ = segmented
    dst = tmp_path_factory.mktemp("tiled") / "ws"
    dst.mkdir()
    shutil.copy(ws / "workspace.json", dst / "workspace.json")
    shutil.copytree(ws / "tile", dst / "tile")
    return dst


def test_bad_model_files_exit_2(tiled_ws, tmp_path) -> None:
    r = CliRunner()
    res = r.invoke(
        app, ["segment", "-w", str(tiled_ws), "--model", str(tmp_path / "missing.pt"), "--device", "cpu"]
    )
    assert res.exit_code == 2 and "missing.pt" in res.output and "does not exist" in res.output
    if not HAS_NN:
        pytest.skip("orchard_yield.nn.inference not built yet")
    foreign = tmp_path / "foreign.pt"
    foreign.write_bytes(b"PK\x03\x04 this is not a model" * 50)
    res = r.invoke(app, ["segment", "-w", str(tiled_ws), "--model", str(foreign), "--device", "cpu"])
    assert res.exit_code == 2 and "Traceback" not in res.output and len(res.output.strip().splitlines()) == 1
    model = _small_model(tmp_path / "m.pt")
    trunc = tmp_path / "trunc.pt"
    trunc.write_bytes(model.read_bytes()[: model.stat().st_size // 2])
    res = r.invoke(app, ["segment", "-w", str(tiled_ws), "--model", str(trunc), "--device", "cpu"])
    assert res.exit_code == 2 and "truncated" in res.output and "Traceback" not in res.output
    import torch

    obj = torch.load(model, weights_only=True)
    obj["classes"] = ["void", "ground", "leaf"]
    other = tmp_path / "other.pt"
    torch.save(obj, other)
    res = r.invoke(app, ["segment", "-w", str(tiled_ws), "--model", str(other), "--device", "cpu"])
    assert res.exit_code == 2 and "classes" in res.output and "Traceback" not in res.output
    assert not (tiled_ws / "segment" / "manifest.json").exists()


def _small_model(path: Path) -> Path:
    """A small randomly initialised model saved with the nn package's own ``save_model``."""
    import torch

    from orchard_yield.nn.config import ModelConfig
    from orchard_yield.nn.inference import save_model
    from orchard_yield.nn.model import HAPT3D

    torch.manual_seed(0)
    cfg = ModelConfig(width=0.25, voxel_size=0.03)
    save_model(path, HAPT3D(cfg), cfg, extra={"note": "random init for tests"})
    return path


def _network_run(tmp_path: Path) -> tuple[Path, Path, Path, PointCloud]:
    """Tile and segment a 6000-point scene with the small model through the CLI."""
    c = make_scene()
    keep = np.random.default_rng(0).permutation(len(c))[:6000]
    small = c.subset(np.sort(keep))
    path = tmp_path / "small.ply"
    write_cloud(path, small)
    model = _small_model(tmp_path / "m.pt")
    ws = tmp_path / "ws"
    r = CliRunner()
    res = r.invoke(app, ["tile", str(path), "-w", str(ws), "--tile-size", "2", "--overlap", "0.5"])
    assert res.exit_code == 0, res.output
    res = r.invoke(app, ["segment", "-w", str(ws), "--model", str(model), "--device", "cpu"])
    assert res.exit_code == 0, res.output
    return path, model, ws, small


@pytest.mark.skipif(not HAS_NN, reason="orchard_yield.nn.inference not built yet")
def test_network_end_to_end(tmp_path) -> None:
    _, _, ws, small = _network_run(tmp_path)
    assert json.loads((ws / "segment" / "manifest.json").read_text())["extra"]["points_per_s"] > 0
    out = read_cloud(ws / "segment" / "labeled.ply")
    assert len(out) == len(small)
    assert np.allclose(out.absolute, small.absolute, atol=1e-9)
    assert set(np.unique(out.fields["semantic"]).tolist()) <= {1, 2, 3, 4, 5}
    assert np.all((out.fields["confidence"] > 0) & (out.fields["confidence"] <= 1))
    df = pd.read_parquet(ws / "segment" / "instances.parquet")
    assert set(df["kind"]) <= {"apple", "trunk"}


@pytest.mark.skipif(not HAS_NN, reason="orchard_yield.nn.inference not built yet")
def test_precision_and_views_are_options_with_their_own_keys(tmp_path) -> None:
    _, model, ws, small = _network_run(tmp_path)
    m32 = json.loads((ws / "segment" / "manifest.json").read_text())
    # float32 and one view keep the keys of older workspaces
    assert "precision" not in json.dumps(m32["options"]) and "views" not in json.dumps(m32["options"])
    res = CliRunner().invoke(app, ["segment", "-w", str(ws), "--model", str(model), "--device", "cpu",
                                   "--precision", "bfloat16"])  # fmt: skip
    assert res.exit_code == 0, res.output
    m16 = json.loads((ws / "segment" / "manifest.json").read_text())
    assert m16["options"]["precision"] == "bfloat16" and m16["key"] != m32["key"]  # reran, not "up to date"
    assert m16["extra"]["precision"] == "bfloat16" and m32["extra"]["precision"] == "float32"  # what the network ran
    out = read_cloud(ws / "segment" / "labeled.ply")
    assert len(out) == len(small) and set(np.unique(out.fields["semantic"]).tolist()) <= {1, 2, 3, 4, 5}
    bad = CliRunner().invoke(app, ["segment", "-w", str(ws), "--precision", "half"])
    assert bad.exit_code == 2 and "precision" in bad.output and "Traceback" not in bad.output

    # test-time augmentation (docs/model-card.md): its own key, recorded with what ran
    res = CliRunner().invoke(app, ["segment", "-w", str(ws), "--model", str(model), "--device", "cpu", "--views", "2"])
    assert res.exit_code == 0, res.output
    mv = json.loads((ws / "segment" / "manifest.json").read_text())
    assert mv["options"]["views"] == 2 and mv["extra"]["views"] == 2 and mv["key"] not in (m32["key"], m16["key"])
    assert len(read_cloud(ws / "segment" / "labeled.ply")) == len(small)
    for views in ("0", "17"):
        bad = CliRunner().invoke(app, ["segment", "-w", str(ws), "--views", views])
        assert bad.exit_code == 2 and "views" in bad.output and "Traceback" not in bad.output, bad.output


@pytest.mark.slow  # two spawned workers each import torch and JIT-compile the clustering (~30 s here)
@pytest.mark.skipif(not HAS_NN, reason="orchard_yield.nn.inference not built yet")
def test_network_workers_give_identical_bytes(tmp_path) -> None:
    path, model, ws, _ = _network_run(tmp_path)
    ws2 = tmp_path / "ws2"
    run_segment(
        ws2, SegmentOptions(model=str(model), device="cpu", workers=2), cloud=path, tile_options=TILES
    )
    for n in OUTPUTS:
        assert (ws2 / "segment" / n).read_bytes() == (ws / "segment" / n).read_bytes(), n
