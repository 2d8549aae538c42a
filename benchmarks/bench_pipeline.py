"""Whole pipeline from a cloud (tile → segment → count → report): time per stage and peak memory,
optionally with Dask workers; and from images (reconstruct first).

    python benchmarks/bench_pipeline.py --sizes 1000000 5000000 20000000 [--model PATH] [--dask local:2]
    python benchmarks/bench_pipeline.py --sizes --images 20 40

Clouds are synthetic orchard rows (``orchard_yield.synth``) laid side by side until the size is
reached; each stage is its own `orchard-yield <stage>` process. Images are a synthetic UAV flight
(``synth --images``, 640x480) run through ``pipelines/uav_flight.yaml`` one stage per process
(``run --end-with STAGE``, the earlier stages skipped as up to date). Peak memory is the largest
max RSS of the stage processes."""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import machine, table  # noqa: E402

STAGES = ("tile", "segment", "count", "report")
ALL_STAGES = ("reconstruct",) + STAGES
REPO = Path(__file__).resolve().parents[1]


def make_block(n: int, out: Path, seed: int = 0) -> Path:
    """Synthetic rows of trees until ``n`` points (row segments shifted along x and y)."""
    from orchard_yield.cloud import PointCloud
    from orchard_yield.io import write_cloud
    from orchard_yield.synth import generate_tile

    parts, total, k = [], 0, 0
    per = min(n, 400_000)
    while total < n:
        c, _ = generate_tile(seed=seed + k, sensor="TLS", n_points=per)
        span = c.xyz[:, 0].max() - c.xyz[:, 0].min() + 0.5
        c.xyz[:, 0] += (k % 10) * span
        c.xyz[:, 1] += (k // 10) * 4.0
        for f in ("instance", "tree"):
            c.fields[f] = np.where(c.fields[f] > 0, c.fields[f] + k * 100_000, 0).astype(np.int32)
        parts.append(c)
        total += len(c)
        k += 1
    block = PointCloud.concatenate(parts).subset(np.arange(n))
    block = PointCloud.from_absolute(block.absolute + [361000.0, 5621000.0, 100.0], block.rgb, block.fields)
    path = out / f"block_{n}.laz"
    write_cloud(path, block)
    return path


def run_stage_timed(args: list[str]) -> tuple[float, float]:
    """(wall seconds, peak RSS MiB) of one `orchard-yield` child process (os.wait4: this child's own
    rusage; RUSAGE_CHILDREN would report the largest child so far)."""
    t0 = time.perf_counter()
    proc = subprocess.Popen([sys.executable, "-m", "orchard_yield.cli", *args], stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE, text=True)  # fmt: skip
    err = proc.stderr.read()
    _, status, usage = os.wait4(proc.pid, 0)
    proc.returncode = os.waitstatus_to_exitcode(status)
    if proc.returncode != 0:
        raise SystemExit(f"{' '.join(args)} failed: {err.strip()[-400:]}")
    return time.perf_counter() - t0, usage.ru_maxrss / 1024.0


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--sizes", type=int, nargs="*", default=[1_000_000])
    ap.add_argument("--images", type=int, nargs="*", default=[])
    ap.add_argument("--model", type=str, default=None)
    ap.add_argument("--workers", type=int, default=1)
    ap.add_argument("--dask", type=str, default=None)
    ap.add_argument("--tilings", nargs="*", default=["16:4"],
                    help="tile size:overlap (m) to compare side by side, e.g. 8:1 16:4 (default: the defaults)")
    ap.add_argument("--make-block", nargs=2, metavar=("N", "DIR"), help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.make_block:
        make_block(int(args.make_block[0]), Path(args.make_block[1]))
        return
    tmp = Path(tempfile.mkdtemp(prefix="bench_pipe_"))
    rows = []
    try:
        for n in args.sizes:
            # generated in a child: a forked child inherits this process's RSS high-water mark
            subprocess.run([sys.executable, __file__, "--make-block", str(n), str(tmp)], check=True)
            src = tmp / f"block_{n}.laz"
            for tiling in args.tilings:
                size, overlap = tiling.split(":")
                ws = tmp / f"ws{n}"
                seg = ["segment", "-w", str(ws), "--workers", str(args.workers)]
                if args.model:
                    seg += ["--model", args.model]
                cmds = {"tile": ["tile", str(src), "-w", str(ws), "--tile-size", size, "--overlap", overlap],
                        "segment": seg, "count": ["count", "-w", str(ws), "--per-tree"],
                        "report": ["report", str(ws)]}  # fmt: skip
                times, mems = {}, {}
                for st in STAGES:
                    times[st], mems[st] = run_stage_timed(cmds[st])
                rows.append(_row(f"{n:,} points, tiles {size} m + {overlap} m", ws, times, mems))
                shutil.rmtree(ws)
            src.unlink()
        for k in args.images:
            out = tmp / f"img{k}"
            t_syn, _ = run_stage_timed(["synth", str(out), "--tiles", "1", "--seed", "5", "--points", "60000",
                                        "--images", "--n-images", str(k), "--image-width", "640",
                                        "--image-height", "480"])  # fmt: skip
            ws = tmp / f"wsimg{k}"
            times, mems = {}, {}
            for st in ALL_STAGES:
                run = ["run", str(out / "images" / "uav"), "-w", str(ws), "--pipeline",
                       str(REPO / "pipelines" / "uav_flight.yaml"), "--end-with", st]  # fmt: skip
                times[st], mems[st] = run_stage_timed(run)
            rep = json.loads((ws / "reconstruct" / "report.json").read_text())
            rows.append(_row(f"{k} images ({rep.get('cloud_points', 0):,} points)", ws, times, mems))
            shutil.rmtree(ws)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    print(f"machine: {machine()}; seconds per stage (each a fresh `orchard-yield` process)")
    print(table(["input", *ALL_STAGES, "total", "peak RSS MB", "trees", "apples"], rows))


def _row(name: str, ws: Path, times: dict[str, float], mems: dict[str, float]) -> list[str]:
    m = json.loads((ws / "segment" / "manifest.json").read_text())
    return ([name] + [f"{times[s]:.1f}" if s in times else "-" for s in ALL_STAGES]
            + [f"{sum(times.values()):.1f}", f"{max(mems.values()):.0f}", str(m["counts"].get("trees", "?")),
               str(m["counts"].get("apples", "?"))])  # fmt: skip


if __name__ == "__main__":
    main()
