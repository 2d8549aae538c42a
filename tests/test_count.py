"""The `count` stage, sphere fit, rows and calibration on a small labeled scene built here.

The workspace's segment stage is written with `run_stage` from ground-truth labels, so these
tests do not depend on the segmenter."""

from __future__ import annotations

import json
import os
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from orchard_yield.labels import APPLE, CANOPY, GROUND, TRUNK

OFFSET = np.array([361_000.0, 5_620_000.0, 100.0])
ROW_Y = (0.0, 3.5)
TREE_X = (0.0, 1.2, 2.4, 3.6, 4.8)


def _sphere_cap(rng, centre, d, n, view=np.array([0.0, -1.0, 0.3]), max_angle=75.0, noise=0.001):
    """Points of the side of a sphere seen from ``view`` (a partial view)."""
    view = view / np.linalg.norm(view)
    v = rng.normal(size=(n * 8, 3))
    v /= np.linalg.norm(v, axis=1)[:, None]
    v = v[v @ view > np.cos(np.radians(max_angle))][:n]
    return centre + v * d / 2 + rng.normal(scale=noise, size=v.shape)


def make_scene(seed: int = 0):
    """A labeled two-row orchard: (cloud fields as arrays, ground truth per tree and per fruit)."""
    rng = np.random.default_rng(seed)
    xyz, sem, inst, tree, conf = [], [], [], [], []
    gt_tree, gt_fruit = [], []

    def add(p, s, i=0, t=0, c=0.9):
        xyz.append(p)
        sem.append(np.full(len(p), s))
        inst.append(np.full(len(p), i))
        tree.append(np.full(len(p), t))
        conf.append(np.clip(c + rng.normal(scale=0.03, size=len(p)), 0, 1))

    # ground
    g = np.column_stack(
        [rng.uniform(-1.5, 6.3, 6000), rng.uniform(-2.0, 5.5, 6000), rng.normal(0, 0.01, 6000)]
    )
    add(g, GROUND)
    fid, tid = 1000, 0
    for r, y0 in enumerate(ROW_Y):
        for x0 in TREE_X:
            tid += 1
            trunk_id = 100 + tid
            # trunk: a cylinder surface, radius 4 cm, 0–1.2 m
            a = rng.uniform(0, 2 * np.pi, 500)
            zt = rng.uniform(0, 1.2, 500)
            add(np.column_stack([x0 + 0.04 * np.cos(a), y0 + 0.04 * np.sin(a), zt]), TRUNK, trunk_id, tid)
            # canopy: points in an ellipsoid shell above the trunk
            u = rng.normal(size=(2500, 3))
            u /= np.linalg.norm(u, axis=1)[:, None]
            u *= rng.uniform(0.3, 1.0, (2500, 1)) ** (1 / 3)
            ctr = np.array([x0, y0, 1.9])
            add(ctr + u * [0.5, 0.45, 0.7], CANOPY)
            n_fruit = int(rng.integers(4, 14))
            sizes = []
            for k in range(n_fruit):
                fid += 1
                d = rng.uniform(0.06, 0.09)
                cu = rng.normal(size=3)
                cu /= np.linalg.norm(cu)
                c = ctr + cu * [0.4, 0.35, 0.55] * rng.uniform(0.5, 1.0)
                npts = 12 if k == 0 else int(rng.integers(60, 220))  # one low-point fruit per tree
                t_label = 0 if k == 1 else tid  # one fruit per tree lost its tree label (segmenter miss)
                add(_sphere_cap(rng, c, d, npts), APPLE, fid, t_label)
                gt_fruit.append({"fruit_id": fid, "tree_id": tid, "d": d, "low": npts < 30})
                sizes.append(d)
            gt_tree.append({"tree_id": tid, "row": r + 1, "x": x0, "y": y0, "n": n_fruit, "sizes": sizes})
    # orphans: fruit between the rows, far from any trunk
    for x in (0.6, 3.0, 4.2):
        fid += 1
        add(_sphere_cap(rng, np.array([x, 1.75, 1.5]), 0.07, 80), APPLE, fid, 0)
        gt_fruit.append({"fruit_id": fid, "tree_id": 0, "d": 0.07, "low": False})
    fields = {
        "semantic": np.concatenate(sem), "instance": np.concatenate(inst), "tree": np.concatenate(tree),
        "confidence": np.concatenate(conf).astype(np.float32),
    }  # fmt: skip
    return np.concatenate(xyz), fields, pd.DataFrame(gt_tree), pd.DataFrame(gt_fruit)


