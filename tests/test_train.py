"""Training: recipes validate, class weights, clear data errors, same seed -> same weights, resume == straight."""

from __future__ import annotations

import csv
import re
from pathlib import Path

import numpy as np
import pytest

from orchard_yield.cloud import PointCloud
from orchard_yield.errors import InputError
from orchard_yield.io.hops import write_tile
from orchard_yield.labels import APPLE, CANOPY, GROUND, POLE, TRUNK

REPO = Path(__file__).resolve().parents[1]
torch = pytest.importorskip("torch")


def toy_tile(seed: int, n_trees: int = 2) -> PointCloud:
    """~3.6 k points: bumpy ground, trunks, ellipsoid canopies with 5 apples each, one pole."""
    rng = np.random.default_rng(seed)
    xyz, sem, inst, tree, rgb = [], [], [], [], []

    def add(p, s, i, t, col):
        xyz.append(p)
        sem.append(np.full(len(p), s))
        inst.append(np.full(len(p), i))
        tree.append(np.full(len(p), t))
        rgb.append(np.clip(np.asarray(col) + rng.normal(0, 12, (len(p), 3)), 0, 255))

    def sphere(m):
        d = rng.normal(size=(m, 3))
        return d / np.linalg.norm(d, axis=1, keepdims=True)

    length = 1.5 * n_trees
    add(np.c_[rng.uniform(0, length, 800), rng.uniform(-1, 1, 800), rng.normal(0, 0.01, 800)], GROUND, 0, 0,
        (120, 90, 50))
    nid = 1
    for k in range(n_trees):
        cx, h = 0.75 + 1.5 * k, rng.uniform(1.6, 2.0)
        a, z = rng.uniform(0, 2 * np.pi, 250), rng.uniform(0, h, 250)
        add(np.c_[cx + 0.04 * np.cos(a), 0.04 * np.sin(a), z], TRUNK, nid, k + 1, (90, 60, 30))
        nid += 1
        r = 0.5 * rng.uniform(0.6, 1, 900) ** (1 / 3)
        add(np.array([cx, 0, 0.7 * h]) + sphere(900) * r[:, None] * [1, 1, 1.4], CANOPY, 0, 0, (40, 140, 40))
        for _ in range(5):
            c = np.array([cx, 0, 0.7 * h]) + rng.normal(0, 0.25, 3)
            add(c + 0.035 * sphere(40), APPLE, nid, k + 1, (210, 30, 30))
            nid += 1
    a = rng.uniform(0, 2 * np.pi, 150)
    add(np.c_[length + 0.05 * np.cos(a), 0.05 * np.sin(a), rng.uniform(0, 2.2, 150)], POLE, 0, 0, (150, 150, 170))
    f = {"semantic": np.concatenate(sem), "instance": np.concatenate(inst), "tree": np.concatenate(tree)}
    return PointCloud(np.concatenate(xyz), np.zeros(3), np.concatenate(rgb).astype(np.uint8), f)


@pytest.fixture(scope="module")
def data_root(tmp_path_factory):
    root = tmp_path_factory.mktemp("hops")
    for split, n in (("train", 2), ("val", 1)):
        for j in range(n):
            write_tile(root / split / "TLS" / f"t{j}.ply", toy_tile(100 * (split == "val") + j))
    return root


TINY = """
seed: 3
epochs: 2
threads: 1
device: cpu
model: {width: 0.125, stem_kernel: 3, voxel_size: 0.03}
augment: {elastic_granularity_m: [0.05, 0.1]}
"""


@pytest.fixture(scope="module")
def tiny_cfg(tmp_path_factory):
    p = tmp_path_factory.mktemp("cfg") / "tiny.yaml"
    p.write_text(TINY)
    return p


