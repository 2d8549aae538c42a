"""False fruits on fruitless scenes: predicted apple instances per 10 m of labelled row (issue 16).

    python benchmarks/bench_fruitless.py MODEL ROOT [--split test] [--through-stages WORK [--fruit-verifier F]]

Tiles whose ``params.json`` says ``fruitless_scene`` (synth --random). By default network level (apple
instances of ``predict_tile``, before the count stage's fruit verifier); ``--through-stages WORK`` runs each
tile as a user does (tile -> segment -> count --per-tree, workspaces under WORK, resumable) and counts the
fruits the count stage reports (summary ``fruits``: after the verifier and the size/point filters).
Row length = span of the true trunks + one tree spacing."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import pandas as pd
import torch

from orchard_yield.io.hops import list_tiles, read_tile
from orchard_yield.labels import APPLE
from orchard_yield.nn.inference import load_model, predict_tile
from orchard_yield.nn.resolve import model_path
from orchard_yield.stages.count import load_count
from orchard_yield.training.evaluate import run_stages_on


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("model")
    ap.add_argument("root")
    ap.add_argument("--split", default="test")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--through-stages", metavar="WORK", default=None, help="count what the count stage reports")
    ap.add_argument("--fruit-verifier", default=None, help="--through-stages: count with this verifier file")
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    a.model = str(model_path(a.model))  # a file, or a shipped model by name (wide, colourless, ...)
    model, cfg, _ = load_model(a.model)
    level = "through the stages (count summary)" if a.through_stages else "network level"
    if a.through_stages and a.fruit_verifier:
        level += f", verifier {a.fruit_verifier}"
    per: dict[str, list] = {}
    for sensor, p in list_tiles(a.root, a.split):
        par = json.loads(p.with_suffix(".params.json").read_text())
        if not par.get("fruitless_scene"):
            continue
        t = pd.read_csv(p.with_name(p.name.replace(".ply", ".trees.csv")))
        xy = t[["trunk_base_x", "trunk_base_y"]].to_numpy()
        row_m = float(np.ptp(xy, axis=0).max() + par["tree_spacing"]) if len(t) else 0.0
        if a.through_stages:
            ws = Path(a.through_stages) / sensor / p.stem
            run_stages_on(p, ws, a.model, fruit_verifier=a.fruit_verifier)
            n = int(load_count(ws)["summary"]["fruits"])
        else:
            c = read_tile(p)
            pr = predict_tile(model, cfg, c.xyz, c.colors, intensity=c.fields.get("intensity"))
            fruit = (pr["semantic"] == APPLE) & (pr["instance"] > 0)
            n = len(np.unique(pr["instance"][fruit]))
        d = per.setdefault(sensor, [0, 0.0, 0])
        d[0] += n
        d[1] += row_m
        d[2] += 1
        print(f"{sensor} {p.name}: {n} predicted fruits on {row_m:.1f} m of row", flush=True)
    print(f"{a.model}, {level}")
    print("| sensor | fruitless tiles | false fruits | per 10 m of row |\n|---|---|---|---|")
    for s, (n, m, k) in per.items():
        print(f"| {s} | {k} | {n} | {10 * n / m:.2f} |")


if __name__ == "__main__":
    main()
