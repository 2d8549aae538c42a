"""Fault injection: SIGKILL the real CLI of every stage at seeded moments, rerun, compare with an
uninterrupted run.

Byte for byte: tile, segment, count, report (every output but the manifest, whose timings and
finish time differ; its key and output hashes must be equal). Not byte-identical, by design:
- train: ``metrics.csv`` and ``last.pt`` record wall-clock seconds per epoch; the weights, optimiser
  state, losses and validation metrics must be equal;
- reconstruct: multi-threaded COLMAP matching/mapping is not deterministic; the rerun must finish
  with a valid manifest, register the images, and write readable clouds of the size it reports.

After every kill, before the rerun, nothing half-written may look complete: every manifest that the
workspace trusts lists outputs whose size and hash match, and no `<stage>/.work` result is read as
final. Kill times are spread (seeded) from just before the uninterrupted command began its work (its lock appeared) to just
after it ended, so kills land in start-up, in the units, in the final writes and after the manifest.

Fast suite: 1-2 moments per stage. ``-m slow``: 20 per stage (set KILL_TRIALS to change)."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from conftest import run_cli

FAST_TRIALS = {"tile": 2, "segment": 2, "count": 1, "report": 1, "train": 1, "reconstruct": 1}  # ~3 min in all
SLOW_TRIALS = int(os.environ.get("KILL_TRIALS", "20"))
TILE = ["--tile-size", "4", "--overlap", "1", "--chunk-points", "5000"]
STATS: dict[str, dict[str, int]] = {}  # stage -> {"trials", "killed_running", "failures"}: printed at the end


# ----------------------------------------------------------------------------- harness
def _delays(name: str, window: tuple[float, float], trials: int) -> np.ndarray:
    """Seeded kill moments from a little before the stage's work began to a little after the run ended."""
    t_work, total = window
    rng = np.random.default_rng(sum(map(ord, name)))
    return np.sort(rng.uniform(0.8 * t_work, 1.05 * total, trials))


def _cli(*args) -> list[str]:
    return [sys.executable, "-m", "orchard_yield.cli", *map(str, args)]


def _timed(args: list, marker: Path) -> tuple[float, float]:
    """Run the CLI uninterrupted: (seconds until ``marker`` appeared — the stage's work began —, total)."""
    env = dict(os.environ, ORCHARD_YIELD_QUIET="1")
    t0 = time.perf_counter()
    p = subprocess.Popen(_cli(*args), stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, env=env, text=True)
    t_mark = None
    while p.poll() is None:
        if t_mark is None and marker.exists():
            t_mark = time.perf_counter() - t0
        time.sleep(0.01)
    total = time.perf_counter() - t0
    assert p.returncode == 0, p.stderr.read()
    return (t_mark if t_mark is not None else 0.5 * total), total


def _kill_at(args: list, delay: float) -> bool:
    """Start the CLI in its own process group, SIGKILL the whole group after ``delay`` s.
    True when it was still running (a real interruption)."""
    env = dict(os.environ, ORCHARD_YIELD_QUIET="1")
    p = subprocess.Popen(_cli(*args), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=env,
                         start_new_session=True)  # fmt: skip
    try:
        p.wait(timeout=delay)
        return False
    except subprocess.TimeoutExpired:
        try:
            os.killpg(p.pid, signal.SIGKILL)
        except ProcessLookupError:  # it ended just now
            p.wait()
            return False
        p.wait()
        return True


def assert_nothing_half_written_trusted(ws: Path) -> None:
    """Every manifest the workspace trusts describes outputs that are complete (size and hash)."""
    from orchard_yield.runtime.files import hash_file
    from orchard_yield.runtime.workspace import Workspace

    if not (ws / "workspace.json").exists():
        return
    w = Workspace(ws, create=False)
    for st in ("reconstruct", "tile", "segment", "count", "report"):
        m = w.manifest(st)
        if m is None:
            continue
        for name, rec in m["outputs"].items():
            p = ws / rec["path"]
            assert p.is_file(), f"{st}: manifest lists {name} but {p} is missing"
            assert p.stat().st_size == rec["size"] and hash_file(p) == rec["hash"], f"{st}: {name} half-written"
    if (ws / "workspace.json").exists():
        json.loads((ws / "workspace.json").read_text())  # written atomically: never a torn file


