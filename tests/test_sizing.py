"""Noise-aware fruit sizing (orchard_yield/orchard/sizing.py, spherefit.fit_sphere_noisy): generated caps at
1–10 mm noise and 30°–180° visibility, merged pairs and triples, a 5-point fruit, the shrinkage on a
hand-checked example, size classes, and the count stage end to end on a small synthetic workspace."""

from __future__ import annotations

import json
import math

import numpy as np
import pandas as pd
import pytest

from orchard_yield.stages.count import CountOptions


def _cap(rng, d, n, cap_deg, noise, centre=np.zeros(3), view=np.array([0.0, -1.0, 0.3]), los=False):
    """``n`` points of a sphere of diameter ``d`` seen from ``view`` over a cap of full angle ``cap_deg``;
    Gaussian noise ``noise``, isotropic or (``los``) along the line of sight plus 0.5 mm isotropic."""
    view = view / np.linalg.norm(view)
    v = rng.normal(size=(n * 400, 3))
    v /= np.linalg.norm(v, axis=1)[:, None]
    v = v[v @ view > np.cos(np.radians(cap_deg / 2))][:n]
    if los:
        e = rng.normal(scale=noise, size=(len(v), 1)) * view + rng.normal(scale=0.0005, size=v.shape)
    else:
        e = rng.normal(scale=noise, size=v.shape)
    return centre + v * d / 2 + e


OPTS = CountOptions.build()  # noise along the line of sight (the default)
OPTS_ISO = CountOptions.build(noise_model="isotropic")


def _size_many(noise_mm, cap_deg, n, reps=16, seed=0, los=False):
    from orchard_yield.orchard.sizing import size_fruit

    rng = np.random.default_rng(seed)
    err, sized, at_bound = [], [], 0
    for k in range(reps):
        d = rng.uniform(0.062, 0.085)
        p = _cap(rng, d, n, cap_deg, noise_mm / 1000, los=los)
        f = size_fruit(p, noise_mm / 1000, OPTS if los else OPTS_ISO, seed=k)
        sized.append(f.sized)
        if f.sized:
            err.append((f.diameter - d) * 1000)
            assert f.reason == "" and np.isfinite(f.diameter_sd) and f.diameter_sd > 0
            at_bound += any(abs(f.diameter - b) < 5e-4 for b in (OPTS.min_diameter, OPTS.max_diameter))
        else:
            assert math.isnan(f.diameter) and f.reason  # no diameter, never the prior's bound
    return np.array(err), float(np.mean(sized)), at_bound


@pytest.mark.parametrize("noise_mm,cap_deg,n,max_bias,max_mae,min_sized", [
    (1, 180, 40, 0.5, 1.0, 1.0),
    (1, 120, 40, 1.0, 2.0, 1.0),
    (3, 180, 40, 1.0, 2.5, 0.9),
    (5, 180, 60, 2.0, 3.5, 0.8),
    (10, 180, 150, 2.5, 5.0, 0.7),
])  # fmt: skip
def test_caps_sized_within_bounds(noise_mm, cap_deg, n, max_bias, max_mae, min_sized):
    """Isotropic noise, fitted with the isotropic model (non-central χ likelihood)."""
    err, sized, at_bound = _size_many(noise_mm, cap_deg, n)
    assert sized >= min_sized
    assert abs(err.mean()) <= max_bias and np.abs(err).mean() <= max_mae
    assert at_bound == 0


@pytest.mark.parametrize("noise_mm,cap_deg,n,max_bias,max_mae,min_sized", [
    (3, 180, 40, 1.0, 2.5, 0.9),
    (5, 180, 60, 2.0, 3.5, 0.8),
    (10, 180, 150, 3.0, 5.0, 0.7),
])  # fmt: skip
def test_line_of_sight_caps_sized_within_bounds(noise_mm, cap_deg, n, max_bias, max_mae, min_sized):
    """Noise along the view (a scanner's range, a depth camera): the default model and its bootstrap."""
    err, sized, at_bound = _size_many(noise_mm, cap_deg, n, los=True)
    assert sized >= min_sized
    assert abs(err.mean()) <= max_bias and np.abs(err).mean() <= max_mae
    assert at_bound == 0


