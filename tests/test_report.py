"""The `report` command: hive-partitioned dataset, CSV per block, self-contained HTML (checked in Chromium)."""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))
from test_count import make_scene, write_segment  # noqa: E402  (the same labeled scene)


def _counted(root: Path, name: str, seed: int, calibration: bool = False) -> Path:
    from orchard_yield.stages.count import CountOptions, run_count

    xyz, fields, _, _ = make_scene(seed)
    ws = write_segment(root / name, xyz, fields)
    opts = CountOptions()
    if calibration:
        pt_hand = root / f"{name}_hand.csv"
        pd.DataFrame({"tree_id": [1, 3, 6, 8], "hand_count": [14, 12, 15, 13]}).to_csv(pt_hand, index=False)
        opts = CountOptions(calibration=str(pt_hand))
    run_count(ws, opts)
    return ws


@pytest.fixture(scope="module")
def blocks(tmp_path_factory):
    root = tmp_path_factory.mktemp("runs")
    return {
        "a1": _counted(root, "blockA_2026-07-15", 0),
        "a2": _counted(root, "blockA_2026-08-20", 1, calibration=True),
        "b": _counted(root, "blockB_2026-08-20", 2),
        "root": root,
    }


def _files(d: Path) -> dict[str, bytes]:
    return {str(p.relative_to(d)): p.read_bytes() for p in sorted(d.rglob("*")) if p.is_file()}


def test_report_dataset_csv_html_idempotent(blocks, tmp_path):
    from orchard_yield.stages.report import read_dataset, run_report

    out = tmp_path / "rep"
    html_path = run_report([blocks["a1"], blocks["a2"], blocks["b"]], out)
    parts = sorted(str(p.relative_to(out)) for p in out.glob("dataset/*/block=*/date=*/part-0.parquet"))
    assert parts == [f"dataset/{t}/block={b}/date={d}/part-0.parquet" for t in ("fruits", "trees")
                     for b, d in (("blockA", "2026-07-15"), ("blockA", "2026-08-20"), ("blockB", "2026-08-20"))]  # fmt: skip
    trees = read_dataset(out, "trees")
    pt = pd.read_parquet(blocks["a1"] / "count" / "per_tree.parquet")
    got = trees[(trees.block == "blockA") & (trees.date == "2026-07-15")].sort_values("tree_id")
    assert len(trees) == 30 and np.array_equal(got["n_fruits"].to_numpy(), pt["n_fruits"].to_numpy())
    assert np.allclose(got["x"], pt["x"], rtol=0, atol=0) and got["x"].dtype == np.float64
    csv = pd.read_csv(out / "csv" / "blockA.csv")
    assert list(csv.columns[:2]) == ["block", "date"] and sorted(csv.date.unique()) == [
        "2026-07-15",
        "2026-08-20",
    ]
    yt = pd.read_csv(out / "yield_table.csv")
    assert yt.set_index(["block", "date"]).loc[("blockB", "2026-08-20"), "trees"] == 10
    assert yt.loc[yt.calibrated, "date"].tolist() == ["2026-08-20"]
    text = html_path.read_text()
    for pid in ("blocks", "rows", "map", "sizes", "dates"):
        assert re.search(
            rf'<img class="plot" id="plot-{pid}"[^>]+src="data:image/png;base64,[A-Za-z0-9+/=]{{2000,}}"',
            text,
        )
    assert "http://" not in text and "https://" not in text and "<script" not in text  # self-contained
    assert (
        "calibrated with 4 hand-counted trees" in text
        and 'id="yield-table"' in text
        and 'id="row-table"' in text
    )
    # rerun: same bytes, no duplicated rows
    before = _files(out)
    run_report([blocks["a1"], blocks["a2"], blocks["b"]], out)
    assert _files(out) == before
    # a later run with one block/date replaces only that partition
    run_report([blocks["b"]], out)
    assert len(read_dataset(out, "trees")) == 30