def write_segment(ws_root: Path, xyz_local: np.ndarray, fields: dict, offset=OFFSET, rgb=None, **seg_opts) -> Path:
    """A finished `segment` stage in ``ws_root`` from labels: the segment stage's own delineation of
    the trees (its ``tree`` field replaces the labels'), labeled.ply, instances/trees/rows.parquet."""
    from orchard_yield.cloud import PointCloud
    from orchard_yield.io.ply import write_ply
    from orchard_yield.runtime.workspace import Workspace, run_stage
    from orchard_yield.stages.count import write_table
    from orchard_yield.stages.segment import SegmentOptions, write_delineation

    ws = Workspace(ws_root)
    fields = dict(fields)
    fields.setdefault("confidence", np.ones(len(xyz_local), np.float32))
    fields["tree"] = np.zeros(len(xyz_local), np.int32)
    cloud = PointCloud(xyz_local, offset, rgb, fields)

    def body(run):
        tree_map = None
        if seg_opts.get("tree_map"):
            from orchard_yield.orchard.delineation import read_tree_map

            a = cloud.absolute
            tree_map = read_tree_map(seg_opts["tree_map"], a.min(axis=0), a.max(axis=0))[:2]
        ct = write_delineation(run.dir, fields["semantic"], fields["instance"], cloud.fields["tree"], cloud.absolute,
                               len(xyz_local), SegmentOptions(**seg_opts), tree_map)  # fmt: skip
        ply = run.dir / "labeled.ply"
        write_ply(ply, cloud, coord_dtype="f8", fields=["semantic", "instance", "tree", "confidence"])
        a = cloud.absolute
        recs = []
        for i in np.unique(fields["instance"][fields["instance"] > 0]):
            m = fields["instance"] == i
            p = a[m]
            recs.append({"id": int(i), "kind": "apple" if fields["semantic"][m][0] == APPLE else "trunk",
                         "tree_id": int(np.max(fields["tree"][m])), "points": int(m.sum()),
                         "cx": p[:, 0].mean(), "cy": p[:, 1].mean(), "cz": p[:, 2].mean(),
                         "xmin": p[:, 0].min(), "ymin": p[:, 1].min(), "zmin": p[:, 2].min(),
                         "xmax": p[:, 0].max(), "ymax": p[:, 1].max(), "zmax": p[:, 2].max(),
                         "diameter": np.nan, "confidence": float(fields["confidence"][m].mean()),
                         **dict(zip(("tree_p", "tree_border_m", "tree_other"),
                                    ct.instance_tree.get(int(i), (0, np.nan, np.nan, 0))[1:]))})  # fmt: skip
        pq = run.dir / "instances.parquet"
        write_table(pd.DataFrame(recs), pq)
        return {"labeled_ply": ply, "instances": pq, "trees": run.dir / "trees.parquet", "rows": run.dir / "rows.parquet"}

    run_stage(ws, "segment", {}, {"source": "ground truth"}, body, quiet=True)
    return ws_root


@pytest.fixture(scope="module")
def scene():
    return make_scene(0)


@pytest.fixture(scope="module")
def counted(tmp_path_factory, scene):
    from orchard_yield.stages.count import run_count

    xyz, fields, gt_tree, gt_fruit = scene
    ws = write_segment(tmp_path_factory.mktemp("ws") / "blockA", xyz, fields)
    run_count(ws)
    return ws


