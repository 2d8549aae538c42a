"""Fruit verifier: features of apple instances, the shipped verifier's probabilities, count outputs."""

from __future__ import annotations

import json

import numpy as np
import pandas as pd
import pytest
from test_count import make_scene, write_segment

from orchard_yield.config import DEFAULT_MIN_P
from orchard_yield.labels import APPLE, CANOPY, GROUND, POLE
from orchard_yield.orchard.fruit_verify import (
    COLOUR_VARIANCE_FLOOR,
    FEATURES,
    LOCAL_COLOUR_MIN_VOXELS,
    Verifier,
    _colour_spread,
    _mahalanobis,
    candidates_from_arrays,
)
from orchard_yield.training.fruit_verifier import (
    best_min_p,
    count_f1_by_min_p,
    f1_by_threshold,
    reliability,
    verifier_scores,
)


def _scene(seed=0):
    """Ground, a canopy ball (green), a red apple cap in it (id 1), a flat green leaf patch labelled apple
    (id 2), a red sphere lying on the ground (id 3), an apple cap stuck to a pole (id 4)."""
    rng = np.random.default_rng(seed)
    parts = []

    def add(p, sem, inst, rgb):
        parts.append((p, sem, inst, np.tile(rgb, (len(p), 1))))

    add(np.c_[rng.uniform(-1, 2, 3000), rng.uniform(-1, 1, 3000), rng.normal(0, 0.005, 3000)], GROUND, 0,
        [110, 90, 60])  # fmt: skip
    u = rng.normal(size=(4000, 3))
    u = u / np.linalg.norm(u, axis=1, keepdims=True) * rng.uniform(0.2, 0.6, (4000, 1))
    add(u + [0, 0, 1.8], CANOPY, 0, [60, 90, 40])
    v = rng.normal(size=(2000, 3))
    v /= np.linalg.norm(v, axis=1, keepdims=True)
    cap = v[v[:, 1] < -0.3][:150] * 0.035
    add(cap + [0.1, -0.5, 1.6], APPLE, 1, [170, 40, 35])
    leaf = np.c_[rng.uniform(-0.04, 0.04, 150), rng.normal(0, 0.001, 150), rng.uniform(-0.03, 0.03, 150)]
    add(leaf + [-0.2, -0.55, 1.9], APPLE, 2, [70, 100, 40])
    add(cap + [1.5, 0.0, 0.035], APPLE, 3, [170, 40, 35])
    px = rng.uniform(0, 2 * np.pi, 800)
    add(np.c_[1.0 + 0.05 * np.cos(px), 0.8 + 0.05 * np.sin(px), rng.uniform(0, 2.5, 800)], POLE, 0, [120, 120, 120])
    add(cap + [1.0, 0.72, 1.2], APPLE, 4, [170, 40, 35])
    xyz = np.concatenate([p[0] for p in parts])
    sem = np.concatenate([np.full(len(p[0]), p[1]) for p in parts])
    inst = np.concatenate([np.full(len(p[0]), p[2]) for p in parts])
    rgb = np.concatenate([p[3] for p in parts]).astype(np.int64)
    leafy = sem == CANOPY  # leaves vary in colour: the canopy's colour spread is what an outlier is measured in
    rgb[leafy] += rng.integers(-12, 13, (int(leafy.sum()), 3))
    return xyz, rgb.astype(np.uint8), sem, inst


def test_features_tell_shape_colour_and_position():
    xyz, rgb, sem, inst = _scene()
    c = candidates_from_arrays(xyz, rgb, sem, inst, np.zeros(len(inst)), np.full(len(inst), 0.9))
    f = {name: c.features[:, k] for k, name in enumerate(FEATURES)}
    assert c.ids.tolist() == [1, 2, 3, 4] and c.points.tolist() == [150, 150, 150, 150]
    apple, leaf, ground, pole = 0, 1, 2, 3
    assert f["sphere_radius"][apple] == pytest.approx(0.035, abs=0.002) and f["sphere_rms_rel"][apple] < 0.05
    assert f["flatness"][leaf] < 0.01 < f["flatness"][apple]  # a flat patch: one tiny PCA eigenvalue
    for col in ("colour_outlier", "colour_outlier_local"):  # red stands out of the green canopy, green doesn't
        assert np.expm1(f[col][apple]) > 4 * np.expm1(f[col][leaf]) and np.expm1(f[col][leaf]) < 3  # in sds
    assert f["height"][ground] < 0.1 and f["height"][apple] > 1.5
    assert f["pole_distance"][pole] < 0.1 < f["pole_distance"][apple]
    assert f["canopy_distance"][apple] < 0.2 and f["canopy_distance"][ground] > 1.0