def test_line_of_sight_bias_on_a_small_cap_is_reduced_not_removed():
    """5 mm of line-of-sight noise on a 120° cap: the plain fit is ~10 mm small; the bootstrap removes a
    third of that, not all (its copies start from the biased fit) — the limit docs/benchmarks.md reports."""
    from orchard_yield.orchard.sizing import Noise, _fit_part

    rng = np.random.default_rng(0)
    err = {0: [], 8: []}
    for k in range(10):
        d = rng.uniform(0.062, 0.085)
        p = _cap(rng, d, 150, 120, 0.005, los=True)
        for b in err:
            f = _fit_part(p, Noise(0.005, 0.005, 0.0), CountOptions.build(bootstrap=b), k)[0]
            err[b].append((2 * f.radius - d) * 1000)
    plain, boot = np.mean(err[0]), np.mean(err[8])
    assert plain < -7 and plain + 2 < boot < 0


@pytest.mark.parametrize("noise_mm,cap_deg,n", [(1, 30, 40), (3, 30, 150), (5, 60, 40), (10, 90, 15), (10, 60, 40)])
@pytest.mark.parametrize("los", [False, True])
def test_tiny_or_noisy_caps_are_unsized(noise_mm, cap_deg, n, los):
    err, sized, _ = _size_many(noise_mm, cap_deg, n, los=los)
    assert sized <= 0.1  # a flat or noisy cap gets no diameter (NaN + reason), not the 100 mm bound


def test_noise_aware_fit_removes_the_noise_inflation():
    """Least squares returns about r + σ²/r on a noisy sphere; the likelihood with the noise does not."""
    from orchard_yield.geometry.spherefit import fit_sphere_noisy

    rng = np.random.default_rng(2)
    p = _cap(rng, 0.07, 3000, 360, 0.01)
    ml = fit_sphere_noisy(p, 0.01)
    ls = fit_sphere_noisy(p, 0.0005, trim=1e6)  # σ → 0: the geometric least-squares fit
    assert abs(ml.diameter_sd) < 0.002 and abs(2 * ml.radius - 0.07) < 0.0015
    assert 2 * ls.radius - 0.07 > 0.002  # inflated by ≈ 2σ²/r = 5.7 mm
    assert ml.cap_deg > 300


def test_noise_estimated_from_the_apples():
    from orchard_yield.orchard.sizing import estimate_noise

    rng = np.random.default_rng(4)
    for noise in (0.002, 0.006):
        groups = [_cap(rng, rng.uniform(0.06, 0.08), 60, 160, noise) for _ in range(40)]
        assert estimate_noise(groups, OPTS).sigma == pytest.approx(noise, rel=0.2)
    assert estimate_noise(groups, CountOptions.build(noise=0.003)).sigma == 0.003


def test_five_point_fruit_is_counted_not_sized():
    from orchard_yield.orchard.sizing import size_fruit

    p = _cap(np.random.default_rng(1), 0.07, 5, 120, 0.001)
    f = size_fruit(p, 0.001, OPTS)
    assert not f.sized and f.reason == "too_few_points" and math.isnan(f.diameter) and f.k == 1
    assert np.allclose(f.center, p.mean(axis=0))


@pytest.mark.parametrize("k", [2, 3])
def test_merged_fruit_recovered(k):
    """Touching apples in one instance: k found, each sized."""
    from orchard_yield.orchard.sizing import size_fruit

    rng = np.random.default_rng(10 + k)
    found = []
    for rep in range(4):
        ds = rng.uniform(0.065, 0.08, k)
        ctrs = [np.zeros(3)]
        for j in range(1, k):  # each new apple touches the previous one, sideways
            a = rng.uniform(-0.6, 0.6)
            step = (ds[j - 1] + ds[j]) / 2
            ctrs.append(ctrs[-1] + step * np.array([np.cos(a), 0.0, np.sin(a)]))
        p = np.vstack([_cap(rng, d, 80, 160, 0.0015, centre=c) for d, c in zip(ds, ctrs)])
        f = size_fruit(p, 0.0015, OPTS, seed=rep)
        found.append(f.k)
        if f.k == k:
            assert f.sized and abs(f.diameter - ds.mean()) < 0.004
    assert found.count(k) >= 3
    # same input, same answer (seeded k-means and bootstrap)
    again = size_fruit(p, 0.0015, OPTS, seed=3)
    assert again.k == f.k and np.array_equal(again.parts_d, size_fruit(p, 0.0015, OPTS, seed=3).parts_d, equal_nan=True)
    # a single apple of the same quality is not split
    single = size_fruit(_cap(rng, 0.09, 200, 180, 0.0015), 0.0015, OPTS)
    assert single.k == 1 and single.sized


