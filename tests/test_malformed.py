"""A corpus of malformed inputs (built by tests/corpus.py): each gives ONE line, the documented exit
code (2 bad input, 1 processing), no traceback, and leaves the workspace usable (a good run succeeds)."""

from __future__ import annotations

import json
import shutil
import sys
from pathlib import Path

import numpy as np
import pytest
from conftest import run_cli
from typer.testing import CliRunner

sys.path.insert(0, str(Path(__file__).parent))
import corpus  # noqa: E402

from orchard_yield.cli import app  # noqa: E402
from orchard_yield.io import write_cloud  # noqa: E402

TILE = ["--tile-size", "4"]


def _invoke(*args) -> tuple[int, str]:
    """The real CLI entry point in-process (a subprocess per corpus case would take minutes on 2 cores).

    An exception that escapes the CLI would be printed as a traceback: it shows up as ``res.exception``."""
    res = CliRunner().invoke(app, [str(a) for a in args])
    if res.exception is not None and not isinstance(res.exception, SystemExit):
        raise AssertionError(f"uncaught {type(res.exception).__name__}: {res.exception}") from res.exception
    return res.exit_code, res.output


def _one_error_line(out: str) -> str:
    lines = [ln for ln in out.strip().splitlines() if ln.strip()]
    assert "Traceback" not in out, out
    errs = [ln for ln in lines if ln.startswith("error:")]
    assert len(errs) == 1, out
    # rich may wrap a long line; what matters is one message, not a dump
    assert len(lines) <= 3, out
    return " ".join(out.split())


def _stage_bytes(ws: Path, stage: str) -> dict[str, bytes]:
    return {str(p.relative_to(ws)): p.read_bytes() for p in sorted((ws / stage).rglob("*"))
            if p.is_file() and ".work" not in p.parts}  # fmt: skip


@pytest.fixture(scope="module")
def good(tmp_path_factory):
    d = tmp_path_factory.mktemp("good")
    write_cloud(d / "good.laz", corpus.small_cloud(3000, seed=2))
    ws = d / "ws"
    code, out = _invoke("tile", d / "good.laz", "-w", ws, *TILE)
    assert code == 0, out
    return d, ws


@pytest.fixture(scope="module")
def bad_dir(tmp_path_factory):
    return tmp_path_factory.mktemp("corpus")


@pytest.mark.parametrize("case", sorted(corpus.CLOUD_CASES))
def test_bad_cloud_one_line_exit_2_workspace_kept(case, good, bad_dir):
    d, ws = good
    builder, needle = corpus.CLOUD_CASES[case]
    bad = builder(bad_dir)
    before = _stage_bytes(ws, "tile")  # manifest included: a failed run must not cost the finished stage
    code, out = _invoke("tile", bad, "-w", ws, *TILE)
    assert code == 2, (case, out)
    msg = _one_error_line(out)
    assert needle.lower() in msg.lower(), (case, msg)
    assert bad.name in msg, (case, msg)  # the message names the file
    assert _stage_bytes(ws, "tile") == before, case
    assert not (ws / ".lock").exists()
    code, out = _invoke("tile", d / "good.laz", "-w", ws, *TILE)  # still usable: up to date, nothing redone
    assert code == 0, out
    assert _stage_bytes(ws, "tile") == before


@pytest.mark.parametrize("case", sorted(corpus.DEGENERATE_CASES))
def test_degenerate_but_valid_clouds_tile(case, bad_dir, tmp_path):
    p = corpus.DEGENERATE_CASES[case](bad_dir)
    code, out = _invoke("tile", p, "-w", tmp_path / "ws", *TILE)
    assert code == 0, (case, out)
    m = json.loads((tmp_path / "ws" / "tile" / "manifest.json").read_text())
    assert m["counts"]["points"] >= 1 and m["counts"]["tiles"] >= 1


def test_real_subprocess_prints_no_traceback(good, bad_dir):
    """One real process per exit path, stderr checked for a traceback."""
    d, ws = good
    r = run_cli("tile", corpus.ply_lying_count(bad_dir), "-w", ws, *TILE)
    assert r.returncode == 2 and "Traceback" not in r.stderr and "promises" in r.stderr
    r = run_cli("segment", "-w", ws, "--model", corpus.model_cut_in_half(_tiny_model(bad_dir), bad_dir))
    assert r.returncode == 2 and "Traceback" not in r.stderr and "half.pt" in r.stderr, r.stderr


def _tiny_model(d: Path) -> Path:
    p = d / "tiny.pt"
    if not p.exists():
        import torch

        from orchard_yield.nn.config import ModelConfig
        from orchard_yield.nn.inference import save_model
        from orchard_yield.nn.model import HAPT3D

        torch.manual_seed(0)
        cfg = ModelConfig(width=0.125, stem_kernel=3, voxel_size=0.04)
        save_model(p, HAPT3D(cfg), cfg, {})
    return p