def test_colour_outlier_hand_computed():
    # a canopy whose colour varies only in red chromaticity (sd 0.1 over 8 voxels: values m +- 0.1 * sqrt(7/8)):
    # a candidate 0.2 redder than its mean is 2 sds away; one of the canopy's mean colour is 0 away
    h = 0.1 * np.sqrt(7 / 8)
    canopy = np.array([[0.3 + h * (-1) ** k, 0.4, 0.5] for k in range(8)])
    mean, inv = _colour_spread(canopy)
    assert mean == pytest.approx([0.3, 0.4, 0.5])
    want = np.log1p(0.2 / np.sqrt(0.01 + COLOUR_VARIANCE_FLOOR))
    got = _mahalanobis(np.array([[0.2, 0.0, 0.0], [0.0, 0.0, 0.0], [-0.2, 0.0, 0.0]]), inv)
    assert got == pytest.approx([want, 0.0, want])
    # the other two directions barely vary: the floor alone scales them
    assert _mahalanobis(np.array([[0.0, 0.01, 0.0]]), inv)[0] == pytest.approx(np.log1p(0.01 / np.sqrt(COLOUR_VARIANCE_FLOOR)))


def test_no_canopy_colour_is_no_colour_evidence():
    """Without canopy, or with a canopy of one colour (a cloud stored with constant RGB), the colour
    features are NaN and count as the training mean, like a cloud without colour."""
    xyz, rgb, sem, inst = _scene()
    ver = Verifier.load()
    full = candidates_from_arrays(xyz, rgb, sem, inst, np.zeros(len(inst)), np.full(len(inst), 0.9))
    assert np.all(np.isfinite(full.features))
    grey = rgb.copy()
    grey[sem == CANOPY] = 128
    no_canopy = sem != CANOPY
    for c in (candidates_from_arrays(xyz, grey, sem, inst, np.zeros(len(inst)), np.full(len(inst), 0.9)),
              candidates_from_arrays(xyz[no_canopy], rgb[no_canopy], sem[no_canopy], inst[no_canopy],
                                     np.zeros(int(no_canopy.sum())), np.full(int(no_canopy.sum()), 0.9))):  # fmt: skip
        colour = [FEATURES.index("colour_outlier"), FEATURES.index("colour_outlier_local")]
        assert np.isnan(c.features[:, colour]).all()
        assert np.isfinite(np.delete(c.features, colour, axis=1)).all()
        p = ver.predict(c.features)
        assert np.all(np.isfinite(p)) and np.allclose(p, ver.predict(c.features, has_rgb=False))
    # a handful of canopy voxels is no spread either (below LOCAL_COLOUR_MIN_VOXELS)
    assert _colour_spread(np.random.default_rng(0).random((LOCAL_COLOUR_MIN_VOXELS - 1, 3))) is None


def test_shipped_verifier_prefers_the_apple():
    xyz, rgb, sem, inst = _scene()
    c = candidates_from_arrays(xyz, rgb, sem, inst, np.zeros(len(inst)), np.full(len(inst), 0.9))
    ver = Verifier.load()
    p = ver.predict(c.features)
    assert np.all((p >= 0) & (p <= 1))
    assert p[0] > 0.5 and p[0] > p[1]  # the red cap in the canopy over a flat green patch
    info = ver.info["calibration"]
    assert info["candidates"] > 100 and 0 <= info["brier"] < 0.25