# ============================================================================ sphere fit
@pytest.mark.parametrize("max_angle,tol_mm", [(180, 1.0), (90, 2.0), (60, 5.0)])
def test_sphere_fit_partial_views(max_angle, tol_mm):
    from orchard_yield.geometry.spherefit import fit_sphere

    rng = np.random.default_rng(3)
    errs = []
    for k in range(25):
        d = rng.uniform(0.06, 0.09)
        p = _sphere_cap(rng, np.array([1.0, 2.0, 3.0]), d, 150, max_angle=max_angle)
        f = fit_sphere(p, seed=k)
        assert f.ok
        errs.append(abs(f.diameter - d) * 1000)
    assert np.median(errs) < tol_mm


def test_sphere_fit_ignores_outliers_and_uses_the_prior():
    from orchard_yield.geometry.spherefit import fit_sphere, fit_sphere_algebraic

    rng = np.random.default_rng(5)
    p = _sphere_cap(rng, np.array([0.0, 0.0, 0.0]), 0.075, 200, max_angle=90)
    stray = rng.uniform(-0.08, 0.08, (30, 3))  # leaf points caught with the fruit
    f = fit_sphere(np.vstack([p, stray]))
    assert abs(f.diameter - 0.075) < 0.003 and np.linalg.norm(f.center) < 0.004
    # a nearly flat 20° cap with noise: the plain algebraic fit is unreliable, the prior keeps it apple-sized
    cap = _sphere_cap(rng, np.zeros(3), 0.07, 80, max_angle=20, noise=0.0015)
    f = fit_sphere(cap)
    assert 0.05 * 0.99 <= f.diameter <= 0.10 * 1.01
    assert np.isfinite(fit_sphere_algebraic(cap)[1])
    # too few points: a fallback inside the prior, flagged
    few = fit_sphere(p[:3])
    assert not few.ok and 0.05 <= few.diameter <= 0.10
    # same input + seed → same result
    a, b = fit_sphere(p, seed=7), fit_sphere(p, seed=7)
    assert a.radius == b.radius and np.array_equal(a.center, b.center)


# ============================================================================ rows
def test_rows_from_trunks_any_orientation():
    from orchard_yield.orchard.rows import find_rows

    rng = np.random.default_rng(1)
    xs, ys = np.meshgrid(np.arange(12) * 0.9, np.arange(4) * 3.6)
    xy = np.column_stack([xs.ravel(), ys.ravel()]) + rng.normal(scale=0.08, size=(48, 2))
    for ang in (0.0, 0.5, 1.3):
        rot = np.array([[np.cos(ang), -np.sin(ang)], [np.sin(ang), np.cos(ang)]])
        model = find_rows(xy @ rot.T + [360_000.0, 5_600_000.0])
        assert len(model.rows) == 4 and model.row_spacing == pytest.approx(3.6, abs=0.1)
        labels, _, _ = model.nearest(xy @ rot.T + [360_000.0, 5_600_000.0])
        truth = np.repeat(np.arange(4), 12)
        for r in range(4):  # each true row is exactly one found row
            assert len(set(labels[truth == r])) == 1
        assert abs(abs(model.direction @ rot[:, 0]) - 1) < 0.01
    assert len(find_rows(np.array([[0.0, 0.0]])).rows) == 1
    assert find_rows(np.zeros((0, 2))).rows == []


# ============================================================================ calibration
def test_calibration_factor_interval_and_bad_csv(tmp_path):
    from orchard_yield.errors import InputError
    from orchard_yield.orchard.calibration import fit_calibration, read_hand_counts

    rng = np.random.default_rng(0)
    det = rng.integers(30, 90, 8).astype(float)
    hand = det * 1.25 + rng.normal(0, 3, 8)
    cal = fit_calibration(det, hand, seed=0)
    assert cal.low < cal.factor < cal.high and abs(cal.factor - 1.25) < 0.05
    assert cal.mape_calibrated_loo < cal.mape_raw
    assert fit_calibration(det, hand, seed=0) == cal
    assert "8 hand-counted trees" in cal.statement()
    with pytest.raises(InputError, match="at least 2"):
        fit_calibration(det[:1], hand[:1])
    bad = tmp_path / "bad.csv"
    for text, msg in [("tree,apples\n1,3\n", "hand_count"), ("tree_id,hand_count\n1,abc\n", "line 2"),
                      ("tree_id,hand_count\n1,-4\n", "negative"), ("", "not a readable CSV")]:  # fmt: skip
        bad.write_text(text)
        with pytest.raises(InputError, match=msg):
            read_hand_counts(bad)
    with pytest.raises(InputError, match="does not exist"):
        read_hand_counts(tmp_path / "nope.csv")


