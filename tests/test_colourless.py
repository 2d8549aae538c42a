"""Colourless input (issue 16): ``model.input_features``, intensity through preprocess, augment, LAS and
segment's choice of the colourless model for a cloud without colour."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from orchard_yield.cloud import PointCloud
from orchard_yield.nn.config import ModelConfig
from orchard_yield.nn.preprocess import normalised_intensity, prepare_tile

CFG = dict(width=0.25, stem_kernel=3, voxel_size=0.05)


def _cloud(n: int = 2000, seed: int = 0):
    rng = np.random.default_rng(seed)
    xyz = rng.uniform([0, 0, 0], [2, 2, 2], (n, 3))
    rgb = rng.integers(0, 256, (n, 3), dtype=np.uint8)
    inten = rng.uniform(0.05, 0.6, n).astype(np.float32)
    return xyz, rgb, inten


def test_rgb_features_are_the_voxel_mean_colour_and_ignore_intensity() -> None:
    xyz, rgb, inten = _cloud()
    cfg = ModelConfig(**CFG)
    assert cfg.input_features == "rgb"
    a = prepare_tile(xyz, rgb, cfg)
    b = prepare_tile(xyz, rgb, cfg, intensity=inten)
    assert np.array_equal(a.feats.numpy(), b.feats.numpy())
    inv = a.inverse.numpy()
    want = np.zeros((a.n_voxels, 3))
    np.add.at(want, inv, rgb / 255.0)
    want /= np.bincount(inv)[:, None]
    assert np.allclose(a.feats.numpy(), want, atol=1e-6)
    with pytest.raises(Exception, match="colours"):
        prepare_tile(xyz, None, cfg)


def test_geometry_intensity_layout() -> None:
    xyz, rgb, inten = _cloud()
    cfg = ModelConfig(**CFG, input_features="geometry+intensity")
    b = prepare_tile(xyz, None, cfg, intensity=inten)
    f = b.feats.numpy()
    assert f.shape == (b.n_voxels, 3) and b.coords.shape[0] == b.n_voxels
    assert np.allclose(f[:, 1], 1.0) and np.allclose(f[:, 2], 1.0)  # intensity present, constant channel
    assert 0.0 <= f[:, 0].min() and f[:, 0].max() <= 1.0 and f[:, 0].std() > 0.05
    norm = normalised_intensity(inten, len(inten))
    inv = b.inverse.numpy()
    assert np.allclose(f[:, 0], np.bincount(inv, norm) / np.bincount(inv), atol=1e-6)
    # sensor units drop out: raw 16-bit counts give the same features as 0..1 floats
    counts = np.rint(inten.astype(np.float64) * 40000).astype(np.uint16)
    assert np.allclose(prepare_tile(xyz, None, cfg, intensity=counts).feats.numpy(), f, atol=2e-4)
    # colours are ignored; no intensity (or an all-zero one, as LAS files without it read) -> [0, 0, 1]
    assert np.array_equal(prepare_tile(xyz, rgb, cfg, intensity=inten).feats.numpy(), f)
    for missing in (None, np.zeros(len(xyz), np.uint16)):
        g = prepare_tile(xyz, None, cfg, intensity=missing).feats.numpy()
        assert np.array_equal(g, np.tile([0.0, 0.0, 1.0], (len(g), 1)).astype(np.float32))
    with pytest.raises(Exception, match="one value per point"):
        prepare_tile(xyz, None, cfg, intensity=inten[:10])


def test_geometry_layout_ignores_intensity() -> None:
    xyz, rgb, inten = _cloud()
    cfg = ModelConfig(**CFG, input_features="geometry")
    f = prepare_tile(xyz, rgb, cfg, intensity=inten).feats.numpy()
    assert np.array_equal(f, np.tile([0.0, 0.0, 1.0], (len(f), 1)).astype(np.float32))


def test_old_configs_and_the_shipped_model_load_as_rgb() -> None:
    from orchard_yield.nn.inference import load_model
    from orchard_yield.nn.resolve import default_model_path

    old = json.loads((default_model_path().parent / "default.json").read_text())["config"]
    assert "input_features" not in old
    assert ModelConfig.model_validate(old).input_features == "rgb"
    _, cfg, _ = load_model(default_model_path())
    assert cfg.input_features == "rgb"
    from pydantic import ValidationError

    with pytest.raises(ValidationError):
        ModelConfig(input_features="intensity")


def test_init_from_the_shipped_colour_weights() -> None:
    """A colourless recipe starts from default.pt: same architecture, 3 input channels."""
    from orchard_yield.nn.model import HAPT3D
    from orchard_yield.training.train import init_from, load_train_config

    cfg = load_train_config(Path(__file__).parents[1] / "configs" / "train" / "colourless_cpu.yaml")
    assert cfg.model.input_features == "geometry+intensity" and cfg.init == "default"
    model = HAPT3D(cfg.model)
    init_from(model, cfg)


def test_augment_jitters_intensity_and_leaves_points_and_colours_alone() -> None:
    from orchard_yield.training.augment import augment_tile

    xyz, rgb, inten = _cloud(3000)
    sem = np.ones(len(xyz), np.int32)
    with_i = PointCloud(xyz, np.zeros(3), rgb, {"semantic": sem, "intensity": inten})
    without = PointCloud(xyz, np.zeros(3), rgb, {"semantic": sem})
    a = augment_tile(with_i, np.random.default_rng(5))
    b = augment_tile(without, np.random.default_rng(5))
    assert np.array_equal(a.xyz, b.xyz) and np.array_equal(a.rgb, b.rgb)
    ai = a.fields["intensity"]
    assert ai.dtype == np.float32 and len(ai) == len(a) and np.all(ai > 0)
    assert np.isin(ai, inten).mean() < 0.01  # every value jittered
    ratio = np.median(ai) / np.median(inten)
    assert 0.8 < ratio < 1.25


def test_las_intensity_round_trip(tmp_path) -> None:
    from orchard_yield.io import iter_cloud, read_cloud, write_cloud

    xyz, rgb, inten = _cloud(1500)
    counts = np.arange(len(xyz), dtype=np.uint16) * 40
    c = PointCloud(xyz, np.zeros(3), rgb, {"intensity": counts, "semantic": np.ones(len(xyz), np.int32)})
    for ext in ("las", "laz"):
        write_cloud(tmp_path / f"c.{ext}", c)
        d = read_cloud(tmp_path / f"c.{ext}")
        assert d.fields["intensity"].dtype.kind in "iu"  # PointCloud keeps integer fields as int32
        assert np.array_equal(d.fields["intensity"], counts)
        assert "intensity" in next(iter_cloud(tmp_path / f"c.{ext}", 500)).fields
    # float 0..1 intensity (synth, PLY exports) is stored as 16-bit counts: same features
    write_cloud(tmp_path / "f.las", PointCloud(xyz, np.zeros(3), rgb, {"intensity": inten}))
    got = read_cloud(tmp_path / "f.las").fields["intensity"]
    assert np.allclose(got / 65535.0, inten, atol=1e-5)
    # a LAS without intensity reads as zeros: absent for the network
    write_cloud(tmp_path / "none.las", PointCloud(xyz, np.zeros(3), rgb, {}))
    z = read_cloud(tmp_path / "none.las").fields["intensity"]
    assert not z.any() and normalised_intensity(z, len(z)) is None


def test_cloudcompare_scalar_intensity_reads_as_intensity(tmp_path) -> None:
    from orchard_yield.io import read_cloud, write_cloud

    xyz, _, inten = _cloud(800)
    write_cloud(tmp_path / "cc.ply", PointCloud(xyz, np.zeros(3), None, {"scalar_Intensity": inten}))
    d = read_cloud(tmp_path / "cc.ply")
    assert "scalar_Intensity" not in d.fields and np.array_equal(d.fields["intensity"], inten)
    # a file with both keeps its own `intensity` and the alias as it is
    write_cloud(tmp_path / "both.ply", PointCloud(xyz, np.zeros(3), None, {"intensity": inten, "scalar_Intensity": 2 * inten}))
    d = read_cloud(tmp_path / "both.ply")
    assert np.array_equal(d.fields["intensity"], inten) and "scalar_Intensity" in d.fields


def _colourless_model(path: Path) -> Path:
    """A small randomly initialised geometry+intensity model, saved with the nn package's save_model."""
    import torch

    from orchard_yield.nn.inference import save_model
    from orchard_yield.nn.model import HAPT3D

    torch.manual_seed(0)
    cfg = ModelConfig(width=0.25, stem_kernel=3, voxel_size=0.03, input_features="geometry+intensity")
    save_model(path, HAPT3D(cfg), cfg, extra={"note": "random init for tests"})
    return path


