"""`orchard-yield run`: the whole flow from a cloud, resume, --rerun-from / --end-with / --dry-run,
pipeline validation, batches with a failing unit, and Dask."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from conftest import run_cli

from orchard_yield.synth import generate_tile


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    """Two small TLS blocks and a pipeline; segment runs the shipped model (real trees and fruits to count,
    and faster than a random-weight model, whose every point is an apple for HDBSCAN to cluster)."""
    d = tmp_path_factory.mktemp("pipe")
    from orchard_yield.io import write_cloud

    for k in range(2):
        cloud, _ = generate_tile(seed=11 + k, sensor="TLS", n_points=25_000)
        write_cloud(d / f"block{k}.ply", cloud)
    (d / "p.yaml").write_text(
        "name: test\nstages:\n  tile: {tile_size: 4.0, overlap: 1.0}\n"
        "  segment: {model: default}\n  count: {density: 0.808}\n"
    )
    return d


def _bytes(ws: Path, stages=("tile", "segment", "count")) -> dict[str, bytes]:
    out = {}
    for st in stages:
        for p in sorted((ws / st).rglob("*")):
            if p.is_file() and p.name != "manifest.json" and ".work" not in p.parts:
                out[str(p.relative_to(ws))] = p.read_bytes()
    return out


def _outcomes(stderr: str) -> dict[str, str]:
    got = {}
    for line in stderr.splitlines():
        parts = line.split()
        if len(parts) >= 2 and parts[0] in ("reconstruct", "tile", "segment", "count", "report"):
            if parts[1] in ("ran", "skipped", "would", "not"):
                got[parts[0]] = " ".join(parts[1:3]) if parts[1] in ("would", "not") else parts[1]
    return got


def test_whole_flow_resume_and_rerun_from(setup):
    d = setup
    ws = d / "ws"
    env = {"ORCHARD_YIELD_QUIET": "0"}
    r = run_cli("run", d / "block0.ply", "-w", ws, "--pipeline", d / "p.yaml", env=env)
    assert r.returncode == 0, r.stderr
    assert _outcomes(r.stderr) == {"reconstruct": "not needed", "tile": "ran", "segment": "ran", "count": "ran",
                                   "report": "ran"}  # fmt: skip
    for f in ("segment/labeled.ply", "segment/instances.parquet", "count/per_tree.csv", "report/report.html"):
        assert (ws / f).exists(), f
    first = _bytes(ws)
    r = run_cli("run", d / "block0.ply", "-w", ws, "--pipeline", d / "p.yaml", env=env)
    assert r.returncode == 0 and _outcomes(r.stderr)["segment"] == "skipped"
    assert _bytes(ws) == first
    r = run_cli("run", d / "block0.ply", "-w", ws, "--pipeline", d / "p.yaml", "--rerun-from", "count",
                "--dry-run", env=env)  # fmt: skip
    got = _outcomes(r.stderr)
    assert got["tile"] == "would skip" and got["segment"] == "would skip" and got["count"] == "would run"
    r = run_cli("run", d / "block0.ply", "-w", ws, "--pipeline", d / "p.yaml", "--rerun-from", "count", env=env)
    got = _outcomes(r.stderr)
    assert got["segment"] == "skipped" and got["count"] == "ran"
    assert _bytes(ws) == first  # deterministic: the rerun gives the same bytes


def _run_to_tile(d: Path, ws: Path, env: dict) -> None:
    """`run block1.ply -w WS --end-with tile` with the fixture's pipeline."""
    r = run_cli("run", d / "block1.ply", "-w", ws, "--pipeline", d / "p.yaml", "--end-with", "tile", env=env)
    assert r.returncode == 0, r.stderr


def test_end_with_and_option_change_dry_run(setup, tmp_path):
    d = setup
    ws = tmp_path / "ws"
    env = {"ORCHARD_YIELD_QUIET": "0"}
    _run_to_tile(d, ws, env)
    assert (ws / "tile" / "manifest.json").exists() and not (ws / "segment").exists()
    p2 = tmp_path / "p2.yaml"
    p2.write_text((d / "p.yaml").read_text().replace("overlap: 1.0", "overlap: 1.5"))
    before = (ws / "tile" / "manifest.json").read_bytes()
    r = run_cli("run", d / "block1.ply", "-w", ws, "--pipeline", p2, "--dry-run", env=env)
    assert r.returncode == 0 and "overlap 1.0 → 1.5" in r.stderr
    got = _outcomes(r.stderr)
    assert got["tile"] == "would run" and got["segment"] == "would run"
    assert (ws / "tile" / "manifest.json").read_bytes() == before


@pytest.mark.parametrize(
    "text, needle",
    [
        ("name: x\nstages:\n  tile:\n    tile_size: 8\n    voxel: 3\n", "line 5: 'stages.tile.voxel': unknown key"),
        ("name: x\nstagez:\n  tile: {}\n", "line 2: 'stagez': unknown key"),
        ("name: x\nstages:\n  segment:\n    workers: many\n", "line 4: 'stages.segment.workers'"),
        ("name: x\nstages:\n  tile: {tile_size: -1}\n", "--tile-size must be a positive"),
        ("name: x\nstages:\n  tile: {voxel_size: 0.02}\n", "'stages.tile.voxel_size': unknown key"),
        ("name: [unclosed\n", "not valid YAML"),
    ],
)
def test_bad_pipeline_names_key_and_line(setup, tmp_path, text, needle):
    p = tmp_path / "bad.yaml"
    p.write_text(text)
    r = run_cli("run", setup / "block0.ply", "-w", tmp_path / "ws", "--pipeline", p)
    assert r.returncode == 2, r.stderr
    assert needle in r.stderr and "Traceback" not in r.stderr
    assert not (tmp_path / "ws" / "tile").exists()


