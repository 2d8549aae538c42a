"""The `tile` stage: coverage, resume after SIGKILL, reruns on option change, the lock, bad input."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from conftest import make_cloud, run_cli

from orchard_yield.errors import InputError, WorkspaceLockedError
from orchard_yield.io import write_cloud
from orchard_yield.runtime.workspace import Workspace
from orchard_yield.stages.tile import TileOptions, load_tile, run_tile


def _outputs(ws: Path) -> dict[str, bytes]:
    out = {}
    for p in sorted((ws / "tile").rglob("*")):
        if p.is_file() and p.name != "manifest.json" and ".work" not in p.parts:
            out[str(p.relative_to(ws))] = p.read_bytes()
    return out


@pytest.fixture(scope="module")
def cloud_file(tmp_path_factory):
    p = tmp_path_factory.mktemp("cloud") / "block.laz"
    write_cloud(p, make_cloud(60_000, seed=1))
    return p


def test_every_point_in_one_core_and_overlap_shared(tmp_path, cloud_file):
    ws = tmp_path / "ws"
    run_tile(cloud_file, ws, TileOptions.build(tile_size=5.0, overlap=1.0))
    idx = pd.read_parquet(ws / "tile" / "tiles.parquet")
    assert len(idx) == 4 * 3  # 20 × 12 m: as few 5 m tiles as cover it, the grid centred on the cloud
    core_hits = np.zeros(60_000, int)
    all_hits = np.zeros(60_000, int)
    for f in idx["file"]:
        t = load_tile(ws / "tile" / f)
        pi = t["point_index"]
        core_hits[pi[t["border_distance"] >= 0]] += 1
        all_hits[pi] += 1
        assert t["xyz"].dtype == np.float64 and t["border_distance"].shape == pi.shape
        # the tile keeps every point (the network voxelizes at its model's voxel size): no voxel arrays
        assert not any(k.startswith("voxel") for k in t)
        assert "field_semantic" in t and "field_instance" in t
    assert np.all(core_hits == 1)
    assert all_hits.max() <= 4 and (all_hits > 1).mean() > 0.1


@pytest.mark.parametrize("span, expect", [((10.0, 6.0), (1, 1)), ((15.9, 3.0), (1, 1)), ((16.1, 3.0), (2, 1)),
                                          ((50.0, 33.0), (4, 3))])  # fmt: skip
def test_grid_is_centred_and_a_cloud_that_fits_is_one_tile(span, expect):
    from orchard_yield.stages.tile import plan_grid

    lo = np.array([-3.3, 5_620_000.7])  # anywhere: the old grid at multiples of 8 m cut a 6 m cloud here in 4
    g = plan_grid(lo, lo + span, TileOptions())
    assert (g.nx, g.ny) == expect
    centre = g.origin + np.array([g.nx, g.ny]) * g.tile_size / 2
    assert np.allclose(centre, lo + np.array(span) / 2)


def test_rerun_is_skipped_and_option_change_reruns(tmp_path, cloud_file):
    ws = tmp_path / "ws"
    r1 = run_cli("tile", cloud_file, "-w", ws, "--tile-size", "6")
    assert r1.returncode == 0, r1.stderr
    m1 = json.loads((ws / "tile" / "manifest.json").read_text())
    r2 = run_cli("tile", cloud_file, "-w", ws, "--tile-size", "6", env={"ORCHARD_YIELD_QUIET": "0"})
    assert r2.returncode == 0 and "up to date" in r2.stderr
    assert json.loads((ws / "tile" / "manifest.json").read_text()) == m1
    r3 = run_cli("tile", cloud_file, "-w", ws, "--tile-size", "6", "--overlap", "2", "--dry-run",
                 env={"ORCHARD_YIELD_QUIET": "0"})
    assert r3.returncode == 0 and "overlap 4.0 → 2.0" in r3.stderr
    assert json.loads((ws / "tile" / "manifest.json").read_text()) == m1
    r4 = run_cli("tile", cloud_file, "-w", ws, "--tile-size", "6", "--overlap", "2")
    assert r4.returncode == 0
    m4 = json.loads((ws / "tile" / "manifest.json").read_text())
    assert m4["key"] != m1["key"] and m4["options"]["overlap"] == 2.0


def test_sigkill_then_rerun_gives_identical_bytes(tmp_path, cloud_file):
    ref = tmp_path / "ref"
    args = ["--tile-size", "4", "--chunk-points", "5000"]
    assert run_cli("tile", cloud_file, "-w", ref, *args).returncode == 0
    expected = _outputs(ref)
    rng = np.random.default_rng(7)
    for trial, delay in enumerate(sorted(rng.uniform(0.8, 3.0, 3))):
        ws = tmp_path / f"k{trial}"
        proc = subprocess.Popen([sys.executable, "-m", "orchard_yield.cli", "tile", str(cloud_file), "-w", str(ws), *args],
                                stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)  # fmt: skip
        time.sleep(delay)
        proc.send_signal(signal.SIGKILL)
        proc.wait()
        r = run_cli("tile", cloud_file, "-w", ws, *args)
        assert r.returncode == 0, r.stderr
        assert _outputs(ws) == expected, f"trial {trial} (kill at {delay:.2f} s) differs"
        assert not (ws / ".lock").exists()


def test_lock_blocks_a_second_run_and_stale_lock_is_taken_over(tmp_path, cloud_file):
    ws = Workspace(tmp_path / "ws")
    holder = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    try:
        (ws.root / ".lock").write_text(json.dumps({"pid": holder.pid, "host": os.uname().nodename,
                                                    "started": "now", "command": "orchard-yield segment"}))
        r = run_cli("tile", cloud_file, "-w", ws.root)
        assert r.returncode == 2
        assert f"in use by process {holder.pid}" in r.stderr and "Traceback" not in r.stderr
        with pytest.raises(WorkspaceLockedError):
            with ws.lock():
                pass
    finally:
        holder.kill()
        holder.wait()
    # the holder is dead now: its lock is stale and is taken over
    assert run_cli("tile", cloud_file, "-w", ws.root).returncode == 0
    assert not (ws.root / ".lock").exists()


@pytest.mark.parametrize(
    "opts, needle",
    [
        ({"tile_size": 0.0}, "--tile-size must be a positive"),
        ({"tile_size": -1.0}, "--tile-size must be a positive"),
        ({"voxel_size": 0.02}, "--voxel-size: unknown key"),
        ({"tile_size": "wide"}, "--tile-size: input should be a valid number"),
        ({"overlap": 40.0}, "--overlap must be"),
        ({"tile_size": float("nan")}, "--tile-size must be a positive"),
    ],
)
def test_absurd_options(opts, needle):
    with pytest.raises(InputError, match=needle):
        TileOptions.build(**opts)


def test_bad_clouds_exit_2_and_leave_workspace_intact(tmp_path, cloud_file):
    from orchard_yield.cloud import PointCloud

    ws = tmp_path / "ws"
    assert run_cli("tile", cloud_file, "-w", ws).returncode == 0
    before = _outputs(ws)
    nan = PointCloud(np.full((10, 3), np.nan))
    write_cloud(tmp_path / "nan.ply", nan)
    huge = PointCloud(np.array([[0, 0, 0], [1e12, 0, 0], [1, 1, 1.0]]))
    write_cloud(tmp_path / "huge.ply", huge)
    (tmp_path / "empty.laz").write_bytes(b"")
    cases = {"nan.ply": "NaN/inf", "huge.ply": "coordinates look wrong", "empty.laz": "empty",
             "missing.ply": "does not exist", "cloud.txt": "extension"}  # fmt: skip
    (tmp_path / "cloud.txt").write_text("x")
    for name, needle in cases.items():
        r = run_cli("tile", tmp_path / name, "-w", ws)
        assert r.returncode == 2, (name, r.stderr)
        assert needle in r.stderr and "Traceback" not in r.stderr, (name, r.stderr)
        assert len(r.stderr.strip().splitlines()) <= 3
    assert _outputs(ws) == before
    r = run_cli("tile", cloud_file, "-w", ws, "--tile-size", "0")
    assert r.returncode == 2 and "--tile-size" in r.stderr


def test_some_nan_points_are_dropped_and_counted(tmp_path):
    c = make_cloud(5000)
    c.xyz[:17] = np.nan
    write_cloud(tmp_path / "c.ply", c)
    run_tile(tmp_path / "c.ply", tmp_path / "ws", TileOptions())
    m = json.loads((tmp_path / "ws" / "tile" / "manifest.json").read_text())
    assert m["counts"]["dropped_non_finite"] == 17 and m["counts"]["points"] == 5000


def test_cloud_without_colour_is_allowed(tmp_path):
    from orchard_yield.cloud import PointCloud

    c = PointCloud(np.random.default_rng(0).random((1000, 3)) * 3)
    write_cloud(tmp_path / "grey.ply", c)
    run_tile(tmp_path / "grey.ply", tmp_path / "ws", TileOptions())
    t = load_tile(next((tmp_path / "ws" / "tile" / "tiles").glob("*.npz")))
    assert "rgb" not in t