@pytest.fixture(scope="module")
def synth_tiles(tmp_path_factory):
    """One small `synth --random` TLS tile with colour and the same tile without (both with intensity)."""
    from orchard_yield.synth.generate import generate

    d = tmp_path_factory.mktemp("synth")
    col = generate(d / "col", "TLS", tiles=1, seed=3, split="test", n_points=5000, ranges="train")[0]
    grey = generate(d / "grey", "TLS", tiles=1, seed=3, split="test", n_points=5000, ranges="train",
                    color=False)[0]  # fmt: skip
    return col, grey


def test_segment_picks_the_colourless_model_for_a_cloud_without_colour(synth_tiles, tmp_path, capsys,
                                                                      monkeypatch) -> None:  # fmt: skip
    from orchard_yield.stages.segment import SegmentOptions, run_segment
    from orchard_yield.stages.tile import TileOptions

    monkeypatch.setenv("ORCHARD_YIELD_QUIET", "0")  # the info line is the point
    col, grey = synth_tiles
    model = _colourless_model(tmp_path / "colourless.pt")
    tiles = TileOptions(tile_size=20.0, overlap=0.5)
    opts = SegmentOptions(device="cpu", colourless_model=str(model))
    run_segment(tmp_path / "ws", opts, cloud=grey, tile_options=tiles)
    m = json.loads((tmp_path / "ws" / "segment" / "manifest.json").read_text())
    choice = m["extra"]["model_choice"]
    assert choice["input_features"] == "geometry+intensity" and "no colour" in choice["chosen"]
    assert Path(choice["model"]) == model
    out = capsys.readouterr().err
    assert "using the colourless model" in out and "uniform grey" not in out
    # --model still overrides: the colour model on grey, with the warning
    from orchard_yield.nn.resolve import default_model_path

    run_segment(tmp_path / "ws2", opts.model_copy(update={"model": str(default_model_path())}), cloud=grey,
                tile_options=tiles)  # fmt: skip
    m2 = json.loads((tmp_path / "ws2" / "segment" / "manifest.json").read_text())
    assert m2["extra"]["model_choice"]["input_features"] == "rgb"
    assert m2["extra"]["model_choice"]["chosen"] == "--model"
    assert "uniform grey" in capsys.readouterr().err
    # a coloured cloud keeps the colour model and records no choice
    run_segment(tmp_path / "ws3", opts, cloud=col, tile_options=tiles)
    m3 = json.loads((tmp_path / "ws3" / "segment" / "manifest.json").read_text())
    assert "model_choice" not in m3["extra"]