def stage_bytes(ws: Path, stage: str) -> dict[str, bytes]:
    return {str(p.relative_to(ws)): p.read_bytes() for p in sorted((ws / stage).rglob("*"))
            if p.is_file() and p.name != "manifest.json" and ".work" not in p.parts}  # fmt: skip


def _manifest_core(ws: Path, stage: str) -> dict:
    m = json.loads((ws / stage / "manifest.json").read_text())
    return {"key": m["key"], "outputs": {k: (v["hash"], v["size"]) for k, v in m["outputs"].items()},
            "counts": m["counts"]}  # fmt: skip


def kill_loop(stage: str, args_for, seed_ws: Path | None, ws: Path, window: tuple[float, float], trials: int,
              check) -> None:  # fmt: skip
    """``trials`` seeded kills of ``args_for(ws)``, each followed by an uninterrupted rerun and ``check(ws)``.

    ``ws`` is the same path in every trial (the report names its workspace's folder and path)."""
    delays = _delays(stage, window, trials)
    duration = window[1]
    st = STATS.setdefault(stage, {"trials": 0, "killed_running": 0, "failures": 0})
    for k, delay in enumerate(delays):
        if ws.exists():
            shutil.rmtree(ws)
        if seed_ws is not None:
            shutil.copytree(seed_ws, ws)
        st["trials"] += 1
        try:
            st["killed_running"] += _kill_at(args_for(ws), float(delay))
            assert_nothing_half_written_trusted(ws)
            r = run_cli(*args_for(ws))
            assert r.returncode == 0, f"rerun after kill at {delay:.2f} s failed: {r.stderr}"
            assert "Traceback" not in r.stderr
            check(ws)
            assert not (ws / ".lock").exists()
            assert not list((ws / stage).rglob(".*.tmp*")) if (ws / stage).exists() else True
        except Exception as e:
            st["failures"] += 1
            raise AssertionError(f"{stage} trial {k} (kill at {delay:.2f} s of {duration:.2f} s): {e}") from None
        shutil.rmtree(ws, ignore_errors=True)
    print(f"\nKILL FIGURES {stage} {json.dumps(st)} window {window[0]:.2f}-{window[1]:.2f} s", flush=True)


# ----------------------------------------------------------------------------- fixtures
@pytest.fixture(scope="module")
def flow(tmp_path_factory):
    """Inputs and uninterrupted reference runs of tile → segment → count → report, with timings."""
    from orchard_yield.io import write_cloud
    from orchard_yield.synth import generate_tile

    d = tmp_path_factory.mktemp("kill")
    cloud, _ = generate_tile(seed=11, sensor="TLS", n_points=25_000)
    write_cloud(d / "block.ply", cloud)
    ref = d / "ws"  # built here, then moved to ws_ref: trials run at d / "ws" (same absolute paths)
    args = {
        "tile": lambda ws: ["tile", d / "block.ply", "-w", ws, *TILE],
        "segment": lambda ws: ["segment", "-w", ws, "--device", "cpu"],
        "count": lambda ws: ["count", "-w", ws],
        "report": lambda ws: ["report", ws],
    }
    times, before = {}, {}
    for st, a in args.items():
        before[st] = d / f"before_{st}"
        if ref.exists():
            shutil.copytree(ref, before[st])
        times[st] = _timed(a(ref), ref / ".lock")
    ref = ref.rename(d / "ws_ref")
    return {"dir": d, "ref": ref, "args": args, "times": times, "before": before, "ws": d / "ws"}


def _check_same(flow, stage):
    def check(ws: Path) -> None:
        assert stage_bytes(ws, stage) == stage_bytes(flow["ref"], stage)
        assert _manifest_core(ws, stage) == _manifest_core(flow["ref"], stage)

    return check


def _run_stage_kills(flow, stage, trials):
    seed = flow["before"][stage] if flow["before"][stage].exists() else None
    kill_loop(stage, flow["args"][stage], seed, flow["ws"], flow["times"][stage], trials, _check_same(flow, stage))


@pytest.mark.parametrize("stage", ["tile", "segment", "count", "report"])
def test_kill_and_rerun_is_byte_identical(flow, stage):
    _run_stage_kills(flow, stage, FAST_TRIALS[stage])