def test_report_batch_yaml_rows_and_dates(blocks, tmp_path):
    from conftest import run_cli

    from orchard_yield.stages.report import read_dataset

    root = blocks["root"]
    y = root / "batch.yaml"
    y.write_text(f"""
title: "Test farm 2026"
out: rep_batch
units:
  - {{block: North, rows: [2], date: 2026-07-15, workspace: {blocks["a1"].name}}}
  - {{block: North, rows: [2], date: 2026-08-20, workspace: {blocks["a2"].name}}}
  - block: South
    date: 2026-08-21
    workspace: {blocks["b"]}
""")
    r = run_cli("report", "--batch", y)
    assert r.returncode == 0, r.stderr
    out = root / "rep_batch"
    t = read_dataset(out, "trees")
    assert set(t.loc[t.block == "North", "row"]) == {2} and len(t[t.block == "North"]) == 10
    assert set(t.loc[t.block == "South", "date"]) == {"2026-08-21"}
    text = (out / "report.html").read_text()
    assert "<title>Test farm 2026</title>" in text and 'id="date-table"' in text
    # --out overrides the file's out
    from orchard_yield.stages.report import run_report

    assert run_report(y, tmp_path / "o2") == tmp_path / "o2" / "report.html"
    assert (
        _files(tmp_path / "o2")["dataset/trees/block=South/date=2026-08-21/part-0.parquet"]
        == (out / "dataset/trees/block=South/date=2026-08-21/part-0.parquet").read_bytes()
    )


def test_report_entries_as_dicts(blocks, tmp_path):
    from orchard_yield.stages.report import Entry, read_dataset, run_report

    run_report([{"block": "N", "date": "2026-09-01", "workspace": blocks["a1"], "rows": [1]},
                Entry("S", "2026-09-02", blocks["b"])], tmp_path / "r")  # fmt: skip
    t = read_dataset(tmp_path / "r", "trees")
    assert sorted(map(tuple, t[["block", "date"]].drop_duplicates().astype(str).values)) == [
        ("N", "2026-09-01"), ("S", "2026-09-02")]  # fmt: skip
    assert set(t.loc[t.block == "N", "row"]) == {1}


def test_report_single_workspace_is_a_stage(blocks):
    from orchard_yield.runtime.workspace import Workspace
    from orchard_yield.stages.report import run_report

    ws = blocks["b"]
    p = run_report(ws)
    assert p == ws / "report" / "report.html" and p.exists()
    m = Workspace(ws).manifest("report")
    assert m and m["counts"]["trees"] == 10
    key = m["key"]
    run_report([ws])  # up to date: skipped, same manifest
    assert Workspace(ws).manifest("report")["key"] == key


def test_a_block_without_rows_is_flagged_in_count_and_report(blocks, tmp_path):
    """A forest-like cloud (trunks and crowns anywhere, no alleys): count's summary says the trees do not
    stand in rows, with the one line, and the report shows it; an orchard block says nothing."""
    from orchard_yield.labels import CANOPY, GROUND, TRUNK
    from orchard_yield.stages.count import run_count
    from orchard_yield.stages.report import run_report

    rng = np.random.default_rng(0)
    parts, sem, inst = [], [], []
    for k, (x, y) in enumerate(rng.uniform(0, 30, (120, 2))):
        a, z = rng.uniform(0, 2 * np.pi, 300), rng.uniform(0, 1.5, 300)
        parts += [np.c_[x + 0.1 * np.cos(a), y + 0.1 * np.sin(a), z], [x, y, 4.0] + rng.normal(0, 1, (600, 3)) * [1.2, 1.2, 1.0]]
        sem += [np.full(300, TRUNK), np.full(600, CANOPY)]
        inst += [np.full(300, 10 + k), np.zeros(600, int)]
    parts.append(np.c_[rng.uniform(0, 30, (4000, 2)), rng.normal(0, 0.02, 4000)])
    sem.append(np.full(4000, GROUND))
    inst.append(np.zeros(4000, int))
    fields = {"semantic": np.concatenate(sem).astype(np.int32), "instance": np.concatenate(inst).astype(np.int32)}
    ws = write_segment(tmp_path / "forest", np.concatenate(parts), fields)
    run_count(ws)
    s = json.loads((ws / "count" / "summary.json").read_text())
    assert s["stands_in_rows"] is False and s["in_rows"] < 0.65 and s["open_alleys"] < 0.2, s
    assert "do not stand in rows" in s["layout_note"]
    assert "trees not in rows" in run_report(ws).read_text()
    s = json.loads((blocks["a1"] / "count" / "summary.json").read_text())
    assert s["stands_in_rows"] is None and s["layout_note"] is None  # two rows: too few to tell


