"""The shipped default model (orchard_yield/models/default.pt, docs/model-card.md): it loads with
``weights_only``, has the documented configuration and size, and segments a fixed-seed synthetic tile
clearly better than chance and than predicting the majority class everywhere."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from orchard_yield.labels import NUM_CLASSES, VOID
from orchard_yield.nn.inference import load_model, predict_tile
from orchard_yield.nn.model import count_parameters
from orchard_yield.nn.resolve import default_model_path

# The documented configuration (docs/model-card.md, configs/train/default_cpu.yaml).
DOCUMENTED = {"width": 0.25, "skip_scheme": "D", "stem_kernel": 3, "voxel_size": 0.02, "var_tree": 0.02,
              "var_inst": 0.0002, "var_trunk": 0.01}
PARAMS = 1_214_084
MAX_BYTES = 25 * 1024 * 1024
# Point accuracy of the shipped model on the tile below was 0.990 when it was trained (majority class 0.614);
# the threshold leaves a wide margin while staying far above the majority-class baseline.
MIN_ACCURACY = 0.80
MIN_MARGIN_OVER_MAJORITY = 0.15


@pytest.fixture(scope="module")
def shipped():
    path = default_model_path()
    if not path.is_file():
        pytest.fail(f"the default model {path} is missing: it must ship with the package")
    return path


def test_loads_with_weights_only_and_is_small(shipped):
    assert shipped.stat().st_size <= MAX_BYTES
    obj = torch.load(shipped, map_location="cpu", weights_only=True)
    assert obj["format"] == "orchard-yield-hapt3d"
    model, cfg, meta = load_model(shipped)
    for key, value in DOCUMENTED.items():
        assert getattr(cfg, key) == value, key
    assert cfg.postprocess.backend == "hdbscan"  # no numba compilation on a fresh machine
    assert count_parameters(model) == PARAMS
    assert not model.training


def _on_the_test_tile(model, cfg):
    """(prediction, true semantics, point accuracy, majority-class accuracy) on the fixed-seed TLS tile."""
    from orchard_yield.synth import generate_tile

    torch.set_num_threads(1)
    cloud, _ = generate_tile(seed=7, sensor="TLS", n_points=20_000, split="test")
    pred = predict_tile(model, cfg, cloud.xyz, cloud.colors)
    gt = cloud.fields["semantic"]
    keep = gt != VOID
    accuracy = float(np.mean(pred["semantic"][keep] == gt[keep]))
    majority = float(np.bincount(gt[keep]).max() / keep.sum())
    return pred, gt, accuracy, majority


def test_segments_a_synthetic_tile_well_above_chance(shipped):
    model, cfg, _ = load_model(shipped)
    pred, gt, accuracy, majority = _on_the_test_tile(model, cfg)
    sem = pred["semantic"]
    assert sem.shape == gt.shape and sem.min() >= 1 and sem.max() < NUM_CLASSES
    assert accuracy >= MIN_ACCURACY, accuracy
    assert accuracy >= majority + MIN_MARGIN_OVER_MAJORITY, (accuracy, majority)
    assert pred["tree"].shape == gt.shape and pred["instance"].shape == gt.shape


def test_wide_model_ships_resolves_by_name_and_segments_well(tmp_path, monkeypatch):
    """models/wide.pt (docs/model-card.md, "The wide model"): `--model wide` finds it, it has the default's
    architecture and tile statistics in the encoder, and it segments the same tile as well."""
    from orchard_yield.errors import InputError
    from orchard_yield.nn.resolve import MODELS, model_path, shipped_model_names

    monkeypatch.chdir(tmp_path)  # no file called "wide" here: the name means the shipped model
    path = model_path("wide")
    assert path == MODELS / "wide.pt" and {"default", "wide"} <= set(shipped_model_names())
    assert path.stat().st_size <= MAX_BYTES
    model, cfg, meta = load_model(path)
    for key, value in DOCUMENTED.items():
        assert getattr(cfg, key) == value, key
    assert cfg.batchnorm == "tile-encoder" and count_parameters(model) == PARAMS
    _, dcfg, _ = load_model(default_model_path())
    assert cfg.postprocess == dcfg.postprocess  # the default's tuned clustering settings, carried over
    import hashlib
    import json

    prov = json.loads(path.with_suffix(".json").read_text())  # its provenance describes this very file
    assert prov["sha256"] == hashlib.sha256(path.read_bytes()).hexdigest() and prov["training"]["epoch_used"] == 4
    (tmp_path / "wide").mkdir()  # a folder is no model file: the name still means the shipped one
    assert model_path("wide") == MODELS / "wide.pt"
    (tmp_path / "wide").rmdir()
    (tmp_path / "wide").write_text("not a model")  # a file of that name wins over the shipped model
    assert model_path("wide").resolve() == tmp_path / "wide"
    with pytest.raises(InputError, match="wide"):  # the hint lists the shipped names
        model_path("no-such-model")

    _, _, accuracy, majority = _on_the_test_tile(model, cfg)
    assert accuracy >= MIN_ACCURACY and accuracy >= majority + MIN_MARGIN_OVER_MAJORITY, (accuracy, majority)


def test_four_views_make_the_labels_invariant_to_a_quarter_turn(shipped):
    """``views=4`` (segment --views, docs/model-card.md "Test-time augmentation") averages the class
    probabilities and the offsets (turned back) of the tile turned by 0/90/180/270° about the vertical
    through its centre. A quarter turn maps the voxel grid onto itself, so the turned tile has the same four
    views: its labels, trees and instances are the unturned tile's (one view alone is not turn-invariant:
    the network is not)."""
    from sklearn.metrics import adjusted_rand_score

    from orchard_yield.nn.preprocess import prepare_tile
    from orchard_yield.synth import generate_tile

    model, cfg, _ = load_model(shipped)
    torch.set_num_threads(1)
    cloud, _ = generate_tile(seed=7, sensor="TLS", n_points=10_000, split="test")
    c = prepare_tile(cloud.xyz, cloud.colors, cfg).centre
    quarter = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    turned = (cloud.xyz - c) @ quarter.T + c
    agree = {}
    for views in (1, 4):
        a = predict_tile(model, cfg, cloud.xyz, cloud.colors, views=views)
        b = predict_tile(model, cfg, turned, cloud.colors, views=views)
        agree[views] = (float(np.mean(a["semantic"] == b["semantic"])), adjusted_rand_score(a["tree"], b["tree"]),
                        adjusted_rand_score(a["instance"], b["instance"]))  # fmt: skip
    # measured (4 views / 1 view): labels 1.0 / 0.998, trees (adjusted Rand) 1.0 / 0.927, instances 1.0 / 0.956
    assert agree[4][0] >= 0.999 and agree[4][1] >= 0.99 and agree[4][2] >= 0.97, agree
    assert all(one < four for one, four in zip(agree[1], agree[4])), agree
    gt = cloud.fields["semantic"]
    keep = gt != VOID
    assert float(np.mean(a["semantic"][keep] == gt[keep])) >= MIN_ACCURACY