@pytest.mark.slow
@pytest.mark.parametrize("stage", ["tile", "segment", "count", "report"])
def test_kill_many_moments(flow, stage):
    _run_stage_kills(flow, stage, SLOW_TRIALS)


# ----------------------------------------------------------------------------- train
TRAIN_CFG = """
seed: 3
epochs: 2
threads: 1
device: cpu
model: {width: 0.125, stem_kernel: 3, voxel_size: 0.04}
augment: {elastic_granularity_m: [0.05, 0.1]}
"""


@pytest.fixture(scope="module")
def train_setup(tmp_path_factory):
    sys.path.insert(0, str(Path(__file__).parent))
    from test_train import toy_tile

    from orchard_yield.io.hops import write_tile

    d = tmp_path_factory.mktemp("killtrain")
    for split, n in (("train", 2), ("val", 1)):
        for j in range(n):
            write_tile(d / "data" / split / "TLS" / f"t{j}.ply", toy_tile(100 * (split == "val") + j))
    (d / "cfg.yaml").write_text(TRAIN_CFG)
    ref = d / "ref"
    t = _timed(_train_args(d, ref, resume=False), ref / "config.yaml")
    return d, ref, t


def _train_args(d: Path, run: Path, resume: bool) -> list:
    return ["train", "--data", d / "data", "--config", d / "cfg.yaml", "--out", run] + (["--resume"] if resume else [])


def _train_state(run: Path) -> tuple[dict, list[dict]]:
    import torch

    ck = torch.load(run / "last.pt", map_location="cpu", weights_only=True)
    hist = [{k: v for k, v in r.items() if k not in ("seconds", "s_per_it")} for r in ck["history"]]
    return ck, hist


def _train_loop(train_setup, trials, tmp_path):
    import torch

    d, ref, duration = train_setup
    ck_ref, hist_ref = _train_state(ref)
    best_ref = torch.load(ref / "best.pt", map_location="cpu", weights_only=True)
    st = STATS.setdefault("train", {"trials": 0, "killed_running": 0, "failures": 0})
    for k, delay in enumerate(_delays("train", duration, trials)):
        run = tmp_path / f"run{k}"
        st["trials"] += 1
        try:
            st["killed_running"] += _kill_at(_train_args(d, run, resume=False), float(delay))
            if (run / "last.pt").exists():  # what was written is complete: it loads, and epochs are whole
                ck, _ = _train_state(run)
                assert 1 <= ck["epoch"] <= 2 and len(ck["history"]) == ck["epoch"]
            r = run_cli(*_train_args(d, run, resume=(run / "last.pt").exists()))
            assert r.returncode == 0 and "Traceback" not in r.stderr, r.stderr
            ck, hist = _train_state(run)
            for name, v in ck_ref["model"].items():
                assert torch.equal(v, ck["model"][name]), name
            assert hist == hist_ref
            best = torch.load(run / "best.pt", map_location="cpu", weights_only=True)
            assert all(torch.equal(v, best["state_dict"][n]) for n, v in best_ref["state_dict"].items())
            assert not list(run.glob(".*tmp*"))
        except Exception as e:
            st["failures"] += 1
            raise AssertionError(f"train trial {k} (kill at {delay:.2f} s of {duration[1]:.2f} s): {e}") from None
        shutil.rmtree(run, ignore_errors=True)
    print(f"\nKILL FIGURES train {json.dumps(st)} window {duration[0]:.2f}-{duration[1]:.2f} s", flush=True)


def test_kill_train_and_resume_gives_same_weights(train_setup, tmp_path):
    _train_loop(train_setup, FAST_TRIALS["train"], tmp_path)


@pytest.mark.slow
def test_kill_train_many_moments(train_setup, tmp_path):
    _train_loop(train_setup, SLOW_TRIALS, tmp_path)


# ----------------------------------------------------------------------------- reconstruct
RECON_CFG = "threads: 1\nmax_num_features: 1500\nmax_image_size: 320\ndense_max_image_size: 320\n"


@pytest.fixture(scope="module")
def recon_setup(tmp_path_factory):
    pytest.importorskip("pycolmap")
    from reconstruct_scene import render_views

    d = tmp_path_factory.mktemp("killrec")
    truth = render_views(d, "uav", 8, 320, 240, seed=0)
    c = truth["centres"]
    dist = float(np.linalg.norm(np.subtract(c["uav_000.jpg"], c["uav_007.jpg"])))
    (d / "rec.yaml").write_text(RECON_CFG + f"scale_from: 'distance:uav_000.jpg,uav_007.jpg,{dist}'\n")
    ref = d / "ref"
    t = _timed(_recon_args(d, ref), ref / ".lock")
    return d, ref, t


