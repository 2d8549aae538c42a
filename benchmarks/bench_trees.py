"""Per-tree numbers as a user gets them: synthetic blocks → `tile` → `segment` → `count --per-tree`.

Each block is ``--rows`` synthetic rows of ``--trees`` trees (held-out `test` split, a seed per
block; one tree spacing per block, drawn in 0.6–1.6 m), rows ``--row-spacing`` apart in y, absolute UTM-like
coordinates. Truth: each segment's
``trees.csv`` (trunk bases, observable apples = apple instances with ≥ 5 points).

Scores per block: tree recall and precision (a predicted tree matches a true trunk within half the
true tree spacing, one to one), per-tree MAE and MAPE of the fruit count over all true trees (a
missed tree counts as 0 fruit), block total error, and with ``--oracle`` the same with the
ground-truth semantics and instances (the delineation alone, no network).

    python benchmarks/bench_trees.py --sensors TLS UAV UGV SFM --seeds 101 102 --rows 3 --trees 8
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import pandas as pd

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import cli, machine, table  # noqa: E402

OFFSET = np.array([361000.0, 5621000.0, 100.0])


def make_block(out: Path, sensor: str, seed: int, rows: int, trees: int, row_spacing: float,
               n_points: int) -> tuple[Path, pd.DataFrame]:  # fmt: skip
    """A block cloud (LAZ, ground-truth fields kept) and its trees (absolute XY, observable apples):
    ``rows`` synthetic rows of ``trees`` trees each (one tree spacing per row, as planted)."""
    from orchard_yield.cloud import PointCloud
    from orchard_yield.io import write_cloud
    from orchard_yield.synth import generate_tile

    parts, truth = [], []
    spacing = float(np.random.default_rng(seed).uniform(0.6, 1.6))  # one planting distance per block
    for r in range(rows):
        c, t = generate_tile(seed=seed, sensor=sensor, n_points=n_points * trees, split="test", index=r, n_trees=trees,
                             tree_spacing=spacing)  # fmt: skip
        shift = np.array([0.0, r * row_spacing, 0.0])
        spacing = float(np.median(np.diff(np.sort(t["trunk_base_x"])))) if len(t) > 1 else 1.0
        for f in ("instance", "tree"):
            c.fields[f] = np.where(c.fields[f] > 0, c.fields[f] + r * 100_000, 0).astype(np.int32)
        parts.append(PointCloud.from_absolute(c.absolute + shift + OFFSET, c.rgb, c.fields))
        t = t.assign(x=t["trunk_base_x"] + shift[0] + OFFSET[0], y=t["trunk_base_y"] + shift[1] + OFFSET[1],
                     spacing=spacing)  # fmt: skip
        truth.append(t[["x", "y", "apples_visible", "spacing"]])
    block = PointCloud.concatenate(parts)
    path = out / f"block_{sensor.lower()}_{seed}.laz"
    write_cloud(path, block)
    return path, pd.concat(truth, ignore_index=True)


def score(per_tree: pd.DataFrame, truth: pd.DataFrame) -> dict:
    from scipy.optimize import linear_sum_assignment

    tx, px = truth[["x", "y"]].to_numpy(), per_tree[["x", "y"]].to_numpy()
    half = float(truth["spacing"].median()) / 2
    pred_n = np.zeros(len(truth))
    tp = 0
    if len(px):
        d = np.linalg.norm(tx[:, None] - px[None], axis=2)
        ti, pi = linear_sum_assignment(d)
        ok = d[ti, pi] <= half
        tp = int(ok.sum())
        pred_n[ti[ok]] = per_tree["n_fruits"].to_numpy()[pi[ok]]
    vis = truth["apples_visible"].to_numpy(float)
    err = np.abs(pred_n - vis)
    m = vis > 0
    return {"trees": len(truth), "found": len(per_tree), "recall": tp / len(truth), "precision": tp / max(1, len(px)),
            "mae": float(err.mean()), "mape": float((err[m] / vis[m]).mean() * 100),
            "total_pred": int(per_tree["n_fruits"].sum()), "total_true": int(vis.sum()),
            "total_err": float(per_tree["n_fruits"].sum() / max(1, vis.sum()) - 1) * 100}  # fmt: skip


def oracle_count(cloud_path: Path, ws: Path) -> pd.DataFrame:
    """count --per-tree on the ground-truth semantics and instances (delineation by the segment code)."""
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
    from test_count import write_segment

    from orchard_yield.io import read_cloud
    from orchard_yield.stages.count import run_count

    c = read_cloud(cloud_path)
    write_segment(ws, c.xyz, {k: c.fields[k].astype(np.int32) for k in ("semantic", "instance")}, offset=c.offset)
    run_count(ws)
    return pd.read_parquet(ws / "count" / "per_tree.parquet")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--sensors", nargs="+", default=["TLS", "UAV", "UGV", "SFM"])
    ap.add_argument("--seeds", nargs="+", type=int, default=[101])
    ap.add_argument("--rows", type=int, default=2)
    ap.add_argument("--trees", type=int, default=8, help="trees per row")
    ap.add_argument("--row-spacing", type=float, default=3.5)
    ap.add_argument("--points", type=int, default=60_000, help="points per tree")
    ap.add_argument("--given-spacing", action="store_true", help="pass the true tree spacing as --tree-spacing")
    ap.add_argument("--oracle", action="store_true", help="also score the ground-truth instances")
    ap.add_argument("--json", type=Path)
    ap.add_argument("--keep", type=Path, help="keep blocks and workspaces in this folder")
    ap.add_argument("--fruit-verifier", type=Path, help="count with this verifier file (default the shipped one)")
    ap.add_argument("--model", type=Path, help="segment with this model file (default the shipped one)")
    a = ap.parse_args()
    res, rows_md = [], []
    with tempfile.TemporaryDirectory() as scratch:
        tmp = a.keep or Path(scratch)
        tmp.mkdir(parents=True, exist_ok=True)
        for sensor in a.sensors:
            for seed in a.seeds:
                path, truth = make_block(tmp, sensor, seed, a.rows, a.trees, a.row_spacing, a.points)
                ws = tmp / f"ws_{sensor}_{seed}"
                t0 = time.perf_counter()
                extra = ["--tree-spacing", f"{truth['spacing'].median():.3f}"] if a.given_spacing else []
                model = ["--model", str(a.model)] if a.model else []
                cli("segment", "-w", str(ws), str(path), *extra, *model)
                ver = ["--fruit-verifier", str(a.fruit_verifier)] if a.fruit_verifier else []
                cli("count", "-w", str(ws), "--per-tree", *ver)
                wall = time.perf_counter() - t0
                s = score(pd.read_parquet(ws / "count" / "per_tree.parquet"), truth)
                s.update(sensor=sensor, seed=seed, mode="stages" + (", spacing given" if extra else "")
                         + (f", {a.fruit_verifier.name}" if a.fruit_verifier else "")
                         + (f", {a.model.name}" if a.model else ""),
                         seconds=round(wall, 1))
                res.append(s)
                if a.oracle:
                    o = score(oracle_count(path, tmp / f"or_{sensor}_{seed}"), truth)
                    o.update(sensor=sensor, seed=seed, mode="true instances", seconds=None)
                    res.append(o)
    for s in res:
        rows_md.append([s["sensor"], s["seed"], s["mode"], f"{s['found']}/{s['trees']}", f"{s['recall']:.0%}",
                        f"{s['precision']:.0%}", f"{s['mae']:.1f}", f"{s['mape']:.0f} %",
                        f"{s['total_pred']}/{s['total_true']} ({s['total_err']:+.0f} %)", s["seconds"] or "-"])  # fmt: skip
    print(f"machine: {machine()}")
    print(table(["sensor", "seed", "instances", "trees found/true", "recall", "precision", "per-tree MAE",
                 "per-tree MAPE", "block fruits found/true", "s"], rows_md))  # fmt: skip
    if a.json:
        a.json.write_text(json.dumps(res, indent=1))


if __name__ == "__main__":
    main()