def test_reliability_and_scores_hand_computed():
    p = np.array([0.05, 0.15, 0.55, 0.65, 0.95, 0.95])
    y = np.array([False, False, True, False, True, True])
    r = reliability(p, y, bins=2)
    assert r == [{"bin": "0.0-0.5", "n": 2, "mean_p": 0.1, "real": 0.0},
                 {"bin": "0.5-1.0", "n": 4, "mean_p": 0.775, "real": 0.75}]  # fmt: skip
    s = verifier_scores(p, y, 0.5)
    assert (s["kept"], s["rejected_false"], s["rejected_real"]) == (4, 2, 0)
    assert s["precision"] == pytest.approx(0.75) and s["recall"] == 1.0 and s["precision_before"] == 0.5
    assert s["expected_count"] == pytest.approx(3.3)
    # keep p >= 0.6: 3 kept, 2 of them real, 3 real in all -> F1 = 2*2 / (3 + 3); p >= 0.1: 5 kept, 3 real
    f1 = f1_by_threshold(p, y, thresholds=(0.1, 0.6))
    assert f1 == {"0.1": pytest.approx(2 * 3 / (5 + 3), abs=1e-4), "0.6": pytest.approx(4 / 6, abs=1e-4)}
    # the count stage's F1 counts the 10 observable apples the segmenter found or not: p >= 0.1 keeps 5 (3 real)
    # -> 2*3 / (5 + 10); p >= 0.6 keeps 3 (2 real) -> 4 / 13; p >= 0.99 keeps none -> 0
    c = count_f1_by_min_p(p, y, observable=10, grid=(0.1, 0.6, 0.99))
    assert c == {"0.1": pytest.approx(6 / 15, abs=1e-4), "0.6": pytest.approx(4 / 13, abs=1e-4), "0.99": 0.0}
    assert best_min_p(c) == 0.1 and best_min_p({"0.2": 0.5, "0.3": 0.5, "0.1": 0.4}) == 0.2  # ties: the lowest


def test_out_of_fold_logits_never_see_their_own_tile():
    """A tile whose labels contradict every other tile's gets logits from the others only."""
    from orchard_yield.training.fruit_verifier import _out_of_fold_logits

    rng = np.random.default_rng(0)
    z = rng.normal(size=(600, 2))
    y = z[:, 0] > 0
    groups = np.repeat(np.arange(6), 100)
    y[groups == 5] = ~y[groups == 5]  # tile 5 says the opposite
    oof = _out_of_fold_logits(z, y, groups, seed=0, w=np.ones(len(y)))
    t5 = groups == 5
    assert np.mean((oof[t5] > 0) == y[t5]) < 0.1  # predicted from tiles 0-4: wrong on tile 5, as it must be
    assert np.mean((oof[~t5] > 0) == y[~t5]) > 0.8


def test_count_outputs_p_fruit_and_expected_counts(tmp_path):
    from orchard_yield.stages.count import CountOptions, run_count

    xyz, fields, gt_tree, _ = make_scene(0)
    ws = write_segment(tmp_path / "ws", xyz, fields)
    run_count(ws)
    fr = pd.read_parquet(ws / "count" / "fruits.parquet")
    pt = pd.read_parquet(ws / "count" / "per_tree.parquet")
    summary = json.loads((ws / "count" / "summary.json").read_text())
    assert fr["p_fruit"].between(0, 1).all() and (fr["p_fruit"] >= Verifier.load().min_p).all()
    exp = fr.groupby("tree_id")["p_fruit"].sum()
    if summary["fruits_rejected"] == 0:
        assert np.allclose(pt.set_index("tree_id")["n_fruits_expected"], exp.reindex(pt["tree_id"]).fillna(0))
    assert summary["fruits_expected"] == pytest.approx(pt["n_fruits_expected"].sum() + fr.loc[
        fr["tree_id"] == 0, "p_fruit"].sum(), abs=1e-2)  # fmt: skip
    # reject everything: nothing counted, the expected count stays
    run_count(ws, CountOptions(min_p_fruit=1.0))
    pt1 = pd.read_parquet(ws / "count" / "per_tree.parquet")
    s1 = json.loads((ws / "count" / "summary.json").read_text())
    assert s1["fruits"] == 0 and pt1["n_fruits"].sum() == 0
    assert s1["fruits_rejected"] > 0 and s1["fruits_expected"] == pytest.approx(summary["fruits_expected"], abs=1e-2)