def _recon_args(d: Path, ws: Path) -> list:
    return ["reconstruct", d / "images" / "uav", "-w", ws, "--config", d / "rec.yaml", "--no-dense"]


def _recon_check(ref: Path):
    from orchard_yield.io import read_cloud

    ref_rep = json.loads((ref / "reconstruct" / "report.json").read_text())

    def check(ws: Path) -> None:
        rep = json.loads((ws / "reconstruct" / "report.json").read_text())
        m = json.loads((ws / "reconstruct" / "manifest.json").read_text())
        assert m["key"] == json.loads((ref / "reconstruct" / "manifest.json").read_text())["key"]
        assert rep["sparse"]["registered_images"] >= min(7, ref_rep["sparse"]["registered_images"])
        for f in ("cloud.ply", "cloud.laz"):
            assert len(read_cloud(ws / "reconstruct" / f)) == rep["cloud_points"]
        assert abs(rep["cloud_points"] - ref_rep["cloud_points"]) <= 0.2 * ref_rep["cloud_points"]

    return check


def test_kill_reconstruct_and_rerun_completes(recon_setup, tmp_path):
    d, ref, t = recon_setup
    kill_loop("reconstruct", lambda ws: _recon_args(d, ws), None, tmp_path / "ws", t, FAST_TRIALS["reconstruct"],
              _recon_check(ref))


@pytest.mark.slow
def test_kill_reconstruct_many_moments(recon_setup, tmp_path):
    d, ref, t = recon_setup
    kill_loop("reconstruct", lambda ws: _recon_args(d, ws), None, tmp_path / "ws", t, SLOW_TRIALS, _recon_check(ref))


# ----------------------------------------------------------------------------- two runs, one workspace
def test_second_run_on_a_busy_workspace_stops_at_once(flow, tmp_path):
    """A process holding the workspace (through the project's own lock, as every stage takes it) makes a
    real tile run stop at once, exit 2, one line; afterwards the workspace is usable and unchanged.
    (A real segment run on this tiny workspace can finish before the second command has even started.)"""
    ws = tmp_path / "ws"
    shutil.copytree(flow["before"]["segment"], ws)
    env = dict(os.environ, ORCHARD_YIELD_QUIET="1")
    holder_code = ("import sys, time\nfrom orchard_yield.runtime.workspace import Workspace\n"
                   "with Workspace(sys.argv[1]).lock('orchard-yield segment'):\n"
                   "    print('locked', flush=True)\n    time.sleep(120)\n")  # fmt: skip
    holder = subprocess.Popen([sys.executable, "-c", holder_code, str(ws)], stdout=subprocess.PIPE,
                              stderr=subprocess.PIPE, env=env, text=True, start_new_session=True)  # fmt: skip
    try:
        assert holder.stdout.readline().strip() == "locked"
        assert (ws / ".lock").exists()
        t1 = time.perf_counter()
        r = run_cli(*flow["args"]["tile"](ws))
        took = time.perf_counter() - t1
        assert r.returncode == 2, r.stderr
        assert f"in use by process {holder.pid}" in r.stderr and "orchard-yield segment" in r.stderr
        assert "Traceback" not in r.stderr and len(r.stderr.strip().splitlines()) <= 3
        assert holder.poll() is None, "the first run was disturbed"
        assert took < flow["times"]["tile"][1] + 5  # it did not wait for the holder
    finally:
        holder.kill()
        holder.wait()
    assert stage_bytes(ws, "tile") == stage_bytes(flow["ref"], "tile")  # the refused run changed nothing
    # the holder died without releasing: its lock is stale, and the next real run takes it over
    r = run_cli(*flow["args"]["segment"](ws))
    assert r.returncode == 0, r.stderr
    assert stage_bytes(ws, "segment") == stage_bytes(flow["ref"], "segment")


def test_zz_print_figures():
    """Prints the trial figures (for docs/reliability.md); always passes."""
    print("\nKILL FIGURES", json.dumps(STATS, sort_keys=True))