# ============================================================================ count stage
def test_count_matches_ground_truth(counted, scene):
    _, _, gt_tree, gt_fruit = scene
    pt = pd.read_parquet(counted / "count" / "per_tree.parquet")
    fr = pd.read_parquet(counted / "count" / "fruits.parquet")
    assert len(pt) == len(gt_tree)
    m = pt.merge(gt_tree, on="tree_id")  # the delineation numbers trees by row, then along it: as here
    assert (m["n_fruits"] == m["n"]).all()  # incl. the fruit that had lost its tree label
    assert (m["tree_source"] == "trunk").all()
    assert (m["n_fruits_low"] <= m["n_fruits"]).all() and (m["n_fruits"] <= m["n_fruits_high"]).all()
    # trunk base: absolute coordinates, offset restored, float64
    assert pt["x"].dtype == np.float64
    assert np.allclose(m["x_x"], m["x_y"] + OFFSET[0], rtol=0, atol=0.02)
    assert np.allclose(m["y_x"], m["y_y"] + OFFSET[1], rtol=0, atol=0.02)
    assert np.allclose(pt["z"].to_numpy(), OFFSET[2] + 0.05, atol=0.06)
    # rows from trunk positions
    assert (m["row_x"] == m["row_y"]).all()
    # orphans: the three fruit between the rows
    assert (fr["assigned"] == "orphan").sum() == 3 and (fr.loc[fr.assigned == "orphan", "tree_id"] == 0).all()
    # diameters: median error of fitted fruit well under 5 mm; tree medians close
    f = fr.merge(gt_fruit, on="fruit_id")
    ok = f["diameter_fit_ok"] & ~f["low"]
    assert np.median(np.abs(f.loc[ok, "diameter_mm"] - f.loc[ok, "d"] * 1000)) < 3.0
    # mass = density × expected sphere volume under the fruit's posterior diameter N(m, s²): π/6 (m³ + 3 m s²)
    m_cm, s_cm = fr["diameter_post_mm"] / 10, fr["diameter_post_sd_mm"] / 10
    assert np.allclose(fr["mass_g"], 0.808 * np.pi * (m_cm**3 + 3 * m_cm * s_cm**2) / 6)
    # well-measured fruit keep (nearly) their own diameter; the posterior only shrinks by their uncertainty
    sized = fr["diameter_fit_ok"]
    assert np.median(np.abs(fr.loc[sized, "diameter_post_mm"] - fr.loc[sized, "diameter_mm"])) < 1.0
    assert (fr.loc[~sized, "size_reason"] != "").all() and fr.loc[~sized, "diameter_mm"].isna().all()
    assert np.isclose(pt["yield_kg"].sum(), fr.loc[fr.tree_id > 0, "mass_g"].sum() / 1000)
    # canopy: ellipsoid 1.0 × 0.9 × 1.4 m around z 1.9 → top ≈ 2.6 m, hull volume ≈ 4/3 π abc = 0.66 m³
    assert pt["canopy_height_m"].between(2.4, 2.75).all()
    assert pt["canopy_volume_m3"].between(0.4, 0.8).all()
    # quality flags: end-of-row trees are near the scan border, the middle ones are not
    assert pt.loc[pt.tree_id.isin([3, 8]), "flag_border"].eq(False).all()
    assert pt["flag_low_confidence"].eq(False).all()
    assert (pt["low_point_fruits"] == 1).all()
    s = json.loads((counted / "count" / "summary.json").read_text())
    assert s["trees"] == 10 and s["orphans"] == 3 and s["fruits"] == len(gt_fruit) and s["rows"] == 2
    assert sum(r["fruits"] for r in s["by_row"]) == s["fruits_on_trees"]
    csv = pd.read_csv(counted / "count" / "per_tree.csv")
    assert list(csv.columns) == list(pt.columns) and np.allclose(csv["x"], pt["x"], rtol=0, atol=1e-6)