def test_segment_tile_hands_the_intensity_to_the_network(synth_tiles, tmp_path) -> None:
    """segment_tile's result equals predict_tile's with the tile's intensity (and differs without it)."""
    from orchard_yield.io.hops import read_tile
    from orchard_yield.nn.inference import predict_tile
    from orchard_yield.stages.segment import NetworkPredictor, segment_tile

    _, grey = synth_tiles
    c = read_tile(grey)
    assert c.rgb is None and "intensity" in c.fields
    pred = NetworkPredictor(_colourless_model(tmp_path / "m.pt"), "cpu")
    n = len(c)
    tile = {"point_index": np.arange(n), "border_distance": np.ones(n, np.float32), "xyz": c.xyz,
            "field_intensity": c.fields["intensity"]}  # fmt: skip
    got = segment_tile(tile, pred)
    model, cfg, _ = pred.load()
    want = predict_tile(model, cfg, c.xyz, None, "cpu", intensity=c.fields["intensity"])
    assert np.array_equal(got["semantic"], want["semantic"])
    assert np.array_equal(got["confidence"], want["confidence"])
    without = predict_tile(model, cfg, c.xyz, None, "cpu")
    assert not np.array_equal(without["confidence"], want["confidence"])


def test_the_shipped_colourless_model_is_chosen_by_default(synth_tiles, tmp_path) -> None:
    """With orchard_yield/models/colourless.pt shipped, a cloud without colour gets it without options."""
    import torch

    from orchard_yield.nn.inference import colourless_model_path, load_model
    from orchard_yield.stages.segment import SegmentOptions, run_segment
    from orchard_yield.stages.tile import TileOptions

    p = colourless_model_path()
    if not p.exists():
        pytest.skip("no colourless model shipped")
    assert p.stat().st_size <= 25_000_000
    torch.load(p, weights_only=True)
    assert load_model(p)[1].input_features == "geometry+intensity"
    _, grey = synth_tiles
    run_segment(tmp_path / "ws", SegmentOptions(device="cpu"), cloud=grey,
                tile_options=TileOptions(tile_size=20.0, overlap=0.5))  # fmt: skip
    choice = json.loads((tmp_path / "ws" / "segment" / "manifest.json").read_text())["extra"]["model_choice"]
    assert Path(choice["model"]).resolve() == p.resolve() and "no colour" in choice["chosen"]
    # count says that a colourless cloud's fruit counts are not to be trusted, and the report shows it
    from orchard_yield.stages.count import CountOptions, load_count, run_count
    from orchard_yield.stages.report import run_report

    run_count(tmp_path / "ws", CountOptions(per_tree=True))
    note = load_count(tmp_path / "ws")["summary"]["fruit_note"]
    assert "no colour" in note and "not reliable" in note and "--calibration" in note
    html = run_report([tmp_path / "ws"], tmp_path / "report").read_text()
    assert "fruit counts not reliable" in html


def test_fruit_note_only_for_clouds_segmented_without_colour() -> None:
    from orchard_yield.stages.count import fruit_note

    assert fruit_note(None) is None  # no segment manifest
    assert fruit_note({"extra": {}}) is None  # a coloured cloud: segment records no model choice
    grey = fruit_note({"extra": {"model_choice": {"input_features": "rgb", "chosen": "--model"}}})
    assert "uniform grey" in grey and "not reliable" in grey
    geo = fruit_note({"extra": {"model_choice": {"input_features": "geometry+intensity"}}})
    assert "colourless model" in geo and "not reliable" in geo


def test_cli_colourless_model_option(synth_tiles, tmp_path) -> None:
    from typer.testing import CliRunner

    from orchard_yield.cli import app

    _, grey = synth_tiles
    missing = tmp_path / "nowhere.pt"
    r = CliRunner().invoke(app, ["segment", "-w", str(tmp_path / "ws"), str(grey), "--colourless-model", str(missing)])
    assert r.exit_code == 2 and str(missing) in r.output and "Traceback" not in r.output
    assert not (tmp_path / "ws" / "segment" / "manifest.json").exists()