def test_shipped_recipes_validate():
    from orchard_yield.training.train import load_train_config

    ref = load_train_config(REPO / "configs/train/reference.yaml")
    assert (ref.optimizer.lr, ref.optimizer.weight_decay, ref.scheduler.gamma) == (5e-3, 0.01, 0.99)
    assert (ref.epochs, ref.batch_size, ref.model.width, ref.model.skip_scheme) == (500, 1, 1.0, "D")
    for name in ("cpu_short", "ablation"):
        cfg = load_train_config(REPO / f"configs/train/{name}.yaml")
        assert cfg.optimizer.lr == 5e-3 and cfg.device == "cpu"
    abl = load_train_config(REPO / "configs/train/ablation.yaml", **{"model.skip_scheme": "B", "epochs": 3})
    assert abl.model.skip_scheme == "B" and abl.epochs == 3
    for f in sorted((REPO / "configs/train").glob("*.yaml")):  # every recipe parses (unknown keys fail)
        load_train_config(f)
    wide = load_train_config(REPO / "configs/train/wide_cpu.yaml")
    assert wide.model.batchnorm == "tile-encoder" and wide.augment.channel_gain > 0 and wide.init == "default"
    fl = load_train_config(REPO / "configs/train/wide_fruitless_cpu.yaml")  # extends wide_cpu.yaml
    assert fl.init == "wide" and fl.optimizer.lr == 3e-4 and fl.optimizer.weight_decay == wide.optimizer.weight_decay
    assert fl.augment == wide.augment and fl.model == wide.model and fl.data == wide.data


def test_recipe_extends_another(tmp_path):
    """``extends:`` lays a partial recipe on another (a path relative to it): mappings merge key by key,
    overrides still apply; a missing base or a loop is one line naming the extending file."""
    from orchard_yield.training.train import load_train_config

    (tmp_path / "base.yaml").write_text((REPO / "configs/train/cpu_short.yaml").read_text())
    (tmp_path / "a.yaml").write_text("extends: base.yaml\nepochs: 3\noptimizer:\n  lr: 0.001\n")
    base = load_train_config(tmp_path / "base.yaml")
    a = load_train_config(tmp_path / "a.yaml", **{"model.skip_scheme": "B"})
    assert a.epochs == 3 and a.optimizer.lr == 1e-3 and a.optimizer.weight_decay == base.optimizer.weight_decay
    assert a.model.skip_scheme == "B" and a.model.width == base.model.width and a.augment == base.augment
    for text, what in (("extends: nosuch.yaml\n", "c.yaml: extends: 'nosuch.yaml' is not a file"),
                       ("extends: c.yaml\n", "loop (c.yaml -> c.yaml)"), ("extends: 3\n", "not a name or a path"),
                       ("extends: base.yaml\noptimizer: {momentum: 0.9}\n", "unknown key 'optimizer.momentum'")):  # fmt: skip
        (tmp_path / "c.yaml").write_text(text)
        with pytest.raises(InputError, match=re.escape(what)):
            load_train_config(tmp_path / "c.yaml")


def test_bad_config_names_the_key(tmp_path):
    from orchard_yield.training.train import load_train_config

    p = tmp_path / "bad.yaml"
    p.write_text("optimizer: {lr: 0.01, momentum: 0.9}\n")
    with pytest.raises(InputError, match="unknown key 'optimizer.momentum'"):
        load_train_config(p)
    p.write_text("epochs: -3\n")
    with pytest.raises(InputError, match="'epochs'"):
        load_train_config(p)
    p.write_text("model: {skip_scheme: E}\n")
    with pytest.raises(InputError, match="model.skip_scheme"):
        load_train_config(p)
    with pytest.raises(InputError, match="does not exist"):
        load_train_config(tmp_path / "none.yaml")


def test_class_weights_are_total_over_count():
    from orchard_yield.training.train import class_weights

    sem = np.array([0] * 7 + [1] * 50 + [2] * 40 + [3] * 5 + [4] * 5)
    c = PointCloud(np.zeros((len(sem), 3)), fields={"semantic": sem})
    w = class_weights([c])
    # total of labelled points = 100: ground 100/50, canopy 100/40, apple 100/5, trunk 100/5; pole absent -> 1
    assert np.allclose(w, [1, 2.0, 2.5, 20, 20, 1])


def test_empty_or_malformed_root_is_one_clear_error(tmp_path, tiny_cfg):
    from orchard_yield.training.train import load_train_config, train

    cfg = load_train_config(tiny_cfg)
    with pytest.raises(InputError, match="does not exist"):
        train(tmp_path / "nothing", cfg, tmp_path / "run")
    (tmp_path / "empty" / "train" / "TLS").mkdir(parents=True)
    with pytest.raises(InputError, match="no .ply tiles"):
        train(tmp_path / "empty", cfg, tmp_path / "run")
    bad = tmp_path / "bad" / "train" / "TLS"
    bad.mkdir(parents=True)
    (bad / "x.ply").write_text("ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nend_header\n0\n")
    with pytest.raises(InputError):
        train(tmp_path / "bad", cfg, tmp_path / "run")


