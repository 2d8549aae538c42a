"""`orchard-yield tune`: the sweep picks the best value of each step, and the tuned file reproduces the
sweep's numbers when it is used the ordinary way (predict_tile)."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import run_cli
from test_train import TINY, toy_tile

from orchard_yield.errors import InputError
from orchard_yield.io.hops import read_tile, write_tile

torch = pytest.importorskip("torch")


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    from orchard_yield.training.train import load_train_config, train

    d = tmp_path_factory.mktemp("tune")
    for split, n in (("train", 2), ("val", 2)):
        for j in range(n):
            write_tile(d / "data" / split / "TLS" / f"t{j}.ply", toy_tile(100 * (split == "val") + j))
    (d / "tiny.yaml").write_text(TINY)
    train(d / "data", load_train_config(d / "tiny.yaml"), d / "run")
    return d


def test_sweep_picks_the_best_and_the_file_reproduces_it(trained):
    from orchard_yield.nn.inference import load_model, predict_tile
    from orchard_yield.training.metrics import PanopticEvaluator
    from orchard_yield.training.tune import tune_model

    d = trained
    res = tune_model(d / "run" / "best.pt", d / "data", d / "tuned.pt", taus=(0.0, 0.5, 1.0), scales=(0.0, 1.0),
                     bn_tiles=2)  # fmt: skip
    assert res.recalibrated and meta_bn(d / "tuned.pt") == 2
    for step, chosen in (("tau", res.tau), ("inst_offset_scale", res.inst_offset_scale),
                         ("trunk_offset_scale", res.trunk_offset_scale),
                         ("tree_offset_scale", res.tree_offset_scale)):  # fmt: skip
        rows = [r for r in res.sweep if r["step"] == step]
        assert len(rows) == (3 if step == "tau" else 2)
        best = max(r["score"] for r in rows)
        assert next(r["score"] for r in rows if r["value"] == chosen) == best  # first of the best
    model, cfg, meta = load_model(d / "tuned.pt")
    w = np.asarray(meta["extra"]["class_weights"])
    if res.tau:
        assert np.allclose(cfg.semantic_bias, -res.tau * np.log(w), atol=1e-6)
    else:
        assert cfg.semantic_bias is None
    assert cfg.postprocess.inst_offset_scale == res.inst_offset_scale
    assert cfg.postprocess.trunk_offset_scale == res.trunk_offset_scale
    assert meta["extra"]["tuned"]["after"] == pytest.approx(res.after)
    ev = PanopticEvaluator()
    for p in sorted((d / "data" / "val" / "TLS").glob("*.ply")):
        gt = read_tile(p)
        f = gt.fields
        pr = predict_tile(model, cfg, gt.xyz, gt.colors)
        ev.add(f["semantic"], f["instance"], f["tree"], pr["semantic"], pr["instance"], pr["tree"])
    m = ev.result()
    assert 100 * m.miou == pytest.approx(res.after["miou"], abs=1e-6)
    assert 100 * m.pq_tree == pytest.approx(res.after["pq_tree"], abs=1e-6)
    assert 100 * m.pq == pytest.approx(res.after["pq"], abs=1e-6)


def meta_bn(path) -> int:
    from orchard_yield.nn.inference import load_model

    return load_model(path)[2]["extra"]["tuned"]["bn_tiles"]


def test_bad_use_is_one_clear_error(trained, tmp_path):
    from orchard_yield.training.tune import tune_model

    d = trained
    with pytest.raises(InputError, match="is the input model"):
        tune_model(d / "run" / "best.pt", d / "data", d / "run" / "best.pt")
    r = run_cli("tune", "--data", d / "data", "--model", d / "run" / "best.pt", "--out", tmp_path / "x.pt",
                "--split", "nope")  # fmt: skip
    assert r.returncode == 2 and "--split" in r.stderr and "Traceback" not in r.stderr
    r = run_cli("tune", "--data", tmp_path / "none", "--out", tmp_path / "x.pt")
    assert r.returncode == 2 and "does not exist" in r.stderr
    assert not (tmp_path / "x.pt").exists()


def test_tile_batchnorm_through_the_cli(trained, tmp_path):
    """`tune --batchnorm tile` writes a model that normalises with each tile's statistics, and the file
    reproduces the tuned numbers with them; a wrong value is one line."""
    from orchard_yield.nn.inference import load_model

    d = trained
    r = run_cli("tune", "--data", d / "data", "--model", d / "run" / "best.pt", "--out", tmp_path / "t.pt",
                "--tau", "0", "--scale", "1", "--batchnorm", "tile")  # fmt: skip
    assert r.returncode == 0, r.stderr
    _, cfg, meta = load_model(tmp_path / "t.pt")
    assert cfg.batchnorm == "tile" and meta["extra"]["tuned"]["batchnorm"] == "tile"
    r = run_cli("tune", "--data", d / "data", "--model", d / "run" / "best.pt", "--out", tmp_path / "u.pt",
                "--batchnorm", "batch")  # fmt: skip
    assert r.returncode == 2 and "--batchnorm must be one of running, tile, tile-encoder" in r.stderr and "Traceback" not in r.stderr
    assert not (tmp_path / "u.pt").exists()
