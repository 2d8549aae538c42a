"""HAPT3D network: parameter counts, forward on tiny scans, preprocessing, checkpoints, predict_tile."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from orchard_yield.errors import InputError
from orchard_yield.labels import APPLE, CANOPY, GROUND, TRUNK
from orchard_yield.nn.config import ModelConfig, load_model_config
from orchard_yield.nn.inference import load_model, predict_tile, save_model
from orchard_yield.nn.model import HAPT3D, count_parameters
from orchard_yield.nn.preprocess import majority_vote, prepare_tile
from orchard_yield.nn.resolve import default_model_path

TINY = dict(width=0.125, stem_kernel=3, voxel_size=0.05)
REPO = __import__("pathlib").Path(__file__).resolve().parents[1]


@pytest.mark.parametrize(
    "scheme,count", [("A", 13_776_940), ("B", 17_660_588), ("C", 16_513_708), ("D", 19_380_908)]
)
def test_full_width_parameter_counts(scheme: str, count: int):
    assert count_parameters(HAPT3D(ModelConfig(skip_scheme=scheme, stem_kernel=5, width=1.0))) == count


def _tile(seed: int = 0, n: int = 3000):
    """Ground plane + two 'trees' (trunk cylinder, canopy blob, a few apple spheres)."""
    rng = np.random.default_rng(seed)
    parts, sem, inst, tree = [], [], [], []
    g = np.c_[rng.uniform(0, 2, n), rng.uniform(0, 1, n), rng.normal(0, 0.01, n)]
    parts.append(g), sem.append(np.full(n, GROUND)), inst.append(np.zeros(n)), tree.append(np.zeros(n))
    nid = 10
    for t, x0 in enumerate((0.5, 1.5), start=1):
        m = n // 3
        h = rng.uniform(0, 1.2, m)
        a = rng.uniform(0, 2 * np.pi, m)
        parts.append(np.c_[x0 + 0.05 * np.cos(a), 0.5 + 0.05 * np.sin(a), h])
        sem.append(np.full(m, TRUNK)), inst.append(np.full(m, t)), tree.append(np.full(m, t))
        c = rng.normal(0, 0.25, (m, 3)) + [x0, 0.5, 1.5]
        parts.append(c), sem.append(np.full(m, CANOPY)), inst.append(np.zeros(m)), tree.append(np.zeros(m))
        for _ in range(3):
            ctr = np.array([x0, 0.5, 1.5]) + rng.uniform(-0.3, 0.3, 3)
            v = rng.normal(size=(200, 3))
            parts.append(ctr + 0.04 * v / np.linalg.norm(v, axis=1, keepdims=True))
            sem.append(np.full(200, APPLE)), inst.append(np.full(200, nid)), tree.append(np.full(200, t))
            nid += 1
    xyz = np.concatenate(parts)
    s = np.concatenate(sem).astype(np.int32)
    colors = {GROUND: (120, 90, 50), CANOPY: (40, 160, 40), APPLE: (220, 30, 30), TRUNK: (100, 60, 20)}
    rgb = np.array([colors[int(k)] for k in s], np.uint8)
    labels = {"semantic": s, "instance": np.concatenate(inst).astype(np.int32),
              "tree": np.concatenate(tree).astype(np.int32)}  # fmt: skip
    return xyz + [100.0, 200.0, 5.0], rgb, labels


def test_prepare_tile_normalisation_and_labels():
    xyz, rgb, labels = _tile()
    cfg = ModelConfig(**TINY)
    b = prepare_tile(xyz, rgb, cfg, labels=labels)
    assert b.coords.dtype == torch.int32 and b.feats.dtype == torch.float32
    assert b.inverse.shape == (len(xyz),) and int(b.inverse.max()) == b.n_voxels - 1
    assert float(b.feats.min()) >= 0 and float(b.feats.max()) <= 1
    # ground-centred (GT ground mean -> 0) and scaled by the z range
    zr = xyz[:, 2].max() - xyz[:, 2].min()
    assert b.scale == pytest.approx(zr)
    assert abs(float(b.positions[b.semantic == GROUND, 2].mean())) < 0.02
    assert float(b.positions[:, 2].max() - b.positions[:, 2].min()) <= 1.0 + 1e-6
    # voxel labels agree with the points' labels for nearly all points (majority vote)
    agree = (b.semantic.numpy()[b.inverse.numpy()] == labels["semantic"]).mean()
    assert agree > 0.9
    assert set(np.unique(b.tree.numpy())) == {0, 1, 2}
    assert (b.instance.numpy()[b.semantic.numpy() == CANOPY] == 0).all()
    # inference: robust ground estimate close to the true ground
    b2 = prepare_tile(xyz, rgb, cfg)
    assert abs(b2.ground_z - 5.0) < 0.05 and b2.semantic is None


def test_majority_vote_ties_and_counts():
    inv = np.array([0, 0, 0, 1, 1, 2])
    val = np.array([7, 3, 7, 5, 4, 9])
    assert majority_vote(inv, val, 3).tolist() == [7, 4, 9]


def test_forward_shapes_and_cache_reuse():
    xyz, rgb, _ = _tile()
    cfg = ModelConfig(**TINY)
    torch.manual_seed(0)
    model = HAPT3D(cfg).eval()
    b = prepare_tile(xyz, rgb, cfg)
    with torch.no_grad():
        out = model(b)
        cache = b.kernel_maps
        out2 = model(b)
    assert b.kernel_maps is cache
    v = b.n_voxels
    assert out["semantic_logits"].shape == (v, 6)
    for k in ("tree_offsets", "inst_offsets", "tree_embed", "inst_embed"):
        assert out[k].shape == (v, 3) and torch.isfinite(out[k]).all()
    assert float(out["tree_offsets"].abs().max()) <= 1.0
    assert torch.allclose(out["inst_embed"], b.positions + out["inst_offsets"])
    assert torch.equal(out["semantic_logits"], out2["semantic_logits"])
    # one cache: conv tables per (stride, kernel), shared by the three decoders
    assert set(cache.tables) == {(1, 3), (2, 3), (4, 3), (8, 3), (16, 3)}


def test_float64_model_and_schemes():
    xyz, rgb, _ = _tile(n=600)
    for scheme in "ABC":
        cfg = ModelConfig(**TINY, skip_scheme=scheme)
        model = HAPT3D(cfg).double().eval()
        with torch.no_grad():
            out = model(prepare_tile(xyz, rgb, cfg))
        assert out["semantic_logits"].dtype == torch.float64


def test_width_multiplier_shrinks():
    small = count_parameters(HAPT3D(ModelConfig(width=0.5, stem_kernel=3)))
    assert 0.2 * 19_380_908 < small < 0.3 * 19_380_908


def test_model_configs_load():
    full = load_model_config(REPO / "configs/model/hapt3d_full.yaml")
    cpu = load_model_config(REPO / "configs/model/hapt3d_cpu.yaml")
    assert full.width == 1.0 and full.skip_scheme == "D" and full.stem_kernel == 5
    assert cpu.stem_kernel == 3 and cpu.width < 1.0
    with pytest.raises(InputError):
        load_model_config(REPO / "configs/model/nope.yaml")


def test_checkpoint_roundtrip_errors_and_predict(tmp_path):
    xyz, rgb, _ = _tile(n=1500)
    cfg = ModelConfig(**TINY)
    torch.manual_seed(1)
    model = HAPT3D(cfg)
    path = tmp_path / "m.pt"
    save_model(path, model, cfg, {"epoch": np.int64(3), "note": "tiny", "miou": [np.float32(0.5)]})
    m2, cfg2, meta = load_model(path)
    assert cfg2 == cfg and meta["extra"]["epoch"] == 3
    for k, v in model.state_dict().items():
        assert torch.equal(v, m2.state_dict()[k])

    timings: dict = {}
    res = predict_tile(m2, cfg2, xyz, rgb, timings=timings)
    n = len(xyz)
    assert res["semantic"].dtype == np.int32 and res["semantic"].shape == (n,)
    assert res["semantic"].min() >= 1 and res["semantic"].max() <= 5
    assert res["confidence"].dtype == np.float32 and (res["confidence"] > 0).all()
    assert res["instance"].dtype == np.int32 and res["tree"].dtype == np.int32
    assert res["tree_embed"].shape == (n, 3) and res["inst_embed"].dtype == np.float32
    assert {"voxelize", "network", "clustering", "n_voxels"} <= set(timings)
    res2 = predict_tile(m2, cfg2, xyz, rgb)
    assert all(np.array_equal(res[k], res2[k]) for k in res)  # deterministic
    t_bf: dict = {}
    res_bf = predict_tile(m2, cfg2, xyz, rgb, timings=t_bf, precision="bfloat16")
    assert t_bf["precision"] == "bfloat16"
    assert np.abs(res_bf["inst_embed"] - res["inst_embed"]).max() < 0.05

    with pytest.raises(InputError, match="does not exist"):
        load_model(tmp_path / "missing.pt")
    trunc = tmp_path / "trunc.pt"
    trunc.write_bytes(path.read_bytes()[: path.stat().st_size // 2])
    with pytest.raises(InputError, match="truncated"):
        load_model(trunc)
    foreign = tmp_path / "foreign.pt"
    torch.save({"weights": torch.zeros(3)}, foreign)
    with pytest.raises(InputError, match="not an orchard-yield"):
        load_model(foreign)
    wrong = tmp_path / "wrong.pt"
    obj = torch.load(path, weights_only=True)
    obj["classes"] = ["void", "ground", "canopy", "apple", "trunk"]
    torch.save(obj, wrong)
    with pytest.raises(InputError, match="classes"):
        load_model(wrong)
    assert default_model_path().name == "default.pt"


def test_semantic_bias_shifts_the_decision_and_is_validated(tmp_path):
    from pydantic import ValidationError

    xyz, rgb, _ = _tile(n=1500)
    cfg = ModelConfig(**TINY)
    torch.manual_seed(1)
    model = HAPT3D(cfg).eval()
    base = predict_tile(model, cfg, xyz, rgb)
    assert np.array_equal(predict_tile(model, cfg.model_copy(update={"semantic_bias": (0.0,) * 6}), xyz, rgb)
                          ["semantic"], base["semantic"])  # fmt: skip
    # a large bias towards one class makes it win everywhere; the bias travels in the saved model
    biased = ModelConfig(**TINY, semantic_bias=(0, 0, 0, 50.0, 0, 0))
    save_model(tmp_path / "b.pt", model, biased)
    m2, cfg2, _ = load_model(tmp_path / "b.pt")
    assert cfg2.semantic_bias == (0, 0, 0, 50.0, 0, 0)
    assert (predict_tile(m2, cfg2, xyz, rgb)["semantic"] == 3).all()
    with pytest.raises(ValidationError, match="semantic_bias needs 6"):
        ModelConfig(**TINY, semantic_bias=(1.0, 2.0))


def test_offset_scale_zero_clusters_positions():
    from orchard_yield.nn.config import PostprocessConfig
    from orchard_yield.nn.preprocess import prepare_tile

    xyz, rgb, _ = _tile(n=1500)
    cfg = ModelConfig(**TINY)
    torch.manual_seed(1)
    model = HAPT3D(cfg).eval()
    base = predict_tile(model, cfg, xyz, rgb)
    zero = cfg.model_copy(update={"postprocess": PostprocessConfig(inst_offset_scale=0, tree_offset_scale=0)})
    res = predict_tile(model, zero, xyz, rgb)
    batch = prepare_tile(xyz, rgb, cfg)
    pos = batch.positions.numpy()[batch.inverse.numpy()]
    assert np.array_equal(res["inst_embed"], pos) and np.array_equal(res["tree_embed"], pos)
    assert not np.array_equal(base["inst_embed"], pos)
    assert np.array_equal(res["semantic"], base["semantic"])


def test_trunk_offset_scale_applies_to_trunk_voxels_only():
    from orchard_yield.nn.config import PostprocessConfig
    from orchard_yield.nn.preprocess import prepare_tile

    xyz, rgb, _ = _tile(n=1500)
    torch.manual_seed(1)
    model = HAPT3D(ModelConfig(**TINY)).eval()
    lo, hi = -3.0, 3.0  # bisect for a trunk bias that gives both trunk and other voxels (the share grows with it)
    for _ in range(12):
        b = (lo + hi) / 2
        cfg = ModelConfig(**TINY, semantic_bias=(0, 0, 0, 0, b, 0))
        base = predict_tile(model, cfg, xyz, rgb)
        share = (base["semantic"] == 4).mean()
        if 0.2 < share < 0.8:
            break
        lo, hi = (b, hi) if share <= 0.2 else (lo, b)
    split = cfg.model_copy(update={"postprocess": PostprocessConfig(trunk_offset_scale=0)})
    res = predict_tile(model, split, xyz, rgb)
    batch = prepare_tile(xyz, rgb, cfg)
    pos = batch.positions.numpy()[batch.inverse.numpy()]
    trunk = res["semantic"] == 4
    assert trunk.any() and (~trunk).any()
    assert np.array_equal(res["inst_embed"][trunk], pos[trunk])
    assert np.array_equal(res["inst_embed"][~trunk], base["inst_embed"][~trunk])


@pytest.mark.parametrize("mode", ["tile", "tile-encoder"])
def test_tile_batchnorm_uses_the_tiles_statistics_and_keeps_the_running_ones(tmp_path, mode):
    """batchnorm tile / tile-encoder normalise with each tile's own voxel statistics (in every layer / in
    the encoder, whose stem sees the colours): a tile at half the brightness (the stem convolution has no
    bias) gives the same labels, which the running statistics do not promise; the running statistics are
    untouched and the setting travels in the model file."""
    from orchard_yield.nn.sparse import SparseBatchNorm

    xyz, rgb, _ = _tile(n=1500)
    rgb = (rgb // 2) * 2  # even values: halving is exact in uint8
    cfg = ModelConfig(**TINY, batchnorm=mode)
    torch.manual_seed(1)
    model = HAPT3D(cfg).eval()
    bns = [(n, m) for n, m in model.named_modules() if isinstance(m, SparseBatchNorm)]
    assert {m.in_encoder for _, m in bns} == {True, False}
    assert all(m.in_encoder == n.startswith("encoder.") for n, m in bns)
    for _, m in bns:  # running statistics far from any tile's, so that the modes differ
        m.running_mean.fill_(3.0)
        m.running_var.fill_(0.01)
    before = {k: v.clone() for k, v in model.state_dict().items()}
    full = predict_tile(model, cfg, xyz, rgb)
    half = predict_tile(model, cfg, xyz, rgb // 2)
    # equal up to BatchNorm's eps (1e-5 added to a variance that is 4x smaller), which the decoders' tiny
    # running variance amplifies in tile-encoder mode: a few near-ties flip
    assert (full["semantic"] == half["semantic"]).mean() > 0.995
    assert (np.abs(full["inst_embed"] - half["inst_embed"]) < 0.01).mean() > 0.99
    assert all(torch.equal(v, model.state_dict()[k]) for k, v in before.items())
    for other in {"running", "tile", "tile-encoder"} - {mode}:
        pr = predict_tile(model, cfg.model_copy(update={"batchnorm": other}), xyz, rgb)
        assert np.abs(pr["inst_embed"] - full["inst_embed"]).max() > 0.1, other
    save_model(tmp_path / "t.pt", model, cfg)
    m2, cfg2, _ = load_model(tmp_path / "t.pt")
    assert cfg2.batchnorm == mode
    assert np.array_equal(predict_tile(m2, cfg2, xyz, rgb)["semantic"], full["semantic"])