def test_shrinkage_hand_checked():
    """Two trees; τw, ω floors aside the posterior is the textbook normal–normal mix."""
    from orchard_yield.orchard.sizing import _paule_mandel, shrink

    x = np.array([70.0, 74.0, 80.0, np.nan])
    sd = np.array([2.0, 2.0, 2.0, np.nan])
    tree = np.array([1, 1, 2, 2])
    mu, se, t2 = _paule_mandel(x[:3], sd[:3] ** 2)
    # PM: Σ (x-μ)²/(4+τ²) = 2 with equal weights → μ = mean = 74.667, τ² = Σ(x-μ)²/2 - 4
    assert mu == pytest.approx(np.mean(x[:3]))
    assert t2 == pytest.approx(np.sum((x[:3] - mu) ** 2) / 2 - 4, rel=1e-6)
    assert se == pytest.approx(math.sqrt((4 + t2) / 3), rel=1e-6)
    s = shrink(x, sd, tree, (75.0, 10.0))
    # within-tree: tree 1 pooled (70, 74): ss 8 over 1 dof minus noise 4 → τw² = 4; ω² = τ² - τw²
    tw2, om2 = 4.0, t2 - 4.0
    assert s.tau_w == pytest.approx(2.0) and s.omega == pytest.approx(math.sqrt(om2))
    pv = 1 / (om2 + se**2)
    t1 = (mu * pv + (70 + 74) / (tw2 + 4)) / (pv + 2 / (tw2 + 4))
    assert s.tree_mean[0] == pytest.approx(t1)
    # the unsized fruit of tree 2 takes tree 2's distribution
    t2m = (mu * pv + 80 / (tw2 + 4)) / (pv + 1 / (tw2 + 4))
    assert s.mean[3] == pytest.approx(t2m) and s.sd[3] == pytest.approx(math.sqrt(tw2 + 1 / (pv + 1 / (tw2 + 4))))
    # a measured fruit: precision-weighted between its tree and its own measurement
    v = 1 / (1 / (tw2 + 1 / (pv + 2 / (tw2 + 4))) + 1 / 4)
    assert s.sd[0] == pytest.approx(math.sqrt(v)) and 70 < s.mean[0] < t1


def test_oversized_fits_are_told_from_the_block():
    """The mixture of :func:`oversized`: a clean block keeps every size; a block where a third of the fits
    are merged pairs (1.4-2.2 x the fruit) loses those, not its large fruit, and its mean comes back."""
    from orchard_yield.orchard.sizing import OVERSIZED_MIN, _robust_block, oversized

    rng = np.random.default_rng(5)
    clean = rng.normal(66.0, 5.0, 200) + rng.normal(0, 3.0, 200)
    sd = np.full(200, 3.0)
    assert not oversized(clean, sd, 150.0).any()
    true = rng.normal(66.0, 5.0, 60)
    big = 66.0 * rng.uniform(1.4, 2.2, 30)
    x = np.r_[true + rng.normal(0, 3.0, 60), big]
    out = oversized(x, np.full(90, 3.0), 150.0)
    assert out[60:].mean() >= 0.9 and out[:60].sum() <= 3  # the merged fits go, and the top 5 % of fruit at most
    assert abs(np.mean(x[~out]) - 66.0) < 2.0 and _robust_block(x, np.full(90, 9.0))[0] > 75.0  # before: biased
    # NaN (unsized) stays out; too few measurements: nothing is judged
    few = np.r_[x[: OVERSIZED_MIN - 2], np.nan, 140.0]  # OVERSIZED_MIN - 1 measurements
    assert not oversized(few, np.full(len(few), 3.0), 150.0).any()
    assert oversized(np.r_[x[:OVERSIZED_MIN], 140.0], np.full(OVERSIZED_MIN + 1, 3.0), 150.0)[-1]


def test_a_tree_of_larger_fruit_is_not_oversized_nor_a_tight_range():
    """A tree whose fruit are all 22 mm larger than the block's keeps its sizes (most of its parts would be
    rejected: a tree of larger fruit, not of merged clusters); a diameter range whose bound sits just above
    the fruit does not make the uniform part dense enough to reject real sizes."""
    from orchard_yield.orchard.sizing import _drop_oversized, oversized

    rng = np.random.default_rng(3)
    d = np.r_[rng.normal(62.0, 4.0, 80), rng.normal(84.0, 4.0, 10)] / 1000.0
    sizes = [_one_size(v) for v in d]
    trees = np.r_[np.repeat(np.arange(1, 9), 10), np.full(10, 9)]
    alone = oversized(d * 1000.0, np.full(90, 3.0), 150.0)
    assert alone[80:].sum() >= 6  # the block alone would reject most of tree 9
    kept = _drop_oversized(sizes, CountOptions.build(), [np.zeros(3)] * 90, trees)
    assert all(s.sized for s in kept[80:])
    # fruit 75 +/- 7 mm with the range's top at 60 mm (the plausibility bound 90 mm): nothing rejected
    x = np.clip(rng.normal(75.0, 7.0, 200), None, 90.0)
    assert oversized(x, np.full(200, 3.0), 90.0).mean() < 0.02