def test_count_is_deterministic_and_skips_when_up_to_date(counted):
    from orchard_yield.stages.count import run_count

    before = {p.name: p.read_bytes() for p in (counted / "count").glob("*.*") if p.name != "manifest.json"}
    assert run_count(counted).run is False  # up to date
    assert run_count(counted, force=True).run is True
    after = {p.name: p.read_bytes() for p in (counted / "count").glob("*.*") if p.name != "manifest.json"}
    assert before == after


def test_count_with_calibration(tmp_path, counted, scene):
    from orchard_yield.stages.count import CountOptions, run_count

    pt = pd.read_parquet(counted / "count" / "per_tree.parquet")
    sample = pt.iloc[[0, 2, 4, 6, 8]]
    hand = tmp_path / "hand.csv"
    # by position (absolute), hand counts 1.4× the detections
    pd.DataFrame(
        {"x": sample["x"] + 0.1, "y": sample["y"], "hand_count": (sample["n_fruits"] * 1.4).round()}
    ).to_csv(hand, index=False)
    ws = tmp_path / "ws"
    xyz, fields, *_ = scene
    write_segment(ws, xyz, fields)
    run_count(ws, CountOptions(calibration=str(hand)))
    cal = pd.read_parquet(ws / "count" / "per_tree.parquet")
    s = json.loads((ws / "count" / "summary.json").read_text())
    c = s["calibration"]
    assert c["trees"] == 5 and 1.3 < c["factor"] < 1.5 and c["low"] <= c["factor"] <= c["high"]
    assert np.allclose(cal["n_fruits_calibrated"], cal["n_fruits"] * c["factor"])
    assert (cal["n_fruits_calibrated_low"] <= cal["n_fruits_calibrated"]).all()
    assert (cal["n_fruits_calibrated"] <= cal["n_fruits_calibrated_high"]).all()
    assert cal["hand_count"].notna().sum() == 5
    assert "calibrated with 5 hand-counted trees" in s["calibration_statement"]


def test_count_bad_input_one_line(tmp_path, counted):
    from conftest import run_cli

    empty = tmp_path / "empty"
    empty.mkdir()
    (empty / "workspace.json").write_text('{"format": 1}')
    r = run_cli("count", "-w", empty, "--per-tree")
    assert r.returncode == 2 and "no finished 'segment' stage" in r.stderr and "Traceback" not in r.stderr
    bad = tmp_path / "bad.csv"
    bad.write_text("tree_id;hand_count\n1;5\n")
    r = run_cli("count", "-w", counted, "--calibration", bad)
    assert r.returncode == 2 and "hand_count" in r.stderr and len(r.stderr.strip().splitlines()) <= 2
    r = run_cli("count", "-w", counted, "--density", "-1")
    assert r.returncode == 2 and "--density" in r.stderr
    r = run_cli("count", "-w", counted, "--min-diameter", "0.2", "--max-diameter", "0.1")
    assert r.returncode == 2 and "diameter" in r.stderr
    r = run_cli("count", "-w", tmp_path / "missing")
    assert r.returncode == 2 and "does not exist" in r.stderr


def test_count_cli_end_to_end(tmp_path, scene):
    from conftest import run_cli

    xyz, fields, *_ = scene
    ws = write_segment(tmp_path / "ws", xyz, fields)
    r = run_cli("count", "-w", ws, "--per-tree", "--density", "0.85")
    assert r.returncode == 0, r.stderr
    s = json.loads((ws / "count" / "summary.json").read_text())
    assert s["density_g_cm3"] == 0.85 and s["trees"] == 10
    r = run_cli(
        "count", "-w", ws, "--per-tree", "--density", "0.85", "--dry-run", env={"ORCHARD_YIELD_QUIET": "0"}
    )
    assert r.returncode == 0 and "would skip" in r.stderr
    r = run_cli(
        "count", "-w", ws, "--per-tree", "--density", "0.9", "--dry-run", env={"ORCHARD_YIELD_QUIET": "0"}
    )  # the reason names the option that changed, and no other (size_classes is a tuple, a list on file)
    assert r.returncode == 0 and "density 0.85 → 0.9" in r.stderr and "size_classes" not in r.stderr, r.stderr