def test_bad_min_p_fruit_and_verifier_file(tmp_path):
    from orchard_yield.errors import InputError
    from orchard_yield.stages.count import CountOptions

    with pytest.raises(InputError, match="min-p-fruit"):
        CountOptions.build(min_p_fruit=1.5)
    (tmp_path / "v.json").write_text("{}")
    with pytest.raises(InputError, match="not a valid verifier"):
        Verifier.load(tmp_path / "v.json")
    with pytest.raises(InputError, match="missing"):
        Verifier.load(tmp_path / "none.json")
    with pytest.raises(InputError, match="a folder"):
        Verifier.load(tmp_path)
    from orchard_yield.orchard.fruit_verify import VERIFIER_PATH

    d = json.loads(VERIFIER_PATH.read_text())
    d["mean"] = d["mean"][:-1]  # one number short: refused on load, not mid-run
    (tmp_path / "short.json").write_text(json.dumps(d))
    with pytest.raises(InputError, match="finite numbers"):
        Verifier.load(tmp_path / "short.json")


def test_the_verifier_file_is_an_input_of_count(tmp_path):
    """--fruit-verifier picks another file; a changed verifier reruns count, an unchanged one does not."""
    from orchard_yield.errors import InputError
    from orchard_yield.orchard.fruit_verify import VERIFIER_PATH
    from orchard_yield.stages.count import CountOptions, run_count

    xyz, fields, _, _ = make_scene(0)
    ws = write_segment(tmp_path / "ws", xyz, fields)
    run_count(ws)
    s0 = json.loads((ws / "count" / "summary.json").read_text())
    mine = tmp_path / "mine.json"
    d = json.loads(VERIFIER_PATH.read_text())
    mine.write_text(json.dumps(d))
    assert run_count(ws, CountOptions(fruit_verifier=str(mine))).run is True  # another input file
    assert run_count(ws, CountOptions(fruit_verifier=str(mine))).run is False
    s1 = json.loads((ws / "count" / "summary.json").read_text())
    assert s1["fruits"] == s0["fruits"] and s1["fruit_verifier"]["file"] == "mine.json"
    d["platt_b"] = float(d["platt_b"]) - 50.0  # a verifier that rejects every candidate
    mine.write_text(json.dumps(d))
    assert run_count(ws, CountOptions(fruit_verifier=str(mine))).run is True
    assert json.loads((ws / "count" / "summary.json").read_text())["fruits"] == 0
    with pytest.raises(InputError, match="fruit verifier"):
        run_count(ws, CountOptions(fruit_verifier=str(tmp_path / "none.json")))
    assert json.loads((ws / "count" / "summary.json").read_text())["fruits"] == 0  # outputs untouched


