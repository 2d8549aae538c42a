"""Shared helpers for the benchmarks: timing, peak memory, tables, machine description."""

from __future__ import annotations

import os
import platform
import resource
import subprocess
import sys
import time
from collections.abc import Callable

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
os.environ.setdefault("ORCHARD_YIELD_QUIET", "1")


def timeit(fn: Callable[[], object], repeat: int = 3) -> float:
    """Median wall time of ``fn`` over ``repeat`` runs."""
    ts = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t0)
    ts.sort()
    return ts[len(ts) // 2]


def peak_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def machine() -> str:
    try:
        load = os.getloadavg()[0]
    except OSError:
        load = float("nan")
    return f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores, load {load:.1f}"


def table(headers: list[str], rows: list[list[object]]) -> str:
    """A Markdown table."""
    cells = [[str(c) for c in r] for r in rows]
    lines = ["| " + " | ".join(headers) + " |", "|" + "|".join("---" for _ in headers) + "|"]
    lines += ["| " + " | ".join(r) + " |" for r in cells]
    return "\n".join(lines)


def cli(*args: str) -> None:
    """Run ``orchard-yield ARGS`` as a user does (a fresh process); a failure ends the benchmark with its stderr."""
    r = subprocess.run([sys.executable, "-m", "orchard_yield.cli", *args], capture_output=True, text=True)
    if r.returncode != 0:
        raise SystemExit(f"orchard-yield {' '.join(args)} failed: {r.stderr.strip()[-500:]}")