@pytest.mark.parametrize("which", ["half", "text", "missing", "folder"])
def test_bad_model_file(which, good, bad_dir):
    d, ws = good
    model = {"half": lambda: corpus.model_cut_in_half(_tiny_model(bad_dir), bad_dir),
             "text": lambda: corpus.model_not_torch(bad_dir),
             "missing": lambda: bad_dir / "nope.pt", "folder": lambda: bad_dir}[which]()  # fmt: skip
    code, out = _invoke("segment", "-w", ws, "--model", model)
    assert code == 2, out
    msg = _one_error_line(out)
    assert "model" in msg
    assert not (ws / "segment" / "manifest.json").exists()


@pytest.mark.parametrize("case", sorted(corpus.BAD_TRAIN_CONFIGS))
def test_bad_train_config_cli(case, tmp_path):
    text, needle = corpus.BAD_TRAIN_CONFIGS[case]
    cfg = tmp_path / "bad.yaml"
    cfg.write_text(text)
    code, out = _invoke("train", "--data", tmp_path, "--config", cfg, "--out", tmp_path / "run")
    assert code == 2, out
    assert needle in _one_error_line(out)
    assert not (tmp_path / "run").exists()


@pytest.mark.parametrize("case", sorted(corpus.BAD_RECONSTRUCT_CONFIGS))
def test_bad_reconstruct_config_cli(case, tmp_path):
    text, needle = corpus.BAD_RECONSTRUCT_CONFIGS[case]
    cfg = tmp_path / "bad.yaml"
    cfg.write_text(text)
    (tmp_path / "imgs").mkdir()
    code, out = _invoke("reconstruct", tmp_path / "imgs", "-w", tmp_path / "ws", "--config", cfg)
    assert code == 2, out
    assert needle in _one_error_line(out)


def test_bad_pipeline_wrong_types_and_unknown_keys(good, tmp_path):
    d, _ = good
    for text, needle in [("name: x\nstages:\n  count: {density: heavy}\n", "density"),
                         ("name: x\nstages:\n  tile: {tile_size: 4}\n  colour: {}\n", "stages.colour"),
                         ("name: x\nstages: [tile, segment]\n", "stages")]:  # fmt: skip
        p = tmp_path / "p.yaml"
        p.write_text(text)
        code, out = _invoke("run", d / "good.laz", "-w", tmp_path / "ws", "--pipeline", p)
        assert code == 2, out
        assert needle in _one_error_line(out), out


# ----------------------------------------------------------------------------- images
@pytest.fixture(scope="module")
def photos(tmp_path_factory):
    pytest.importorskip("pycolmap")
    from reconstruct_scene import render_views

    root = tmp_path_factory.mktemp("ph")
    render_views(root, "uav", 3, 160, 120, seed=0)
    return root / "images" / "uav"


def test_zero_byte_truncated_and_garbage_exif_jpegs(photos, tmp_path):
    from orchard_yield.photogrammetry.images import scan_photos

    d = tmp_path / "imgs"
    d.mkdir()
    srcs = sorted(photos.glob("*.jpg"))
    shutil.copy(srcs[0], d / "a.jpg")
    corpus.jpeg_garbage_exif(srcs[1], d)
    corpus.jpeg_zero_byte(d)
    corpus.jpeg_truncated(srcs[2], d)
    ps = scan_photos(d, min_images=1)
    names = {p.name for p in ps.photos}
    assert "garbage_exif.jpg" in names and "a.jpg" in names  # garbage EXIF: usable, no GPS from it
    assert next(p for p in ps.photos if p.name == "garbage_exif.jpg").gps is None
    left = " ".join(map(str, ps.left_out))
    assert "zero.jpg" in left and "truncated.jpg" in left
    # the CLI: too few usable images is one line, exit 2, listing what was left out
    code, out = _invoke("reconstruct", d, "-w", tmp_path / "ws", "--no-dense")
    assert code == 2
    msg = _one_error_line(out)
    assert "usable" in msg and "zero.jpg" in msg


# ----------------------------------------------------------------------------- hand-edited manifests
def _manifest(ws: Path, stage: str) -> Path:
    return ws / stage / "manifest.json"