def test_tree_prior_adaptation_hand_computed():
    """EM of each tree's share of real candidates (Saerens et al. 2002): the cloud's share solves its
    fixed-point equation, a tree of leaf-like candidates drops towards 0, a loaded tree keeps its fruit,
    candidates on no tree take the cloud's share; strength 0 leaves p as it is."""
    from scipy.optimize import brentq

    from orchard_yield.orchard.fruit_verify import adapt_to_trees

    prior, s = 0.7, 4.0
    p = np.r_[np.full(20, 0.95), np.full(10, 0.3), np.full(30, 0.35), np.full(5, 0.5)]
    tree = np.r_[np.ones(20), np.ones(10), np.full(30, 2), np.zeros(5)].astype(int)
    q0, c0, _ = adapt_to_trees(p, tree, prior, 0.0)
    assert np.array_equal(q0, p) and np.isnan(c0)
    q, cloud, share = adapt_to_trees(p, tree, prior, s)
    ratio = p / (1 - p) * (1 - prior) / prior

    def post(pi):
        return pi * ratio / (pi * ratio + 1 - pi)

    want = brentq(lambda pi: pi - (post(pi).sum() + s * prior) / (len(p) + s), 1e-9, 1 - 1e-9)
    assert cloud == pytest.approx(want, abs=1e-5)
    for t in (1, 2):
        m = tree == t  # each tree's share solves its own equation, pulled to the cloud's
        got = brentq(lambda pi, m=m: pi - (post(pi)[m].sum() + s * cloud) / (m.sum() + s), 1e-9, 1 - 1e-9)
        assert share[t] == pytest.approx(got, abs=1e-5)
    assert share[2] < 0.1 < cloud < share[1]  # the leaf-like tree is all but emptied
    assert np.all(q[tree == 2] < 0.05) and np.all(q[:20] > 0.9)  # the loaded tree keeps its fruit
    assert share[0] == cloud and np.allclose(q[tree == 0], post(cloud)[tree == 0])
    # candidates left out of the estimate (too small to count) are adapted but do not move the shares
    used = np.ones(len(p), bool)
    used[-5:] = False
    used[0] = False  # one of tree 1's
    qu, cloud_u, share_u = adapt_to_trees(p, tree, prior, s, used)
    want_u = brentq(lambda pi: pi - (post(pi)[used].sum() + s * prior) / (used.sum() + s), 1e-9, 1 - 1e-9)
    assert cloud_u == pytest.approx(want_u, abs=1e-5)
    m1 = (tree == 1) & used
    want_1 = brentq(lambda pi: pi - (post(pi)[m1].sum() + s * cloud_u) / (m1.sum() + s), 1e-9, 1 - 1e-9)
    assert share_u[1] == pytest.approx(want_1, abs=1e-5) and qu[0] == pytest.approx(post(share_u[1])[0], abs=1e-6)
    # weak evidence on a large cloud (likelihood ratios all near 1): still the fixed point, where plain
    # EM iterations crawl
    rng = np.random.default_rng(0)
    pw = 1 / (1 + (1 - prior) / prior * np.exp(-rng.normal(-0.001, 0.03, 100_000)))
    _, cw, _ = adapt_to_trees(pw, np.zeros(len(pw), int), prior, s)
    rw = pw / (1 - pw) * (1 - prior) / prior
    fw = brentq(lambda pi: pi - ((pi * rw / (pi * rw + 1 - pi)).sum() + s * prior) / (len(pw) + s), 1e-12, 1 - 1e-12)
    assert cw == pytest.approx(fw, abs=1e-4)
    # a p that is not a number stays as it is and moves nothing; no candidates, no work
    qn, cn, _ = adapt_to_trees(np.r_[p, np.nan], np.r_[tree, 1], prior, s)
    assert np.isnan(qn[-1]) and np.allclose(qn[:-1], q) and cn == pytest.approx(cloud)
    qe, ce, se = adapt_to_trees(np.zeros(0), np.zeros(0, int), prior, s)
    assert len(qe) == 0 and np.isnan(ce) and se == {}
    # none used: every share is the prior's, and p comes back
    qa, ca, _ = adapt_to_trees(p, tree, prior, s, np.zeros(len(p), bool))
    assert ca == pytest.approx(prior) and np.allclose(qa, p)
    # a share equal to the calibration prior gives p back
    q1, _, _ = adapt_to_trees(np.array([0.2, 0.9]), np.array([0, 0]), 0.55, 1e9)
    assert np.allclose(q1, [0.2, 0.9], atol=1e-6)


