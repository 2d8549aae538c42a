"""Disk full: a stage writing into a nearly full tmpfs fails cleanly (exit 1, one line saying to free disk
space, no traceback, nothing half-written trusted), and after freeing space a rerun completes with the
bytes of a run that never saw a full disk. Needs root (mount); skipped cleanly otherwise."""

from __future__ import annotations

import os
import shutil
import subprocess
from pathlib import Path

import pytest
from conftest import run_cli
from test_kill import TILE, assert_nothing_half_written_trusted, stage_bytes

MiB = 1 << 20


def _mount(d: Path, size: int) -> None:
    r = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(d)], capture_output=True, text=True)
    if r.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here ({r.stderr.strip() or r.returncode})")


@pytest.fixture
def small_disk(tmp_path):
    if not shutil.which("mount") or os.geteuid() != 0:
        pytest.skip("mounting a tmpfs needs root")
    d = tmp_path / "disk"
    d.mkdir()
    _mount(d, 24 * MiB)
    try:
        yield d
    finally:
        subprocess.run(["umount", "-l", str(d)], check=False)


def _fill(disk: Path, leave: int) -> Path:
    """A filler file that leaves about ``leave`` bytes free."""
    st = os.statvfs(disk)
    free = st.f_bavail * st.f_frsize
    filler = disk / "filler.bin"
    with open(filler, "wb") as fh:
        fh.truncate(0)
        chunk = b"\0" * MiB
        todo = max(0, free - leave)
        while todo > 0:
            n = min(todo, len(chunk))
            fh.write(chunk[:n])
            todo -= n
    return filler


@pytest.fixture(scope="module")
def prepared(tmp_path_factory):
    """A reference workspace after each stage (local disk), from a 12 k-point cloud and the shipped model."""
    from orchard_yield.io import write_cloud
    from orchard_yield.synth import generate_tile

    d = tmp_path_factory.mktemp("full")
    cloud, _ = generate_tile(seed=4, sensor="TLS", n_points=12_000)
    write_cloud(d / "block.ply", cloud)
    args = {"tile": lambda ws: ["tile", d / "block.ply", "-w", ws, *TILE],
            "segment": lambda ws: ["segment", "-w", ws, "--device", "cpu"],
            "count": lambda ws: ["count", "-w", ws]}  # fmt: skip
    ref = d / "ref"
    before, sizes = {}, {}
    for st, a in args.items():
        if ref.exists():
            before[st] = d / f"before_{st}"
            shutil.copytree(ref, before[st])
        r = run_cli(*a(ref))
        assert r.returncode == 0, r.stderr
        sizes[st] = sum(p.stat().st_size for p in (ref / st).rglob("*") if p.is_file())
    return {"ref": ref, "args": args, "before": before, "sizes": sizes}


# free space left, as a fraction of the stage's output size; segment at 0.33 runs out while reserving its
# assembly memmaps (segment._reserve: an OSError, not a SIGBUS on the first write), at 0.6 while writing
# its outputs from them (both after the tile's unit: checked below)
@pytest.mark.parametrize("stage, leave", [("tile", 0.33), pytest.param("segment", 0.33, marks=pytest.mark.slow),
                                          ("segment", 0.6), ("count", 0.33)])
def test_disk_full_fails_cleanly_then_rerun_completes(stage, leave, prepared, small_disk):
    ws = small_disk / "ws"
    if stage in prepared["before"]:
        shutil.copytree(prepared["before"][stage], ws)
    filler = _fill(small_disk, leave=int(prepared["sizes"][stage] * leave))
    r = run_cli(*prepared["args"][stage](ws))
    assert r.returncode == 1, (r.returncode, r.stderr)
    assert "Traceback" not in r.stderr and "free disk space" in r.stderr, r.stderr
    assert len([ln for ln in r.stderr.strip().splitlines() if ln.strip()]) <= 3, r.stderr
    assert not (ws / stage / "manifest.json").exists()
    assert_nothing_half_written_trusted(ws)
    assert not (ws / ".lock").exists()
    if stage == "segment":  # where it ran out: after the tile's unit, at 0.33 while reserving the assembly
        import pandas as pd  # memmaps (xyz, the largest, not yet there), at 0.6 writing the outputs from them

        (work,) = (ws / "segment" / ".work").iterdir()
        assert len(list(work.glob("units/*.npz"))) == len(pd.read_parquet(ws / "tile" / "tiles.parquet"))
        assert (work / "assemble" / "xyz.npy").exists() == (leave > 0.5)
    filler.unlink()  # free the space
    r = run_cli(*prepared["args"][stage](ws))
    assert r.returncode == 0, r.stderr
    assert stage_bytes(ws, stage) == stage_bytes(prepared["ref"], stage)
    assert not list((ws / stage).rglob(".*.tmp*"))


def test_disk_full_while_creating_the_workspace(prepared, small_disk):
    """Not even workspace.json fits: still one line, exit 1; the next run after freeing space works."""
    filler = _fill(small_disk, leave=0)
    ws = small_disk / "ws"
    r = run_cli(*prepared["args"]["tile"](ws))
    assert r.returncode == 1 and "Traceback" not in r.stderr and "free disk space" in r.stderr, r.stderr
    filler.unlink()
    r = run_cli(*prepared["args"]["tile"](ws))
    assert r.returncode == 0, r.stderr
    assert stage_bytes(ws, "tile") == stage_bytes(prepared["ref"], "tile")