def test_a_merged_instance_loses_only_its_oversized_part():
    """A merged instance (k = 2) of a 63 mm part and a 130 mm part among 40 apples of ~62 mm: the big part
    is set aside, the instance stays sized at its other part and still counts 2 fruit; the block's sizes
    (the summary's sizing.oversized_parts) count 1 oversized part while no instance is wholly unsized."""
    from dataclasses import replace

    from orchard_yield.orchard.sizing import _drop_oversized, block_sizes

    rng = np.random.default_rng(5)
    sizes = [_one_size(v) for v in rng.normal(62.0, 3.0, 40) / 1000.0]
    sizes.append(replace(_one_size(0.0965), k=2, parts_d=[0.063, 0.130], parts_sd=[0.003, 0.003]))
    opts = CountOptions.build()
    out = _drop_oversized(sizes, opts, [np.zeros(3)] * 41, np.zeros(41, np.int64))
    m = out[-1]
    assert m.sized and m.k == 2 and m.reason == "" and m.oversized_parts == 1
    assert m.diameter == pytest.approx(0.063) and np.isnan(m.parts_d[1]) and m.parts_d[0] == 0.063
    assert all(s.oversized_parts == 0 and s.sized for s in out[:40])
    bs = block_sizes(out, np.ones(41, np.int64), [1], opts)
    assert bs.oversized_parts == 1 and int(bs.k.sum()) == 42


def _one_size(d: float):
    from orchard_yield.orchard.sizing import FruitSize

    return FruitSize(np.zeros(3), 1, True, "", d, 0.003, 200.0, 0.001, 0.002, [d], [0.003])


def test_count_marks_oversized_fits_and_sizes_the_block_without_them():
    """size_fruits on 40 single apples of 64 mm and 12 instances that fit as one sphere of 110-140 mm (what a
    cluster of touching apples on a noisy cloud gives when the merged-fruit split cannot separate it): those
    are unsized ("oversized"), the apples stay sized, and the block's diameter is the apples'."""
    from orchard_yield.orchard.sizing import block_sizes, size_fruits

    rng = np.random.default_rng(11)
    groups = [_cap(rng, 0.064, 120, 180, 0.004) for _ in range(40)]
    groups += [_cap(rng, d, 160, 180, 0.004) for d in rng.uniform(0.11, 0.14, 12)]
    ids = np.arange(1, len(groups) + 1)
    opts = CountOptions.build(noise=0.006)
    _, plain = size_fruits(groups, CountOptions.build(noise=0.006, oversized=False), ids)
    _, sizes = size_fruits(groups, opts, ids)
    assert all(s.sized for s in sizes[:40]) and not any(s.reason == "oversized" for s in sizes[:40])
    marked = [s for s in sizes[40:] if s.reason == "oversized"]
    was_sized = [b for b in plain[40:] if b.sized]
    assert len(was_sized) >= 8 and len(marked) == len(was_sized)  # every big fit that was sized is set aside
    assert all(not s.sized and np.isnan(s.diameter) and 1 <= s.oversized_parts <= s.k for s in marked)
    for s, g in zip(sizes[40:], groups[40:]):  # placed at its points' mean, as an implausible fit is
        if s.reason == "oversized" and s.k == 1:
            assert np.allclose(s.center, g.mean(axis=0))
    bs = block_sizes(sizes, np.ones(len(sizes), np.int64), [1], opts)
    bs_plain = block_sizes(plain, np.ones(len(plain), np.int64), [1], opts)
    assert abs(bs.shrunk.block_mean - 64.0) < abs(bs_plain.shrunk.block_mean - 64.0)
    assert abs(bs.shrunk.block_mean - 64.0) < 3.0
    assert bs.oversized_parts == sum(s.oversized_parts for s in sizes) >= len(marked) and bs_plain.oversized_parts == 0


