from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
os.environ.setdefault("ORCHARD_YIELD_QUIET", "1")

REPO = Path(__file__).resolve().parents[1]
SHARED = REPO.parent / "shared"


def shared_path(*parts: str) -> Path:
    """A path under ../shared, or skip the test when it is absent."""
    p = SHARED.joinpath(*parts)
    if not p.exists():
        pytest.skip(f"{p} not present")
    return p


def run_cli(*args: str, cwd: Path | None = None, env: dict | None = None, timeout: float = 300):
    """Run the real `orchard-yield` CLI in a subprocess."""
    e = dict(os.environ)
    e.update(env or {})
    return subprocess.run(
        [sys.executable, "-m", "orchard_yield.cli", *map(str, args)],
        capture_output=True, text=True, cwd=cwd, env=e, timeout=timeout,
    )  # fmt: skip


def make_cloud(n: int = 20_000, seed: int = 0, utm: bool = True, labels: bool = True):
    from orchard_yield.cloud import PointCloud

    rng = np.random.default_rng(seed)
    xyz = rng.random((n, 3)) * [20.0, 12.0, 3.5]
    if utm:
        xyz += [361234.0, 5621987.0, 112.0]
    fields = {}
    if labels:
        fields = {"semantic": rng.integers(0, 6, n), "instance": rng.integers(0, 100_000, n)}
    return PointCloud.from_absolute(xyz, rng.integers(0, 256, (n, 3)).astype(np.uint8), fields)
