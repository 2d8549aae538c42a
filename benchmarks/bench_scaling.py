"""Segment-stage scaling: local --workers 1/2 and Dask LocalCluster 1/2 workers on the same tiles,
checking that every variant writes identical bytes.

    python benchmarks/bench_scaling.py [--points 1000000] [--workers 1 2]
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import machine, table  # noqa: E402
from bench_pipeline import make_block  # noqa: E402


def _run(*args: object) -> float:
    t0 = time.perf_counter()
    r = subprocess.run([sys.executable, "-m", "orchard_yield.cli", *map(str, args)], capture_output=True, text=True)
    if r.returncode != 0:
        raise SystemExit(r.stderr[-500:])
    return time.perf_counter() - t0


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--points", type=int, default=1_000_000)
    ap.add_argument("--workers", type=int, nargs="+", default=[1, 2])
    args = ap.parse_args()
    tmp = Path(tempfile.mkdtemp(prefix="bench_scaling_"))
    try:
        src = make_block(args.points, tmp)
        ws = tmp / "ws"
        _run("tile", src, "-w", ws)
        variants = [(f"local, --workers {w}", ["segment", "-w", ws, "--workers", w, "--force"]) for w in args.workers]
        variants += [(f"Dask LocalCluster, {w} worker(s)", ["run", src, "-w", ws, "--rerun-from", "segment",
                      "--end-with", "segment", "--dask", f"local:{w}"]) for w in args.workers]  # fmt: skip
        rows, ref = [], None
        for label, cmd in variants:
            t = _run(*cmd)
            b = (ws / "segment" / "labeled.ply").read_bytes()
            same = "reference" if ref is None else ("yes" if b == ref else "NO")
            ref = ref or b
            m = json.loads((ws / "segment" / "manifest.json").read_text())
            rows.append([label, f"{t:.1f}", f"{args.points / t:,.0f}", same, m["counts"]["tiles"]])
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    print(f"machine: {machine()}; {args.points:,}-point synthetic block, segment stage, whole command wall time")
    print(table(["how", "seconds", "points/s", "labeled.ply identical", "tiles"], rows))


if __name__ == "__main__":
    main()