def test_size_classes_counts():
    from orchard_yield.orchard.sizing import class_labels, size_class_table

    edges = (60.0, 70.0, 80.0)
    assert class_labels(edges) == ["<60", "60-70", "70-80", ">80"]
    post = np.array([55.0, 65.0, 65.0, 75.0, 95.0])
    tab = size_class_table(np.array([1, 1, 2, 2, 2]), np.array([1, 1, 1, 1, 1]), post, np.full(5, 1e-3),
                           np.array([55.0, 65.0, np.nan, 75.0, 95.0]), edges, [1, 2], [1, 1])  # fmt: skip
    t1 = tab[(tab.level == "tree") & (tab.tree_id == 1)].set_index("size_class")
    assert t1["fruits"].to_dict() == {"<60": 1.0, "60-70": 1.0, "70-80": 0.0, ">80": 0.0}
    blk = tab[tab.level == "block"].set_index("size_class")
    assert blk["fruits"].tolist() == [1.0, 2.0, 1.0, 1.0] and blk["fruits_measured"].tolist() == [1, 1, 1, 1]
    # an uncertain fruit at a class edge splits half and half
    half = size_class_table(np.array([1]), np.array([1]), np.array([70.0]), np.array([3.0]), np.array([np.nan]),
                            edges, [1], [1])  # fmt: skip
    assert half.loc[half.size_class == "60-70", "fruits"].iloc[0] == pytest.approx(0.5, abs=0.01)
    from orchard_yield.errors import InputError

    with pytest.raises(InputError, match="increase"):
        CountOptions.build(size_classes=(70, 60))


def test_count_stage_end_to_end_on_synth(tmp_path):
    """A small synthetic TLS tile through `count` on its true labels: sizes, kg, intervals, size classes."""
    from test_count import write_segment

    from orchard_yield.io.hops import read_tile
    from orchard_yield.stages.count import run_count
    from orchard_yield.synth.generate import generate, tile_scene

    (path,) = generate(tmp_path / "synth", sensor="TLS", tiles=1, seed=3, split="test", n_points=120_000)
    cloud = read_tile(path)
    f = cloud.fields
    ws = write_segment(tmp_path / "ws", cloud.xyz, {k: f[k] for k in ("semantic", "instance", "tree")},
                       offset=cloud.offset)  # fmt: skip
    run_count(ws)
    d = ws / "count"
    fr = pd.read_parquet(d / "fruits.parquet")
    pt = pd.read_parquet(d / "per_tree.parquet")
    s = json.loads((d / "summary.json").read_text())
    sc = pd.read_csv(d / "size_classes.csv")
    scene = tile_scene(3, "test", 0, "TLS")
    r_true = dict(zip(scene.apples[:, 0].astype(int), scene.apples[:, 5] * 2000))
    sized = fr[fr.diameter_fit_ok & (fr.fruit_count_k == 1)]
    err = sized["diameter_mm"] - sized["fruit_id"].map(r_true)
    assert len(sized) >= 0.6 * len(fr) and abs(err.mean()) < 1.0 and err.abs().mean() < 2.5
    assert fr.loc[~fr.diameter_fit_ok, "diameter_mm"].isna().all()
    assert (fr.loc[fr.diameter_fit_ok, "diameter_mm"].sub(100).abs() > 0.5).all()
    # kg: the visible truth inside a few % and the interval ordered around the estimate
    vis = fr["fruit_id"].map(r_true)
    true_kg = float((0.808 * np.pi * (vis / 10) ** 3 / 6).sum() / 1000)
    assert s["yield_kg_low"] <= s["yield_kg"] <= s["yield_kg_high"]
    assert abs(s["yield_kg"] + (s["orphan_kg"] or 0) - true_kg) / true_kg < 0.10
    assert (pt["yield_kg_low"] <= pt["yield_kg"]).all() and (pt["yield_kg"] <= pt["yield_kg_high"]).all()
    assert (pt["diameter_tree_low_mm"] <= pt["diameter_tree_mm"]).all()
    # size classes: per tree they sum to the tree's fruit; the block to all fruit on trees
    per = sc[sc.level == "tree"].groupby("tree_id")["fruits"].sum()
    assert np.allclose(per.loc[pt.tree_id].to_numpy(), pt["n_fruits"].to_numpy(), atol=0.01)
    assert sc[sc.level == "block"]["fruits"].sum() == pytest.approx(s["fruits_on_trees"], abs=0.01)
    assert s["sizing"]["oversized_parts"] >= s["sizing"]["unsized_by_reason"].get("oversized", 0)
    assert 1.0 < s["sizing"]["noise_mm"] < 2.5 and "size_classes" in json.loads((d / "manifest.json").read_text())["outputs"]
    # the report shows the kg interval, the size table and the size-class plot and table
    from orchard_yield.stages.report import run_report

    html = run_report([ws], tmp_path / "rep").read_text()
    assert 'id="class-table"' in html and 'id="plot-size_classes"' in html and 'id="size-table"' in html
    yt = pd.read_csv(tmp_path / "rep" / "yield_table.csv")
    assert yt["yield_kg_low"].iloc[0] == pytest.approx(s["yield_kg_low"]) and yt["fruits_sized"].iloc[0] > 0