@pytest.mark.parametrize("edit", ["garbage", "key", "output_hash", "output_path", "counts", "truncated"])
def test_hand_edited_manifest_is_never_trusted(edit, good, tmp_path):
    d, ws0 = good
    ws = tmp_path / "ws"
    shutil.copytree(ws0, ws)
    before = _stage_bytes(ws, "tile")
    mp = _manifest(ws, "tile")
    m = json.loads(mp.read_text())
    if edit == "garbage":
        mp.write_text("{not json")
    elif edit == "truncated":
        mp.write_bytes(mp.read_bytes()[:100])
    else:
        if edit == "key":
            m["key"] = "0" * 32
        elif edit == "output_hash":
            m["outputs"]["index"]["hash"] = "f" * 32
        elif edit == "output_path":
            m["outputs"]["index"]["path"] = "../../../etc/passwd"
        elif edit == "counts":
            m["counts"]["points"] = 10**9
        mp.write_text(json.dumps(m, indent=2))
    # a later stage refuses to read an untrusted manifest and says what to do
    code, out = _invoke("segment", "-w", ws, "--model", _tiny_model(tmp_path))
    assert code == 2, out
    msg = _one_error_line(out)
    assert "edited by hand" in msg and "orchard-yield tile" in msg
    # the stage itself reruns (and gives the same bytes)
    code, out = _invoke("tile", d / "good.laz", "-w", ws, *TILE, "--dry-run")
    assert code == 0
    code, out = _invoke("tile", d / "good.laz", "-w", ws, *TILE)
    assert code == 0, out
    after = _stage_bytes(ws, "tile")
    assert {k: v for k, v in after.items() if not k.endswith("manifest.json")} == {
        k: v for k, v in before.items() if not k.endswith("manifest.json")}
    assert json.loads(mp.read_text())["counts"] == json.loads(before["tile/manifest.json"])["counts"]


def test_output_edited_by_hand_same_size_is_detected_by_dependants(good, tmp_path):
    """An output's bytes changed behind the manifest's back: the next stage's key (input hashes) changes."""
    from orchard_yield.runtime.workspace import Workspace

    d, ws0 = good
    ws = tmp_path / "ws"
    shutil.copytree(ws0, ws)
    idx = ws / "tile" / "tiles.parquet"
    w = Workspace(ws)
    h0 = w.file_hash(idx)
    raw = bytearray(idx.read_bytes())
    raw[len(raw) // 2] ^= 0x01
    idx.write_bytes(bytes(raw))
    assert w.file_hash(idx) != h0  # hash cache keyed by size AND mtime: not fooled


def test_corrupt_workspace_json_and_lock(good, tmp_path):
    d, ws0 = good
    ws = tmp_path / "ws"
    shutil.copytree(ws0, ws)
    (ws / ".lock").write_text("garbage")  # a lock cut short by a power cut: stale, taken over
    code, out = _invoke("tile", d / "good.laz", "-w", ws, *TILE)
    assert code == 0, out
    (ws / "workspace.json").write_text("{broken")
    code, out = _invoke("tile", d / "good.laz", "-w", ws, *TILE)
    assert code == 2 and "workspace.json" in _one_error_line(out)
    (ws / "workspace.json").unlink()
    code, out = _invoke("tile", d / "good.laz", "-w", ws, *TILE)
    assert code == 0, out


def test_nan_rows_mixed_in_are_dropped_not_fatal(tmp_path):
    c = corpus.small_cloud(2000)
    c.xyz[::10] = [np.nan, np.inf, -np.inf]
    write_cloud(tmp_path / "mixed.ply", c)
    code, out = _invoke("tile", tmp_path / "mixed.ply", "-w", tmp_path / "ws", *TILE)
    assert code == 0, out
    m = json.loads((tmp_path / "ws" / "tile" / "manifest.json").read_text())
    assert m["counts"]["dropped_non_finite"] == 200


def test_from_absolute_with_some_inf_rows_keeps_the_finite_ones():
    from orchard_yield.cloud import PointCloud

    xyz = corpus.small_cloud(100).absolute
    xyz[0] = [np.nan, np.inf, -np.inf]
    c = PointCloud.from_absolute(xyz)
    assert np.isfinite(c.absolute[1:]).all()


@pytest.mark.parametrize("case", sorted(corpus.REAL_LAS_CASES))
def test_real_world_las_variants_tile_with_their_fields(case, bad_dir, tmp_path):
    """LAS 1.4 formats 6-10, all-zero classification, extra bytes, huge coordinates, odd scales (#17):
    `tile` succeeds, read in small chunks, and every point keeps its fields and coordinates."""
    from orchard_yield.io import read_cloud
    from orchard_yield.stages.tile import load_tile

    p = corpus.REAL_LAS_CASES[case](bad_dir)
    ws = tmp_path / "ws"
    code, out = _invoke("tile", p, "-w", ws, *TILE, "--chunk-points", "1000")
    assert code == 0, (case, out)
    info = json.loads((ws / "tile" / "cloud.json").read_text())
    src = read_cloud(p)
    assert info["points"] == len(src) and "classification" in info["fields"]
    assert set(info["fields"]) == set(src.fields)
    got_xyz = np.zeros((len(src), 3))
    got_cls = np.full(len(src), -1)
    for f in sorted((ws / "tile" / "tiles").glob("*.npz")):
        t = load_tile(f)
        core = t["border_distance"] >= 0
        got_xyz[t["point_index"][core]] = (t["xyz"] + t["offset"])[core]
        got_cls[t["point_index"][core]] = t["field_classification"][core]
    assert np.abs(got_xyz - src.absolute).max() < 1e-6
    assert np.array_equal(got_cls, src.fields["classification"])
