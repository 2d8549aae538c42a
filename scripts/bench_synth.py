"""Seconds per synthetic tile, default vs randomised (training and shifted ranges), per sensor:
Markdown rows for docs/synth.md.   python scripts/bench_synth.py [POINTS]"""

from __future__ import annotations

import sys
import time

from orchard_yield.synth.generate import generate_random_tile, generate_tile
from orchard_yield.synth.ranges import load_ranges

_, R, _ = load_ranges("train")
_, S, _ = load_ranges("shifted")
n = int(sys.argv[1]) if len(sys.argv) > 1 else 100_000
for sensor in ("TLS", "UAV", "UGV", "SFM"):
    for mode in ("default", "random", "shifted"):
        ts, pts = [], []
        for i in range(3):
            t = time.perf_counter()
            if mode == "default":
                c, _ = generate_tile(40 + i, sensor, n, "train", 0)
            else:
                c, _, _ = generate_random_tile(40 + i, R if mode == "random" else S, sensor, n, "train", 0)
            ts.append(time.perf_counter() - t)
            pts.append(len(c))
        print(f"| {sensor} | {mode} | {sum(pts)/3:,.0f} | {sum(ts)/3:.1f} | {min(ts):.1f}-{max(ts):.1f} | {sum(pts)/sum(ts):,.0f} |", flush=True)
