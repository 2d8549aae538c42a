"""HAPT3D losses: Lovász extension vs its definition, perfect offsets, gradients to every decoder."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
import torch

from orchard_yield.labels import APPLE, CANOPY, GROUND, TRUNK
from orchard_yield.nn.config import ModelConfig
from orchard_yield.nn.losses import class_weights_from_counts, hapt3d_loss, lovasz_binary
from orchard_yield.nn.model import HAPT3D


def _jaccard_loss(mis: set[int], gt: set[int]) -> float:
    """Delta_J(M) = |M| / |G u M| (Berman et al. 2018) for the set M of mispredicted elements."""
    if not mis:
        return 0.0
    return len(mis) / len(gt | mis)


def _lovasz_bruteforce(m: np.ndarray, g: np.ndarray) -> float:
    """Lovász extension by its definition: sum_i (m_(i) - m_(i+1)) Delta(S_i), S_i = the i largest errors."""
    order = np.argsort(-m, kind="stable")
    gt = set(np.flatnonzero(g).tolist())
    ms = np.append(m[order], 0.0)
    return sum((ms[i] - ms[i + 1]) * _jaccard_loss(set(order[: i + 1].tolist()), gt) for i in range(len(m)))


@pytest.mark.parametrize("seed", range(6))
def test_lovasz_equals_definition(seed: int):
    rng = np.random.default_rng(seed)
    n = int(rng.integers(2, 8))
    m = rng.uniform(0, 1, n)
    g = rng.uniform(size=n) < 0.5
    g[0] = True
    ours = float(lovasz_binary(torch.tensor(m), torch.tensor(g)))
    assert ours == pytest.approx(_lovasz_bruteforce(m, g), rel=1e-12, abs=1e-12)


def test_lovasz_extension_matches_set_function_on_binary_vectors():
    g = np.array([1, 0, 1, 1, 0], bool)
    for bits in itertools.product([0, 1], repeat=5):
        m = np.array(bits, float)
        ours = float(lovasz_binary(torch.tensor(m), torch.tensor(g)))
        assert ours == pytest.approx(
            _jaccard_loss(set(np.flatnonzero(m).tolist()), set(np.flatnonzero(g).tolist()))
        )


def _scene(seed: int = 0):
    """Voxels: ground, canopy, 3 fruits and 2 trunks in 2 trees; well separated instance centres."""
    rng = np.random.default_rng(seed)
    sem, inst, tree, pos = [], [], [], []

    def add(cls, n, iid, tid, centre, spread):
        sem.append(np.full(n, cls)), inst.append(np.full(n, iid)), tree.append(np.full(n, tid))
        pos.append(np.asarray(centre) + rng.normal(0, spread, (n, 3)))

    add(GROUND, 40, 0, 0, [0, 0, 0], 0.3)
    add(CANOPY, 40, 0, 0, [0, 0, 0.6], 0.2)
    add(TRUNK, 15, 1, 1, [-1, 0, 0.3], 0.03)
    add(TRUNK, 15, 2, 2, [1, 0, 0.3], 0.03)
    add(APPLE, 10, 10, 1, [-1.2, 0.1, 0.7], 0.01)
    add(APPLE, 10, 11, 1, [-0.8, -0.1, 0.8], 0.01)
    add(APPLE, 10, 12, 2, [1.0, 0.2, 0.7], 0.01)
    cat = lambda x: torch.from_numpy(np.concatenate(x))  # noqa: E731
    return {"semantic": cat(sem).long(), "instance": cat(inst).long(), "tree": cat(tree).long(),
            "positions": cat(pos).float()}  # fmt: skip


def test_perfect_offsets_give_near_zero_instance_loss():
    b = _scene()
    p = b["positions"]
    v = len(p)

    def centres(ids, scale):
        e = torch.zeros_like(p)
        for j in ids.unique():
            if j > 0:
                e[ids == j] = p[ids == j].mean(0) * scale
        return e

    thing = (b["semantic"] == APPLE) | (b["semantic"] == TRUNK)
    inst_e = torch.where(thing[:, None], centres(b["instance"], 1.0), p)
    tree_e = torch.where(thing[:, None], centres(b["tree"], 3.0), p)  # trees 6 units apart (var 0.5)
    logits = torch.full((v, 6), -10.0)
    logits[torch.arange(v), b["semantic"]] = 10.0
    out = {"semantic_logits": logits, "inst_embed": inst_e, "tree_embed": tree_e}
    total, parts = hapt3d_loss(out, b)
    assert parts["instance"] < 1e-3 and parts["tree"] < 1e-2 and parts["semantic"] < 1e-3
    assert parts["n_instances"] == 5 and parts["n_trees"] == 2
    # collapsing everything to one point is strongly penalised
    bad = {"semantic_logits": logits, "inst_embed": torch.zeros_like(p), "tree_embed": torch.zeros_like(p)}
    _, pb = hapt3d_loss(bad, b)
    assert pb["instance"] > 0.3 and pb["tree"] > 0.2


def test_cross_entropy_ignores_void_and_divides_by_weight_sum():
    logits = torch.randn(5, 6, dtype=torch.float64)
    sem = torch.tensor([0, 1, 3, 3, 4])
    w = torch.tensor([1.0, 2.0, 1.0, 5.0, 7.0, 1.0], dtype=torch.float64)
    b = {
        "semantic": sem,
        "instance": torch.zeros(5, dtype=torch.long),
        "tree": torch.zeros(5, dtype=torch.long),
    }
    out = {"semantic_logits": logits, "inst_embed": torch.zeros(5, 3), "tree_embed": torch.zeros(5, 3)}
    _, parts = hapt3d_loss(out, b, w)
    lp = torch.log_softmax(logits, 1)
    keep = sem > 0
    expect = -(w[sem[keep]] * lp[keep, sem[keep]]).sum() / w[sem[keep]].sum()
    assert parts["semantic"] == pytest.approx(float(expect), rel=1e-12)
    assert parts["instance"] == 0.0 and parts["tree"] == 0.0


def test_class_weights_from_counts():
    w = class_weights_from_counts([5, 50, 25, 20, 5, 0])
    assert w.tolist() == [1.0, 2.0, 4.0, 5.0, 20.0, 1.0]


def test_gradients_reach_every_decoder():
    b = _scene(1)
    v = len(b["semantic"])
    coords = np.floor(b["positions"].numpy() / 0.02).astype(np.int32)
    coords[:, 0] += np.arange(v) * 200  # keep voxels unique; spreads the scan over many coarse voxels
    b["coords"] = torch.from_numpy(coords)
    b["feats"] = torch.rand(v, 3)
    cfg = ModelConfig(width=0.125, stem_kernel=3)
    torch.manual_seed(0)
    model = HAPT3D(cfg)
    out = model(b)
    total, parts = hapt3d_loss(out, b)
    assert torch.isfinite(total) and parts["instance"] > 0 and parts["tree"] > 0
    total.backward()
    for name in (
        "encoder",
        "sem_decoder",
        "tree_decoder",
        "inst_decoder",
        "sem_head",
        "tree_head",
        "inst_head",
    ):
        grads = [p.grad for p in getattr(model, name).parameters()]
        assert all(g is not None for g in grads), name
        assert sum(float(g.abs().sum()) for g in grads) > 0, name


def test_var_trunk_changes_only_the_trunk_term():
    from orchard_yield.nn.losses import soft_mask_lovasz

    b = _scene()
    p = b["positions"]
    torch.manual_seed(0)
    e = p + 0.05 * torch.randn_like(p)
    out = {"semantic_logits": torch.zeros(len(p), 6), "inst_embed": e, "tree_embed": e}
    _, same = hapt3d_loss(out, b, var_inst=0.01)
    _, explicit = hapt3d_loss(out, b, var_inst=0.01, var_trunk=0.01)
    assert same == explicit  # None means var_inst, as the reference
    _, wide = hapt3d_loss(out, b, var_inst=0.01, var_trunk=0.5)
    sem, inst = b["semantic"], b["instance"]
    fruit, trunk = sem == APPLE, sem == TRUNK
    lf, nf = soft_mask_lovasz(e, torch.where(fruit, inst, 0), fruit, 0.01)
    lt, nt = soft_mask_lovasz(e, torch.where(trunk, inst, 0), trunk, 0.5)
    assert wide["instance"] == pytest.approx(float((lf + lt) / (nf + nt)), rel=1e-6)
    assert wide["instance"] != same["instance"] and wide["tree"] == same["tree"]