def test_report_bad_input_one_line(blocks, tmp_path):
    from conftest import run_cli

    empty = tmp_path / "empty"
    empty.mkdir()
    (empty / "workspace.json").write_text('{"format": 1}')
    cases = [
        (["report", empty, "--out", tmp_path / "o"], "no finished 'count' stage"),
        (["report"], "nothing to report"),
        (["report", blocks["a1"], blocks["b"]], "--out"),
    ]
    bad = tmp_path / "bad.yaml"
    for text, msg in [("units: [a, b\n", "not valid YAML"), ("title: x\n", "'units': field required"),
                      ("units:\n  - {block: A, date: 2026-13-45, workspace: x}\n", "line 2: 'units.0.date': date"),
                      ("units:\n  - {block: 'A/B', date: 2026-01-01, workspace: x}\n", "block name"),
                      ("units:\n  - {block: A, rows: [0], date: 2026-01-01, workspace: x}\n", "rows must be")]:  # fmt: skip
        p = tmp_path / f"b{len(cases)}.yaml"
        p.write_text(text)
        cases.append((["report", "--batch", p, "--out", tmp_path / "o"], msg))
    dup = tmp_path / "dup.yaml"
    dup.write_text(f"units:\n  - {{block: A, date: 2026-01-01, workspace: {blocks['a1']}}}\n"
                   f"  - {{block: A, date: 2026-01-01, workspace: {blocks['b']}}}\n")  # fmt: skip
    cases.append((["report", "--batch", dup, "--out", tmp_path / "o"], "listed twice"))
    bad.write_text(f"units:\n  - {{block: A, rows: [7], date: 2026-01-01, workspace: {blocks['a1']}}}\n")
    cases.append((["report", "--batch", bad, "--out", tmp_path / "o"], "no row(s) [7]"))
    for args, msg in cases:
        r = run_cli(*args)
        assert r.returncode == 2, (args, r.stderr)
        assert msg in r.stderr and "Traceback" not in r.stderr, (args, r.stderr)


def _chromium() -> str | None:
    for name in ("chromium", "chromium-browser", "google-chrome"):
        p = shutil.which(name)
        if p:
            return p
    return None


@pytest.mark.skipif(_chromium() is None, reason="chromium not installed (apt-get install -y chromium)")
def test_report_renders_in_chromium(blocks, tmp_path):
    """Headless Chromium screenshot: not blank, and the plots' colours are on the page."""
    import cv2

    from orchard_yield.stages.report import run_report

    html_path = run_report([blocks["a1"], blocks["a2"], blocks["b"]], tmp_path / "rep")
    shot = Path(os.environ.get("REPORT_SCREENSHOT_DIR", tmp_path)) / "report_screenshot.png"
    cmd = [_chromium(), "--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
           "--disable-component-update", "--no-first-run", "--disable-sync", "--hide-scrollbars",
           f"--user-data-dir={tmp_path / 'profile'}", f"--screenshot={shot}", "--window-size=1280,4200",
           html_path.as_uri()]  # fmt: skip
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
    assert shot.exists(), r.stderr[-500:]
    img = cv2.imread(str(shot))[:, :, ::-1].astype(np.int16)  # RGB
    assert img.shape[0] >= 2000 and img.std() > 20  # not blank
    near = lambda rgb, tol=30: int((np.abs(img - np.array(rgb)).max(axis=2) < tol).sum())  # noqa: E731
    assert near((192, 57, 43)) > 2000  # the red per-block bars (#c0392b)
    assert near((47, 143, 58)) > 2000  # the green per-row bars (#2f8f3a)
    # YlOrRd map markers: orange-to-red pixels somewhere below the bars
    warm = (img[:, :, 0] > 200) & (img[:, :, 1] > 60) & (img[:, :, 1] < 200) & (img[:, :, 2] < 90)
    assert int(warm.sum()) > 300
    # the page's text rendered (dark title pixels near the top)
    assert int((img[:120].sum(axis=2) < 200).sum()) > 200
    json.dumps({"screenshot": str(shot)})


def test_report_shows_crs_and_not_metric(blocks):
    """The Sources table names each block's CRS; a reconstruction of unknown scale is said to be not metric."""
    from orchard_yield.stages.report import _load, _totals, entry_for_workspace, render_html

    es = [entry_for_workspace(blocks["a1"]), entry_for_workspace(blocks["b"])]
    for e in es:
        _load(e)
        e.data["totals"] = _totals(e)
    es[1].data["summary"].update(metric=False, metric_note="no GPS and no --scale-from", crs=None,
                                 crs_note="no CRS: local coordinates of a reconstruction")  # fmt: skip
    out = render_html(es, "t")
    assert es[0].data["summary"]["crs_note"] in out
    assert "no CRS: local coordinates of a reconstruction; not metric" in out
    assert "blockB" in out and "not metric</b> — no GPS and no --scale-from" in out
    assert out.count("not metric</b>") == 1