# ============================================================================ synthetic benchmark
def _synth_generate():
    try:
        from orchard_yield.synth.generate import generate
    except Exception:  # the generator is built by another issue; skip until it lands
        return None
    return generate


@pytest.mark.skipif(_synth_generate() is None, reason="orchard_yield.synth not available")
def test_counts_on_synth_ground_truth(tmp_path):
    """Per-tree MAE/MAPE of counts vs the synthetic ground truth of visible apples (TLS, seed 0).

    Semantics and instances are the generator's own, so this measures the delineation and the count
    stage (assignment, minimum points, trunk bases), not the segmenter."""
    from orchard_yield.io.hops import read_tile
    from orchard_yield.stages.count import run_count

    (path,) = _synth_generate()(tmp_path / "synth", sensor="TLS", tiles=1, seed=0, split="test")
    cloud = read_tile(path)
    ws = write_segment(tmp_path / "ws", cloud.xyz, {k: cloud.fields[k] for k in ("semantic", "instance", "tree")},
                       offset=cloud.offset)  # fmt: skip
    run_count(ws)
    pt = pd.read_parquet(ws / "count" / "per_tree.parquet")
    gt = _synth_truth(path, cloud)
    m = gt.merge(pt[["tree_id", "n_fruits", "x", "y", "diameter_mean_mm"]], on="tree_id", how="left")
    m = m.fillna({"n_fruits": 0})
    err = (m["n_fruits"] - m["visible"]).abs()
    mae = float(err.mean())
    mape = float((err[m["visible"] > 0] / m.loc[m["visible"] > 0, "visible"]).mean() * 100)
    res = {"trees": len(m), "visible_apples": int(m["visible"].sum()), "counted": int(m["n_fruits"].sum()),
           "mae": mae, "mape_percent": mape}  # fmt: skip
    if "trunk_base_x" in m:
        res["trunk_base_error_m"] = float(
            np.hypot(m["x"] - m["trunk_base_x"], m["y"] - m["trunk_base_y"]).max()
        )
    if "mean_apple_diameter_m" in m:
        res["diameter_mean_error_mm"] = float(
            (m["diameter_mean_mm"] - m["mean_apple_diameter_m"] * 1000).abs().max()
        )
    sys.stderr.write(f"\nsynth TLS seed 0: {json.dumps(res)}\n")
    (Path(os.environ.get("COUNT_BENCH_OUT", tmp_path)) / "count_synth.json").write_text(json.dumps(res))
    # the trees come from the delineation (rows, trunks, cells along the row), not from the labels: fruit
    # of overlapping crowns near a cell border can land on the neighbour (1.3 per tree of 79 here)
    assert len(m) >= 2 and mae <= 2.0 and mape <= 3.0 and res["counted"] == res["visible_apples"]
    assert res.get("trunk_base_error_m", 0) < 0.05 and res.get("diameter_mean_error_mm", 0) < 3.0


def _synth_truth(tile: Path, cloud) -> pd.DataFrame:
    """Visible apples per tree: the generator's *.trees.csv when it has them, else the labels' fruit ids."""
    c = tile.with_name(tile.stem + ".trees.csv")
    if c.exists():
        df = pd.read_csv(c)
        if {"tree_id", "apples_visible"} <= set(df.columns):
            return df.rename(columns={"apples_visible": "visible"})
    f = cloud.fields
    a = (f["semantic"] == APPLE) & (f["instance"] > 0)
    pairs = pd.DataFrame({"tree_id": f["tree"][a], "fruit": f["instance"][a]}).drop_duplicates()
    return pairs[pairs.tree_id > 0].groupby("tree_id").size().rename("visible").reset_index()
