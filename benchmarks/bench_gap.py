"""Where a generalisation gap comes from: the in-distribution test scenes with one group of parameters moved
to the shifted ranges (issue 16).

    python benchmarks/bench_gap.py ROOT --model M [--model M2 ...] [--tiles 6] [--points 150000] [--seed 1620]

For each group of ``orchard_yield.synth.ranges.GROUPS`` (light, colour, sensor, geometry) and for all of
them together, ``mix_ranges("train", "shifted", group)`` is written to ``ROOT/<group>/ranges.yaml`` under
the name ``train`` and ``--tiles`` tiles per sensor are generated from it into ``ROOT/<group>/test``
(kept: a second run generates only what is missing). ``ROOT/none`` holds the unmixed training ranges.
With the name and seed of the in-distribution test (``synth --random --seed 1620 --split test``), the
scenes are those of ``random/test`` with only that group's values changed, as far as the draws stay in
step (a category list of another length, such as the shifted seasons, moves the draws after it). Every
model is scored with ``evaluate_split`` (untiled, as ``orchard-yield evaluate``); the table gives mIoU per
sensor and the drop against ``none``."""

from __future__ import annotations

import argparse
import json
import os
import shutil
from pathlib import Path

import _common  # noqa: F401  (quiet progress, passive OpenMP)
import torch
import yaml

from orchard_yield.io.hops import list_tiles
from orchard_yield.synth.generate import generate
from orchard_yield.synth.ranges import GROUPS, mix_ranges
from orchard_yield.training.evaluate import evaluate_split

SENSORS = ("TLS", "UAV", "UGV", "SFM")


def make_set(root: Path, group: str, paths: tuple[str, ...], tiles: int, points: int, seed: int) -> Path:
    d = root / group
    d.mkdir(parents=True, exist_ok=True)
    rfile = d / "ranges.yaml"
    text = yaml.safe_dump(mix_ranges("train", "shifted", paths, name="train"), sort_keys=False)
    if not rfile.is_file() or rfile.read_text() != text:  # other ranges: the old tiles are not theirs
        shutil.rmtree(d / "test", ignore_errors=True)
        rfile.write_text(text)
    for s in SENSORS:
        have = len(list((d / "test" / s).glob("*.ply"))) if (d / "test" / s).is_dir() else 0
        if have < tiles:
            generate(d, sensor=s, tiles=tiles, seed=seed, split="test", n_points=points, ranges=rfile)
    return d


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("root", type=Path)
    ap.add_argument("--model", action="append", required=True)
    ap.add_argument("--tiles", type=int, default=6)
    ap.add_argument("--points", type=int, default=150_000)
    ap.add_argument("--seed", type=int, default=1620)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--groups", nargs="*", default=["none", *GROUPS, "all"], choices=["none", *GROUPS, "all"])
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    groups = {"none": (), **GROUPS, "all": tuple(p for g in GROUPS.values() for p in g)}
    rows = []
    for g in a.groups:
        d = make_set(a.root, g, groups[g], a.tiles, a.points, a.seed)
        n = len(list_tiles(d, "test"))
        for m in a.model:
            rep = evaluate_split(d, "test", model_path=m, max_tiles=a.tiles)
            per = {s: 100 * rep.per_sensor[s].miou for s in SENSORS if s in rep.per_sensor}
            rows.append({"group": g, "model": os.path.basename(m), "tiles": n, **per,
                         "avg": sum(per.values()) / len(per)})
            print(json.dumps(rows[-1]), flush=True)
    base = {r["model"]: r for r in rows if r["group"] == "none"}
    print("\n| group moved to shifted | model | " + " | ".join(SENSORS) + " | average | drop vs none |")
    print("|---|---|" + "---|" * (len(SENSORS) + 2))
    for r in rows:
        drop = f"{base[r['model']]['avg'] - r['avg']:+.1f}" if r["model"] in base else ""
        cells = " | ".join(f"{r.get(s, float('nan')):.1f}" for s in SENSORS)
        print(f"| {r['group']} | {r['model']} | {cells} | {r['avg']:.1f} | {drop} |")


if __name__ == "__main__":
    main()
