"""float32 against bfloat16 inference of one model on a few labelled test tiles: pooled metrics and network time.

    python benchmarks/bench_bf16.py MODEL ROOT [--per-sensor 2]
"""

from __future__ import annotations

import argparse

import torch

from orchard_yield.io.hops import list_tiles, read_tile
from orchard_yield.nn.inference import load_model, predict_tile
from orchard_yield.nn.resolve import model_path
from orchard_yield.training.metrics import PanopticEvaluator


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("model")
    ap.add_argument("root")
    ap.add_argument("--per-sensor", type=int, default=2)
    ap.add_argument("--threads", type=int, default=2)
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    a.model = str(model_path(a.model))  # a file, or a shipped model by name (wide, colourless, ...)
    model, cfg, _ = load_model(a.model)
    tiles, per = [], {}
    for s, p in list_tiles(a.root, "test"):
        if per.get(s, 0) < a.per_sensor:
            tiles.append(p)
            per[s] = per.get(s, 0) + 1
    res = {}
    print("| precision | tiles | mIoU | PQ | PQ_T | fruit IoU | trunk IoU | network s |\n|---|---|---|---|---|---|---|---|")
    for prec in ("float32", "bfloat16"):
        ev, net = PanopticEvaluator(), 0.0
        for p in tiles:
            c = read_tile(p)
            t: dict = {}
            pr = predict_tile(model, cfg, c.xyz, c.colors, precision=prec, timings=t, intensity=c.fields.get("intensity"))
            net += t["network"]
            f = c.fields
            ev.add(f["semantic"], f["instance"], f["tree"], pr["semantic"], pr["instance"], pr["tree"])
        m = res[prec] = ev.result()
        print(f"| {prec} | {len(tiles)} | {100 * m.miou:.2f} | {100 * m.pq:.2f} | {100 * m.pq_tree:.2f} | "
              f"{100 * m.iou['apple']:.2f} | {100 * m.iou['trunk']:.2f} | {net:.1f} |")
    d = res["bfloat16"].miou - res["float32"].miou
    print(f"bfloat16 − float32 mIoU: {100 * d:+.2f} points")


if __name__ == "__main__":
    main()
