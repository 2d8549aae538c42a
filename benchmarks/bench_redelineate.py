"""Trees from finished segment workspaces, delineated again with today's code (no network run).

    python benchmarks/bench_redelineate.py stages W/stages --data ROOT [--split test]
    python benchmarks/bench_redelineate.py blocks K

``stages``: the workspaces of ``orchard-yield evaluate --through-stages --out W`` (``W/stages/<SENSOR>/<tile>``),
scored against the synth tiles' ``trees.csv`` under ``ROOT/<split>/<SENSOR>/``; the true spacing is the
tile's ``params.json`` ``tree_spacing``. ``blocks``: the folder kept by ``benchmarks/bench_trees.py --keep K``
(``block_<sensor>_<seed>.laz`` with its ground truth, ``ws_<SENSOR>_<seed>``); the true trunks are the lowest
trunk points of each true tree, the true spacing their median nearest-neighbour distance.

Each cloud's ``segment/labeled.ply`` (the network's labels, stitched) goes through ``delineate_cloud`` as the
segment stage calls it. A found tree matches a true trunk within half the true spacing, one to one
(``training.metrics.match_by_distance``, as ``evaluate`` scores trees).
Reported per cloud: the true and the found spacing (and where it came from), trees found / true / matched, rows;
then the totals and the clouds whose spacing is more than 15 % off. A delineation change is measured in
seconds this way (docs/trees.md); the per-tree fruit numbers need the stages (``evaluate --through-stages``)."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import pandas as pd

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import table  # noqa: E402

from orchard_yield.io import read_cloud
from orchard_yield.io.ply import read_ply
from orchard_yield.labels import TRUNK
from orchard_yield.orchard.delineation import delineate_cloud
from orchard_yield.training.metrics import match_by_distance, tree_spacing


def found_trees(ws: Path):
    """(absolute XY of the delineated trees, the delineation) of a finished segment workspace."""
    c = read_ply(ws / "segment" / "labeled.ply")
    d = delineate_cloud(c.fields["semantic"], c.fields["instance"], c.xyz, len(c.xyz)).delineation
    return d.xy + d.frame + c.offset[:2], d


def stage_clouds(stages: Path, data: Path, split: str):
    for ws in sorted(p for p in stages.glob("*/*") if (p / "segment" / "labeled.ply").exists()):
        sensor, stem = ws.parent.name, ws.name
        tile = data / split / sensor / f"{stem}.ply"
        par = json.loads(tile.with_suffix(".params.json").read_text())
        t = pd.read_csv(tile.with_name(f"{stem}.trees.csv"))
        yield (f"{sensor} {stem[-4:]}", f"{par['form']}/{par['age']}", ws,
               t[["trunk_base_x", "trunk_base_y"]].to_numpy(), float(par["tree_spacing"]))  # fmt: skip


def block_clouds(keep: Path):
    for ws in sorted(keep.glob("ws_*")):
        _, sensor, seed = ws.name.split("_")
        g = read_cloud(keep / f"block_{sensor.lower()}_{seed}.laz")
        sem, tree, xyz = g.fields["semantic"], g.fields["tree"], g.absolute
        bases = []
        for t in np.unique(tree[(sem == TRUNK) & (tree > 0)]):
            q = xyz[(tree == t) & (sem == TRUNK)]
            bases.append(q[q[:, 2] <= q[:, 2].min() + 0.1, :2].mean(axis=0))
        tx = np.array(bases).reshape(-1, 2)
        yield f"{sensor} {seed}", "block", ws, tx, tree_spacing(tx)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("kind", choices=["stages", "blocks"])
    ap.add_argument("folder", type=Path)
    ap.add_argument("--data", type=Path, help="stages: the synth root the workspaces were made from")
    ap.add_argument("--split", default="test")
    a = ap.parse_args()
    if a.kind == "stages" and a.data is None:
        raise SystemExit("stages needs --data ROOT (the synth root of the evaluated split)")
    clouds = stage_clouds(a.folder, a.data, a.split) if a.kind == "stages" else block_clouds(a.folder)
    rows, tot, off = [], np.zeros(3, np.int64), 0
    for name, what, ws, true_xy, sp in clouds:
        xy, d = found_trees(ws)
        tp = len(match_by_distance(xy, true_xy, sp / 2)[0])  # as evaluate scores trees
        bad = abs(d.tree_spacing / sp - 1) > 0.15
        off += bad
        tot += [d.n, len(true_xy), tp]
        rows.append([name, what, f"{sp:.2f}", f"{d.tree_spacing:.2f}{' (off)' if bad else ''}",
                     d.extra["tree_spacing_from"], f"{d.n} / {len(true_xy)} / {tp}", len(d.rows.rows)])  # fmt: skip
    print(table(["cloud", "form", "true spacing", "found spacing", "from", "trees found / true / matched", "rows"],
                rows))  # fmt: skip
    p, r = tot[2] / max(1, tot[0]), tot[2] / max(1, tot[1])
    print(f"\n{len(rows)} clouds, {off} with the spacing > 15 % off; trees found {tot[0]} / true {tot[1]}, "
          f"matched {tot[2]}: precision {p:.0%}, recall {r:.0%}")  # fmt: skip


if __name__ == "__main__":
    main()