def test_batch_failing_unit_fails_alone_and_is_retried(setup, tmp_path):
    d = setup
    (tmp_path / "p.yaml").write_text((d / "p.yaml").read_text())
    batch = tmp_path / "batch.yaml"
    batch.write_text(
        "name: season\npipeline: p.yaml\ntitle: Test farm\nout: reports\nunits:\n"
        f"  - {{block: A, date: 2026-07-15, input: {d / 'block0.ply'}, workspace: ws/A1}}\n"
        f"  - {{block: B, date: 2026-07-15, input: {tmp_path / 'missing.ply'}, workspace: ws/B1}}\n"
    )
    r = run_cli("run", "--batch", batch)
    assert r.returncode != 0
    assert "1 of 2 batch units failed" in r.stderr and "missing.ply" in r.stderr
    assert (tmp_path / "ws/A1/count/manifest.json").exists()
    assert (tmp_path / "reports" / "report.html").exists()
    a_bytes = _bytes(tmp_path / "ws/A1")
    from orchard_yield.io import read_cloud, write_cloud

    write_cloud(tmp_path / "missing.ply", read_cloud(d / "block1.ply"))
    r = run_cli("run", "--batch", batch, env={"ORCHARD_YIELD_QUIET": "0"})
    assert r.returncode == 0, r.stderr
    assert (tmp_path / "ws/B1/count/manifest.json").exists()
    assert _bytes(tmp_path / "ws/A1") == a_bytes
    logs = (tmp_path / "ws/A1/logs/segment.jsonl").read_text().splitlines()
    assert json.loads(logs[-1])["event"] == "skip"


def test_dask_local_cluster_gives_identical_bytes(setup, tmp_path):
    d = setup
    ref = tmp_path / "ref"
    r = run_cli("run", d / "block1.ply", "-w", ref, "--pipeline", d / "p.yaml", "--end-with", "segment")
    assert r.returncode == 0, r.stderr
    ws = tmp_path / "dask"
    r = run_cli("run", d / "block1.ply", "-w", ws, "--pipeline", d / "p.yaml", "--end-with", "segment",
                "--dask", "local:2")  # fmt: skip
    assert r.returncode == 0, r.stderr
    assert _bytes(ws, ("segment",)) == _bytes(ref, ("segment",))
    assert json.loads((ws / "segment" / "manifest.json").read_text())["counts"]["tiles"] >= 2


def test_a_video_file_is_an_image_input(tmp_path):
    """`run FLIGHT.mp4` starts with reconstruct (frames extracted there), like a folder of photos."""
    from orchard_yield.errors import InputError
    from orchard_yield.pipeline import input_kind

    (tmp_path / "flight.MP4").write_bytes(b"\0")
    assert input_kind(tmp_path / "flight.MP4") == "images"
    (tmp_path / "notes.txt").write_text("x")
    with pytest.raises(InputError, match="neither a folder of images, a video nor"):
        input_kind(tmp_path / "notes.txt")


def test_run_without_input_continues_a_tiled_workspace(setup, tmp_path):
    """`run -w WS` with no INPUT on a workspace tiled from a cloud: tile takes the cloud it was made from."""
    d = setup
    ws = tmp_path / "ws"
    env = {"ORCHARD_YIELD_QUIET": "0"}
    _run_to_tile(d, ws, env)
    r = run_cli("run", "-w", ws, "--pipeline", d / "p.yaml", "--dry-run", env=env)
    assert r.returncode == 0, r.stderr
    got = _outcomes(r.stderr)
    assert got["tile"] == "would skip" and got["segment"] == "would run", r.stderr
    r = run_cli("run", "-w", ws, "--pipeline", d / "p.yaml", env=env)
    assert r.returncode == 0, r.stderr
    assert _outcomes(r.stderr)["tile"] == "skipped" and (ws / "count" / "per_tree.csv").is_file()


def test_defaults_are_a_pipeline_file_that_loads_back(tmp_path):
    """`orchard-yield defaults` prints every option; read back it gives the same options (camera_model left
    unset, so that giving only camera_params still picks the model from their count)."""
    import yaml

    from orchard_yield.config import PipelineSpec, defaults_yaml, load_pipeline

    p = tmp_path / "defaults.yaml"
    p.write_text(defaults_yaml())
    assert yaml.safe_load(p.read_text())["stages"]["reconstruct"]["camera_model"] is None
    assert load_pipeline(p) == PipelineSpec()
    doc = yaml.safe_load(p.read_text())
    doc["stages"]["reconstruct"]["camera_params"] = [500.0, 500.0, 320.0, 240.0]
    p.write_text(yaml.safe_dump(doc))
    assert load_pipeline(p).stages.reconstruct.camera_model == "PINHOLE"
