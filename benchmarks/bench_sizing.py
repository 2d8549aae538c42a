"""Fruit sizing and kilograms on held-out synthetic tiles, every sensor profile; prints Markdown tables.

Two ways (issue #15):
  (a) sizing alone: the count stage on the tiles' ground-truth apple/trunk instances, each fruit
      matched to its true apple by instance id (the old RANSAC + prior fit shown beside it);
  (b) as a user runs it: `segment CLOUD -w WS` with the shipped model, then `count -w WS --per-tree`;
      a detected fruit is matched to the nearest true apple centre within 3 cm.
Truth: the synthetic scene's apple radii (``scene.apples``); observable = ≥ 5 points in the cloud
(as in the tile's .trees.csv); true kg = Σ ρ π d³ / 6 over observable apples.

    python benchmarks/bench_sizing.py --data /tmp/sizing/data --seed 7 --tiles 3 --stage-tiles 2 \\
        --work /tmp/sizing/ws
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

SENSORS = ("TLS", "UAV", "UGV", "SFM")
BOUNDS_MM = (50.0, 100.0)


def _truth(seed: int, sensor: str, index: int, cloud):
    from orchard_yield.labels import APPLE
    from orchard_yield.synth.generate import VISIBLE_MIN_POINTS, tile_scene

    scene = tile_scene(seed, "test", index, sensor)
    f = cloud.fields
    a = (f["semantic"] == APPLE) & (f["instance"] > 0)
    cnt = np.bincount(f["instance"][a], minlength=int(scene.apples[:, 0].max(initial=0)) + 1)
    ap = scene.apples
    vis = cnt[ap[:, 0].astype(int)] >= VISIBLE_MIN_POINTS
    return ap[vis]  # (inst, tree, cx, cy, cz, r) of the observable apples, local coordinates


def _truth_workspace(ws: Path, cloud) -> Path:
    """A finished `segment` stage in ``ws`` from the tile's ground-truth labels (trees delineated by the
    segment stage's own code, as for a model's output), so that `count` runs on true fruit instances."""
    import pandas as pd

    from orchard_yield.io.ply import write_ply
    from orchard_yield.labels import APPLE
    from orchard_yield.runtime.workspace import Workspace, run_stage
    from orchard_yield.stages.count import write_table
    from orchard_yield.stages.segment import write_delineation

    f = cloud.fields
    fields = {"semantic": f["semantic"], "instance": f["instance"], "tree": np.zeros(len(cloud), np.int32),
              "confidence": np.ones(len(cloud), np.float32)}  # fmt: skip
    from orchard_yield.cloud import PointCloud

    pc = PointCloud(cloud.xyz, cloud.offset, None, fields)

    def body(run):
        a = pc.absolute
        ct = write_delineation(run.dir, fields["semantic"], fields["instance"], pc.fields["tree"], a, len(pc))
        write_ply(run.dir / "labeled.ply", pc, coord_dtype="f8", fields=["semantic", "instance", "tree", "confidence"])
        inst = fields["instance"]
        recs = []
        for i in np.unique(inst[inst > 0]):
            m = inst == i
            recs.append({"id": int(i), "kind": "apple" if fields["semantic"][m][0] == APPLE else "trunk",
                         "points": int(m.sum()),
                         **dict(zip(("tree_p", "tree_border_m", "tree_other"),
                                    ct.instance_tree.get(int(i), (0, np.nan, np.nan, 0))[1:]))})  # fmt: skip
        write_table(pd.DataFrame(recs), run.dir / "instances.parquet")
        return {"labeled_ply": run.dir / "labeled.ply", "instances": run.dir / "instances.parquet",
                "trees": run.dir / "trees.parquet", "rows": run.dir / "rows.parquet"}  # fmt: skip

    run_stage(Workspace(ws), "segment", {}, {"source": "ground truth"}, body, quiet=True)
    return ws


def _kg(d_mm: np.ndarray, density: float) -> float:
    return float(np.sum(density * np.pi * (np.asarray(d_mm) / 10.0) ** 3 / 6.0) / 1000.0)


def _metrics(err_mm: np.ndarray, sized_d_mm: np.ndarray, n_sized_obs: int, n_obs: int) -> dict:
    at_bound = np.any(np.abs(sized_d_mm[:, None] - np.array(BOUNDS_MM)[None]) < 0.5, axis=1) if len(sized_d_mm) else []
    return {"bias": float(np.mean(err_mm)) if len(err_mm) else np.nan,
            "mae": float(np.mean(np.abs(err_mm))) if len(err_mm) else np.nan,
            "sized": n_sized_obs / max(n_obs, 1), "bound": float(np.mean(at_bound)) if len(sized_d_mm) else 0.0}  # fmt: skip


def bench_truth(data: Path, seed: int, sensor: str, tiles: int, work: Path, rows: list) -> None:
    import json

    import pandas as pd

    from orchard_yield.geometry.spherefit import fit_sphere
    from orchard_yield.io.hops import read_tile
    from orchard_yield.labels import APPLE
    from orchard_yield.stages.count import CountOptions, run_count

    opts = CountOptions.build()
    errs, old_errs, sized_d, old_d = [], [], [], []
    n_obs = n_sized = 0
    kg_pred = kg_true = 0.0
    kg_lo = kg_hi = 0.0
    noise = []
    merged = 0
    t0 = time.perf_counter()
    for i in range(tiles):
        path = data / "test" / sensor / f"synth_{sensor.lower()}_s{seed}_{i:04d}.ply"
        cloud = read_tile(path)
        truth = _truth(seed, sensor, i, cloud)
        ws = _truth_workspace(work / f"truth_{sensor.lower()}_{i:04d}", cloud)
        run_count(ws, opts, force=True)
        per_tree = pd.read_parquet(ws / "count" / "per_tree.parquet")
        fruits = pd.read_parquet(ws / "count" / "fruits.parquet")
        summary = json.loads((ws / "count" / "summary.json").read_text())
        noise.append(summary["sizing"]["noise_mm"])
        r_true = dict(zip(truth[:, 0].astype(int), truth[:, 5] * 2000.0))
        n_obs += len(truth)
        fr = fruits[fruits["fruit_id"].isin(r_true)]
        merged += int((fr["fruit_count_k"] > 1).sum())
        s = fr[fr["diameter_fit_ok"] & (fr["fruit_count_k"] == 1)]
        n_sized += len(s)
        errs.append(s["diameter_mm"].to_numpy() - s["fruit_id"].map(r_true).to_numpy())
        sized_d.append(s["diameter_mm"].to_numpy())
        kg_pred += float(per_tree["yield_kg"].sum()) + float(summary["orphan_kg"] or 0.0)
        kg_lo += float(summary["yield_kg_low"] or 0.0)
        kg_hi += float(summary["yield_kg_high"] or 0.0)
        kg_true += _kg(truth[:, 5] * 2000.0, opts.density)
        # the old fit (RANSAC + soft 5–10 cm prior), every observable fruit
        f = cloud.fields
        sel_apple = (f["semantic"] == APPLE) & np.isin(f["instance"], truth[:, 0].astype(int))
        order = np.argsort(f["instance"][sel_apple], kind="stable")
        ids, start = np.unique(f["instance"][sel_apple][order], return_index=True)
        xyz = cloud.xyz[sel_apple][order]
        for inst, g in zip(ids, np.split(np.arange(len(order)), start[1:])):
            f = fit_sphere(xyz[g], seed=opts.seed + int(inst))
            if f.ok:
                old_errs.append(f.diameter * 1000 - r_true[int(inst)])
                old_d.append(f.diameter * 1000)
    e, d = np.concatenate(errs), np.concatenate(sized_d)
    new = _metrics(e, d, n_sized, n_obs)
    old = _metrics(np.array(old_errs), np.array(old_d), len(old_errs), n_obs)
    rows.append({"sensor": sensor, "tiles": tiles, "observable": n_obs, "noise": float(np.mean(noise)), **new,
                 "merged": merged, "kg_pred": kg_pred, "kg_true": kg_true, "kg_lo": kg_lo, "kg_hi": kg_hi,
                 "old_bias": old["bias"], "old_mae": old["mae"], "old_bound": old["bound"],
                 "s": time.perf_counter() - t0})  # fmt: skip


def bench_stages(data: Path, seed: int, sensor: str, tiles: int, work: Path, rows: list) -> None:
    import pandas as pd
    from scipy.spatial import cKDTree

    from orchard_yield.io.hops import read_tile
    from orchard_yield.stages.count import CountOptions, run_count
    from orchard_yield.stages.segment import run_segment

    opts = CountOptions.build()
    errs, sized_d = [], []
    n_obs = n_sized_obs = n_det = n_det_sized = n_false_sized = 0
    kg_pred = kg_true = kg_match_pred = kg_match_true = 0.0
    over_k = np.zeros(4, np.int64)  # oversized instances holding 0, 1, 2, 3+ true apples
    t0 = time.perf_counter()
    for i in range(tiles):
        path = data / "test" / sensor / f"synth_{sensor.lower()}_s{seed}_{i:04d}.ply"
        cloud = read_tile(path)
        truth = _truth(seed, sensor, i, cloud)
        ws = work / f"{sensor.lower()}_{i:04d}"
        run_segment(ws, cloud=path) if not (ws / "segment" / "manifest.json").exists() else None
        run_count(ws, opts, force=True)
        fr = pd.read_parquet(ws / "count" / "fruits.parquet")
        if "fruit_count_k" not in fr:  # a count stage from before the noise-aware sizing (for a baseline)
            fr["fruit_count_k"] = 1
        summ = pd.read_json(ws / "count" / "summary.json", typ="series")
        per_tree = pd.read_parquet(ws / "count" / "per_tree.parquet")
        # truth in absolute coordinates (the tile's offset)
        tc = truth[:, 2:5] + np.asarray(cloud.offset)
        d_true = truth[:, 5] * 2000.0
        n_obs += len(truth)
        n_det += int(fr["fruit_count_k"].sum())
        s = fr[fr["diameter_fit_ok"] & (fr["fruit_count_k"] == 1)]
        n_det_sized += len(s)
        dist, j = cKDTree(tc).query(s[["x", "y", "z"]].to_numpy())
        ok = dist < 0.03
        n_false_sized += int((~ok).sum())
        n_sized_obs += len(np.unique(j[ok]))
        errs.append(s["diameter_mm"].to_numpy()[ok] - d_true[j[ok]])
        sized_d.append(s["diameter_mm"].to_numpy())
        kg_pred += float(per_tree["yield_kg"].sum()) + float(summ["orphan_kg"] or 0.0)
        kg_true += _kg(d_true, opts.density)
        # every single (k = 1) detected fruit matched to a true apple, sized or not: its kg against the truth's
        one = fr[fr["fruit_count_k"] == 1]
        dist1, j1 = cKDTree(tc).query(one[["x", "y", "z"]].to_numpy())
        ok1 = dist1 < 0.03
        kg_match_pred += float(one["mass_g"].to_numpy()[ok1].sum()) / 1000.0
        kg_match_true += _kg(d_true[j1[ok1]], opts.density)
        over_k += _true_apples_in(fr[fr["size_reason"] == "oversized"], ws, cloud)
    e, d = np.concatenate(errs), np.concatenate(sized_d)
    m = _metrics(e, d, n_sized_obs, n_obs)
    rows.append({"sensor": sensor, "tiles": tiles, "observable": n_obs, "detected": n_det, **m,
                 "false_sized": n_false_sized / max(n_det_sized, 1), "kg_pred": kg_pred, "kg_true": kg_true,
                 "kg_match": kg_match_pred / max(kg_match_true, 1e-9) - 1, "over_k": over_k,
                 "s": time.perf_counter() - t0})  # fmt: skip


def _true_apples_in(fr, ws: Path, cloud) -> np.ndarray:
    """How many of the instances ``fr`` hold 0, 1, 2 and 3+ true apples: a true apple counts when it has
    ≥ 5 of the instance's apple points and ≥ 15 % of them (segment keeps the tile's point order)."""
    from orchard_yield.io import read_cloud
    from orchard_yield.labels import APPLE

    out = np.zeros(4, np.int64)
    if not len(fr):
        return out
    lab = read_cloud(ws / "segment" / "labeled.ply").fields
    pred = np.where(lab["semantic"] == APPLE, lab["instance"], 0)  # count sizes an instance's apple points
    true = np.where(cloud.fields["semantic"] == APPLE, cloud.fields["instance"], 0)
    for fid in fr["fruit_id"]:
        m = pred == fid
        _, c = np.unique(true[m & (true > 0)], return_counts=True)
        out[min(int((c >= max(5, 0.15 * m.sum())).sum()), 3)] += 1
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", type=Path, required=True, help="synth root; tiles generated there when missing")
    ap.add_argument("--seed", type=int, default=7)
    ap.add_argument("--tiles", type=int, default=3, help="tiles per sensor for (a)")
    ap.add_argument("--stage-tiles", type=int, default=2, help="tiles per sensor for (b); 0 skips (b)")
    ap.add_argument("--work", type=Path, default=Path("/tmp/bench_sizing_ws"), help="workspaces for (b)")
    ap.add_argument("--sensors", default=",".join(SENSORS))
    a = ap.parse_args()
    from orchard_yield.synth.generate import generate

    sensors = [s.strip().upper() for s in a.sensors.split(",") if s.strip()]
    for s in sensors:
        need = max(a.tiles, a.stage_tiles)
        if not all((a.data / "test" / s / f"synth_{s.lower()}_s{a.seed}_{i:04d}.ply").exists() for i in range(need)):
            generate(a.data, sensor=s, tiles=need, seed=a.seed, split="test")
    rows_a: list = []
    for s in sensors if a.tiles > 0 else []:
        bench_truth(a.data, a.seed, s, a.tiles, a.work, rows_a)
    if rows_a:
        print(f"(a) sizing alone, ground-truth instances, `synth --split test --seed {a.seed}`, {a.tiles} tiles/sensor\n")
        print("| sensor | observable fruit | noise σ (mm) | mean Ø bias (mm) | MAE (mm) | sized | at a bound | merged "
              "| block kg (95 %) | true kg | kg error | old fit: bias / MAE / at bound |")
        print("|---|---|---|---|---|---|---|---|---|---|---|---|")
        for r in rows_a:
            print(f"| {r['sensor']} | {r['observable']} | {r['noise']:.1f} | {r['bias']:+.1f} | {r['mae']:.1f} "
                  f"| {100 * r['sized']:.0f} % | {100 * r['bound']:.1f} % | {r['merged']} "
                  f"| {r['kg_pred']:.1f} ({r['kg_lo']:.1f}–{r['kg_hi']:.1f}) | {r['kg_true']:.1f} "
                  f"| {100 * (r['kg_pred'] / r['kg_true'] - 1):+.1f} % "
                  f"| {r['old_bias']:+.1f} / {r['old_mae']:.1f} / {100 * r['old_bound']:.0f} % |")
    if a.stage_tiles <= 0:
        return
    rows_b: list = []
    for s in sensors:
        bench_stages(a.data, a.seed, s, a.stage_tiles, a.work, rows_b)
    print(f"\n(b) through the stages (`segment` with the shipped model, `count --per-tree`), "
          f"{a.stage_tiles} tiles/sensor\n")
    print("| sensor | observable | detected | mean Ø bias (mm) | MAE (mm) | observable sized | sized not a true "
          "apple | at a bound | block kg | true kg | kg error | kg error, matched fruit "
          "| oversized: holding 0 / 1 / 2 / 3+ true apples |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    for r in rows_b:
        print(f"| {r['sensor']} | {r['observable']} | {r['detected']} | {r['bias']:+.1f} | {r['mae']:.1f} "
              f"| {100 * r['sized']:.0f} % | {100 * r['false_sized']:.0f} % | {100 * r['bound']:.1f} % "
              f"| {r['kg_pred']:.1f} | {r['kg_true']:.1f} | {100 * (r['kg_pred'] / r['kg_true'] - 1):+.1f} % "
              f"| {100 * r['kg_match']:+.1f} % | {' / '.join(str(int(v)) for v in r['over_k'])} |")


if __name__ == "__main__":
    main()