def test_verifier_file_prior_and_tree_prior(tmp_path):
    """The prior and the count stage's tree_prior travel in the verifier file; bad ones are one line;
    count --tree-prior adapts p as adapt_to_trees does, writes each tree's share and overrides the file's
    strength."""
    from orchard_yield.errors import InputError
    from orchard_yield.orchard.fruit_verify import VERIFIER_PATH, adapt_to_trees, candidates_from_labeled
    from orchard_yield.stages.count import CountOptions, run_count

    shipped = Verifier.load()
    cal = shipped.info["calibration"]
    assert shipped.prior == pytest.approx(cal["real"] / cal["candidates"]) and shipped.tree_prior == 20
    d = json.loads(VERIFIER_PATH.read_text())
    for bad, msg in (({"prior": 1.0}, "strictly between"), ({"tree_prior": -1}, "pseudo-count"),
                     ({"prior": None, "tree_prior": 5}, "needs the prior")):  # fmt: skip
        (tmp_path / "bad.json").write_text(json.dumps({**d, **bad}))
        with pytest.raises(InputError, match=msg):
            Verifier.load(tmp_path / "bad.json")
    for v in (-2, float("inf"), float("nan")):
        with pytest.raises(InputError, match="tree-prior"):
            CountOptions.build(tree_prior=v)
    xyz, fields, _, _ = make_scene(0)
    ws = write_segment(tmp_path / "ws", xyz, fields)
    old = tmp_path / "old.json"  # a verifier from before the prior was recorded: refused before any work
    old.write_text(json.dumps({k: v for k, v in d.items() if k not in ("prior", "tree_prior")}))
    with pytest.raises(InputError, match="no calibration prior") as e:
        run_count(ws, CountOptions(fruit_verifier=str(old), tree_prior=20))
    assert f'"prior": {cal["precision_before"]}' in e.value.hint
    assert not (ws / "count").exists()
    run_count(ws, CountOptions(tree_prior=0, min_p_fruit=0.0))  # every candidate counted, with its raw p
    f0 = pd.read_parquet(ws / "count" / "fruits.parquet")
    s0 = json.loads((ws / "count" / "summary.json").read_text())
    assert pd.read_parquet(ws / "count" / "per_tree.parquet")["fruit_share"].isna().all()
    assert run_count(ws).run is True  # None = the shipped file's 20: another strength reruns count
    assert run_count(ws, CountOptions(tree_prior=20)).run is False  # the same strength given: no rerun
    s = json.loads((ws / "count" / "summary.json").read_text())
    pt = pd.read_parquet(ws / "count" / "per_tree.parquet")
    assert s["fruit_verifier"]["tree_prior"] == 20 and 0 < s["fruit_verifier"]["cloud_fruit_share"] < 1
    assert pt["fruit_share"].between(0, 1).all() and s["fruits_expected"] != s0["fruits_expected"]
    # every counted fruit's p is what adapt_to_trees gives on the same candidates
    lab = ws / "segment" / "labeled.ply"
    cand = candidates_from_labeled(lab)
    want, cloud, _ = adapt_to_trees(shipped.predict(cand.features, cand.has_rgb), cand.tree, shipped.prior, 20,
                                    cand.points >= CountOptions().min_points)  # fmt: skip
    assert s["fruit_verifier"]["cloud_fruit_share"] == pytest.approx(cloud, abs=1e-4)
    f1 = pd.read_parquet(ws / "count" / "fruits.parquet")
    got = dict(zip(f1["fruit_id"], f1["p_fruit"]))
    assert len(got) > 0 and all(got[i] == pytest.approx(w, abs=1e-9) for i, w in zip(cand.ids, want) if i in got)
    raw = dict(zip(f0["fruit_id"], f0["p_fruit"]))
    assert any(abs(got[i] - raw[i]) > 1e-3 for i in got if i in raw)  # adapted, not the raw p
    # a verifier file with tree_prior 0 turns it off; --tree-prior 5 overrides the file
    off = tmp_path / "off.json"
    off.write_text(json.dumps({**d, "tree_prior": 0}))
    run_count(ws, CountOptions(fruit_verifier=str(off)))
    assert pd.read_parquet(ws / "count" / "per_tree.parquet")["fruit_share"].isna().all()
    run_count(ws, CountOptions(fruit_verifier=str(off), tree_prior=5))
    assert json.loads((ws / "count" / "summary.json").read_text())["fruit_verifier"]["tree_prior"] == 5