def _weights(run: Path) -> dict:
    ck = torch.load(run / "last.pt", map_location="cpu", weights_only=True)
    return ck


def test_same_seed_same_weights_and_resume_matches_straight_run(data_root, tiny_cfg, tmp_path):
    from orchard_yield.training.train import load_train_config, train

    cfg = load_train_config(tiny_cfg)
    a = train(data_root, cfg, tmp_path / "a")
    b = train(data_root, cfg, tmp_path / "b")
    one = load_train_config(tiny_cfg, epochs=1)
    train(data_root, one, tmp_path / "c")
    with pytest.raises(InputError, match="--resume"):
        train(data_root, cfg, tmp_path / "c")  # refuses to overwrite a run
    stray = tmp_path / "c" / ".best.pt.x1y2.tmp.pt"  # what a kill during a checkpoint write leaves
    stray.write_bytes(b"half a checkpoint")
    c = train(data_root, cfg, tmp_path / "c", resume=True)
    assert not stray.exists()  # the resume removes it
    wa, wb, wc = _weights(tmp_path / "a"), _weights(tmp_path / "b"), _weights(tmp_path / "c")
    for k, v in wa["model"].items():
        assert torch.equal(v, wb["model"][k]), k
        assert torch.equal(v, wc["model"][k]), k
    sa, sc = wa["optimizer"]["state"], wc["optimizer"]["state"]
    assert all(torch.equal(sa[i]["exp_avg_sq"], sc[i]["exp_avg_sq"]) for i in sa)
    assert wa["scheduler"]["last_epoch"] == wc["scheduler"]["last_epoch"] == 2
    assert wa["optimizer"]["param_groups"][0]["lr"] == pytest.approx(5e-3 * 0.99**2)
    assert [r["loss"] for r in a.history] == [r["loss"] for r in b.history] == [r["loss"] for r in c.history]

    rows = list(csv.DictReader((tmp_path / "c" / "metrics.csv").open()))
    assert [int(r["epoch"]) for r in rows] == [1, 2]
    assert all(r["val_mpq"] != "" for r in rows)
    assert (tmp_path / "a" / "best.pt").is_file() and (tmp_path / "a" / "config.yaml").is_file()
    assert not list((tmp_path / "a").glob(".*tmp*"))  # no leftovers of atomic writes

    from orchard_yield.nn.inference import load_model

    model, mcfg, meta = load_model(tmp_path / "a" / "best.pt")
    assert sum(p.numel() for p in model.parameters()) > 0


def test_train_cli_runs_and_reports_bad_skip(data_root, tiny_cfg, tmp_path):
    from typer.testing import CliRunner

    from orchard_yield.cli import app

    r = CliRunner().invoke(app, ["train", "--data", str(data_root), "--config", str(tiny_cfg), "--out",
                                 str(tmp_path / "run"), "--epochs", "1", "--skip", "A", "--max-tiles", "1"])
    assert r.exit_code == 0, r.output
    saved = (tmp_path / "run" / "config.yaml").read_text()
    assert "skip_scheme: A" in saved and "epochs: 1" in saved
    r = CliRunner().invoke(app, ["train", "--data", str(data_root), "--config", str(tiny_cfg), "--out",
                                 str(tmp_path / "run2"), "--skip", "Z"])
    assert r.exit_code == 2 and "--skip" in r.output
    r = CliRunner().invoke(app, ["train", "--data", str(tmp_path / "none"), "--config", str(tiny_cfg), "--out",
                                 str(tmp_path / "run3")])
    assert r.exit_code == 2 and "does not exist" in r.output and "Traceback" not in r.output


def test_kill_during_validation_keeps_the_epoch(data_root, tiny_cfg, tmp_path):
    """last.pt is written before validation (flagged pending); a resume validates that epoch first and
    then goes on exactly as a straight run."""
    from orchard_yield.training.train import load_train_config, save_checkpoint, train

    cfg = load_train_config(tiny_cfg)
    train(data_root, cfg, tmp_path / "a")
    train(data_root, load_train_config(tiny_cfg, epochs=1), tmp_path / "c")
    # the state a kill during epoch 1's validation leaves: steps saved, metrics and best.pt not yet
    ck = _weights(tmp_path / "c")
    row = {k: v for k, v in ck["history"][-1].items() if not k.startswith("val_") and k != "best"}
    ck.update(pending_val=True, history=[row], best_mpq=None, best_epoch=None)
    save_checkpoint(tmp_path / "c" / "last.pt", ck)
    (tmp_path / "c" / "best.pt").unlink()
    train(data_root, cfg, tmp_path / "c", resume=True)
    wa, wc = _weights(tmp_path / "a"), _weights(tmp_path / "c")
    assert all(torch.equal(v, wc["model"][k]) for k, v in wa["model"].items())
    def metrics(run):  # all but the timings
        return [{k: v for k, v in r.items() if k not in ("seconds", "s_per_it")}
                for r in csv.DictReader((run / "metrics.csv").open())]

    assert metrics(tmp_path / "a") == metrics(tmp_path / "c")
    assert wc["best_epoch"] == wa["best_epoch"] and not wc["pending_val"]
    assert (tmp_path / "c" / "best.pt").is_file()


def test_init_starts_from_given_weights(data_root, tiny_cfg, tmp_path):
    from orchard_yield.nn.inference import load_model, save_model
    from orchard_yield.nn.model import HAPT3D
    from orchard_yield.training.train import init_from, load_train_config, train

    cfg = load_train_config(tiny_cfg, epochs=1)
    torch.manual_seed(9)
    src = HAPT3D(cfg.model)
    save_model(tmp_path / "src.pt", src, cfg.model)
    model = HAPT3D(cfg.model)
    init_from(model, load_train_config(tiny_cfg, init=str(tmp_path / "src.pt")))
    assert all(torch.equal(v, src.state_dict()[k]) for k, v in model.state_dict().items())
    with pytest.raises(InputError, match=r"different architecture \(width\)"):
        init_from(model, load_train_config(tiny_cfg, init=str(tmp_path / "src.pt"), **{"model.width": 0.25}))
    ft = train(data_root, load_train_config(tiny_cfg, epochs=1, init=str(tmp_path / "src.pt")), tmp_path / "ft")
    scratch = train(data_root, cfg, tmp_path / "scratch")
    assert ft.history[0]["loss"] != scratch.history[0]["loss"]
    load_model(tmp_path / "ft" / "best.pt")


def test_batchnorm_recalibration_is_the_plain_average(data_root, tiny_cfg):
    from orchard_yield.io.hops import list_tiles
    from orchard_yield.nn.model import HAPT3D
    from orchard_yield.nn.preprocess import prepare_tile
    from orchard_yield.training.train import load_train_config, recalibrate_batchnorm, recalibration_tiles

    cfg = load_train_config(tiny_cfg)
    torch.manual_seed(0)
    model = HAPT3D(cfg.model).eval()
    paths = recalibration_tiles(list_tiles(data_root, "train"), 5)
    assert len(paths) == 2  # all there are, each once
    weights = {k: v.clone() for k, v in model.state_dict().items() if "running" not in k and "num_batches" not in k}
    bn = next(m for m in model.modules() if isinstance(m, torch.nn.BatchNorm1d))
    seen = []
    hook = bn.register_forward_hook(lambda mod, inp, out: seen.append(inp[0].feats.detach().mean(0)))
    recalibrate_batchnorm(model, cfg.model, paths, "cpu")
    hook.remove()
    assert len(seen) == 2 and torch.allclose(bn.running_mean, (seen[0] + seen[1]) / 2, atol=1e-6)
    assert not model.training and bn.momentum == 0.1
    first = {k: v.clone() for k, v in model.state_dict().items()}
    recalibrate_batchnorm(model, cfg.model, paths[::-1], "cpu")  # order and earlier stats do not matter
    assert all(torch.allclose(v, model.state_dict()[k], atol=1e-6) for k, v in first.items())
    assert all(torch.equal(v, model.state_dict()[k]) for k, v in weights.items())
    from orchard_yield.io.hops import read_tile

    c = read_tile(paths[0])
    assert prepare_tile(c.xyz, c.colors, cfg.model).n_voxels > 0