def test_the_verifier_file_carries_its_operating_point(tmp_path):
    """min_p_fruit None = the verifier file's min_p (DEFAULT_MIN_P for a file without one); the option
    overrides; the value used is what is hashed, so the same threshold given explicitly does not rerun."""
    from orchard_yield.errors import InputError
    from orchard_yield.orchard.fruit_verify import VERIFIER_PATH, operating_min_p
    from orchard_yield.stages.count import CountOptions, run_count

    shipped = Verifier.load()
    assert shipped.min_p is not None and 0 < shipped.min_p < 1
    assert operating_min_p(shipped, None) == shipped.min_p and operating_min_p(shipped, 0.7) == 0.7
    d = json.loads(VERIFIER_PATH.read_text())
    (tmp_path / "none.json").write_text(json.dumps({k: v for k, v in d.items() if k != "min_p"}))
    assert operating_min_p(Verifier.load(tmp_path / "none.json"), None) == DEFAULT_MIN_P
    for bad in (1.5, -0.1, float("nan")):
        (tmp_path / "bad.json").write_text(json.dumps({**d, "min_p": bad}))
        with pytest.raises(InputError, match="min_p must lie between 0 and 1"):
            Verifier.load(tmp_path / "bad.json")
    xyz, fields, _, _ = make_scene(0)
    ws = write_segment(tmp_path / "ws", xyz, fields)
    high = tmp_path / "high.json"
    high.write_text(json.dumps({**d, "min_p": 0.999}))
    run_count(ws, CountOptions(fruit_verifier=str(high)))
    s = json.loads((ws / "count" / "summary.json").read_text())
    assert s["fruit_verifier"]["min_p_fruit"] == 0.999 and s["fruits"] == 0 and s["fruits_rejected"] > 0
    assert run_count(ws, CountOptions(fruit_verifier=str(high), min_p_fruit=0.999)).run is False
    run_count(ws, CountOptions(fruit_verifier=str(high), min_p_fruit=0.0))  # the option overrides the file
    s = json.loads((ws / "count" / "summary.json").read_text())
    assert s["fruit_verifier"]["min_p_fruit"] == 0.0 and s["fruits_rejected"] == 0 and s["fruits"] > 0


def test_tree_ensemble_equals_scikit_learn_and_survives_the_file(tmp_path):
    """The exported trees give scikit-learn's own logits (NaN included), round-trip through the verifier
    file, and a broken node table is one line on load."""
    from sklearn.ensemble import HistGradientBoostingClassifier

    from orchard_yield.errors import InputError
    from orchard_yield.orchard.fruit_verify import TreeEnsemble

    rng = np.random.default_rng(0)
    x = rng.normal(size=(1500, len(FEATURES)))
    x[rng.random(x.shape) < 0.05] = np.nan
    y = np.nan_to_num(x[:, 0]) + np.nan_to_num(x[:, 3]) ** 2 > 1
    gb = HistGradientBoostingClassifier(max_iter=20, max_leaf_nodes=7, early_stopping=False, random_state=0).fit(x, y)
    trees = TreeEnsemble.from_sklearn(gb)
    xt = rng.normal(size=(3000, len(FEATURES)))
    xt[rng.random(xt.shape) < 0.05] = np.nan
    assert np.allclose(trees.raw(xt), gb.decision_function(xt), rtol=0, atol=1e-12)
    ver = Verifier(np.zeros(len(FEATURES)), np.ones(len(FEATURES)), np.zeros(len(FEATURES)), 0.0, trees=trees,
                   info={"train": {"kind": "trees"}})  # fmt: skip
    path = tmp_path / "trees.json"
    path.write_text(json.dumps(ver.to_dict()))
    back = Verifier.load(path)
    finite = np.nan_to_num(xt)  # the colour columns' NaN would count as the mean (0 here): compare on numbers
    assert np.array_equal(back.predict(finite), ver.predict(finite))
    assert np.allclose(back.logit(finite), gb.decision_function(finite), rtol=0, atol=1e-12)
    d = json.loads(path.read_text())
    inner = d["trees"]["leaf"].index(False)
    for key, bad in (("left", 0), ("feature", len(FEATURES))):  # a root that is its own child; a feature not there
        broken = json.loads(json.dumps(d))
        broken["trees"][key][inner] = bad if key == "feature" else broken["trees"]["roots"][0]
        path.write_text(json.dumps(broken))
        with pytest.raises(InputError, match="not a valid verifier file"):
            Verifier.load(path)
    for trees in ({**d["trees"], "value": [[v] for v in d["trees"]["value"]]}, {}, None):  # not flat; empty; gone
        path.write_text(json.dumps({**d, "trees": trees}))
        with pytest.raises(InputError, match="not a valid verifier file"):
            Verifier.load(path)
