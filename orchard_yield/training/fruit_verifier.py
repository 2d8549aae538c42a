"""Training and scoring the fruit verifier (orchard_yield.orchard.fruit_verify) on synthetic tiles run
through tile → segment: features of each apple instance, labelled real when it matches an observable true
apple (IoU > 0.5); logistic regression or gradient-boosted trees (``--kind``), Platt-calibrated on val
(or, for the regression, with ``--platt-on out-of-fold`` on the training tiles' out-of-fold logits). Its
operating point (``min_p``, the count stage's default min_p_fruit) is where the count stage's fruit F1
on the calibration tiles peaks (:func:`count_f1_by_min_p`). Writes ``models/fruit_verifier.json``; the
shipped file's recipe is ``scripts/build_models.sh verifier``.

    python -m orchard_yield.training.fruit_verifier train --data ROOT [--data ROOT2 ...] --work DIR [--out FILE]
        [--platt-on val|out-of-fold] [--ignore FEATURE ...] [--tree-prior N] [--kind logistic|trees]
    python -m orchard_yield.training.fruit_verifier score --data ROOT --work DIR [--split test]
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np

from orchard_yield.config import DEFAULT_MIN_P
from orchard_yield.labels import APPLE
from orchard_yield.orchard.fruit_verify import (
    FEATURES,
    VERIFIER_PATH,
    Candidates,
    TreeEnsemble,
    Verifier,
    adapt_to_trees,
    candidates_from_labeled,
    fill_colour,
    operating_min_p,
)


def labelled_candidates(workspace: str | os.PathLike, truth) -> tuple[Candidates, np.ndarray]:
    """Features of a workspace's apple instances and whether each is a real fruit (IoU > 0.5 with an
    observable true apple); ``truth`` an :class:`orchard_yield.training.evaluate.CloudTruth`."""
    from orchard_yield.io import read_cloud
    from orchard_yield.runtime.workspace import Workspace
    from orchard_yield.training.metrics import matched_predictions

    ws = Workspace(workspace, create=False)
    lab_path = ws.output("segment", "labeled_ply")
    cand = candidates_from_labeled(lab_path)
    lab = read_cloud(lab_path)
    sem = np.asarray(lab.fields["semantic"], np.int64)
    pf = np.where(sem == APPLE, np.asarray(lab.fields["instance"], np.int64), 0)
    ok = matched_predictions(truth.fruit, pf)
    return cand, np.array([ok.get(int(i), False) for i in cand.ids], dtype=bool)


def _collect(data_root, split: str, work: Path, min_points: int, model=None, tiles: list | None = None,
             observable: list | None = None, trees: list | None = None) -> tuple[np.ndarray, np.ndarray, list]:  # fmt: skip
    """Features and labels of every candidate of ``split`` run through tile -> segment; ``names`` the sensor
    of each; ``tiles`` (when given, a list) receives the index of each candidate's tile, ``observable`` the
    number of true apples of at least ``min_points`` points of each tile (what the evaluation counts),
    ``trees`` each candidate's tree id."""
    from orchard_yield.io.hops import list_tiles
    from orchard_yield.training.evaluate import cloud_truth, run_stages_on

    xs, ys, names = [], [], []
    for k, (sensor, path) in enumerate(list_tiles(data_root, split)):
        ws = work / split / sensor / path.stem
        run_stages_on(path, ws, model, count=False)  # the verifier learns from segment's instances
        truth = cloud_truth(path)
        cand, y = labelled_candidates(ws, truth)
        if observable is not None:
            observable.append(int((np.unique(truth.fruit[truth.fruit > 0], return_counts=True)[1] >= min_points).sum()))
        keep = cand.points >= min_points  # what the count stage would consider
        xs.append(cand.features[keep])
        ys.append(y[keep])
        names += [sensor] * int(keep.sum())
        if tiles is not None:
            tiles += [k] * int(keep.sum())
        if trees is not None:
            trees += cand.tree[keep].tolist()
    return np.concatenate(xs), np.concatenate(ys), names


def _out_of_fold_logits(z: np.ndarray, y: np.ndarray, groups: np.ndarray, seed: int, w: np.ndarray,
                        folds: int = 5) -> np.ndarray:  # fmt: skip
    """Logits of each training candidate from a regression fitted without its tile (GroupKFold by tile):
    what the Platt step calibrates, so that the calibration sees the orchards of the training set
    without having been fitted on them."""
    from sklearn.linear_model import LogisticRegression
    from sklearn.model_selection import GroupKFold

    if len(np.unique(groups)) < 2:
        raise ValueError("out-of-fold calibration needs at least 2 training tiles")
    out = np.zeros(len(y))
    for tr, te in GroupKFold(n_splits=min(folds, len(np.unique(groups)))).split(z, y, groups):
        m = LogisticRegression(C=1.0, max_iter=2000, random_state=seed).fit(z[tr], y[tr], sample_weight=w[tr])
        out[te] = m.decision_function(z[te])
    return out


def reliability(p: np.ndarray, y: np.ndarray, bins: int = 10) -> list[dict]:
    """Reliability table: per probability bin, candidates, mean p and the fraction that are real."""
    edges = np.linspace(0, 1, bins + 1)
    out = []
    for lo, hi in zip(edges[:-1], edges[1:]):
        m = (p >= lo) & ((p < hi) if hi < 1 else (p <= hi))
        if m.any():
            out.append({"bin": f"{lo:.1f}-{hi:.1f}", "n": int(m.sum()), "mean_p": round(float(p[m].mean()), 3),
                        "real": round(float(y[m].mean()), 3)})  # fmt: skip
    return out


def f1_by_threshold(p: np.ndarray, y: np.ndarray, thresholds=(0.1, 0.2, 0.3, 0.4, 0.5, 0.6)) -> dict[str, float]:
    """F1 of keeping the candidates with p >= t (positives: real fruits), per threshold t."""
    out = {}
    for t in thresholds:
        keep = p >= t
        tp = int((keep & y).sum())
        out[f"{t:.1f}"] = round(2 * tp / (int(keep.sum()) + int(y.sum())), 4) if (keep.any() or y.any()) else float("nan")
    return out


def _adapted(p: np.ndarray, tiles: list, trees: list, ver: Verifier) -> np.ndarray:
    """``p`` adapted to each tree of each tile (one cloud each) as the count stage adapts it with the
    verifier's tree_prior; unchanged when that is 0."""
    if ver.tree_prior <= 0:
        return p
    p, t, tr = p.copy(), np.asarray(tiles), np.asarray(trees)
    for k in np.unique(t):
        m = t == k
        p[m] = adapt_to_trees(p[m], tr[m], ver.prior, ver.tree_prior)[0]
    return p


def best_min_p(count_f1: dict[str, float]) -> float:
    """The F1-best threshold of :func:`count_f1_by_min_p`'s table (the lowest of equal ones)."""
    return float(max(count_f1, key=lambda t: (count_f1[t], -float(t))))


MIN_P_GRID = tuple(round(0.05 * k, 2) for k in range(1, 19))  # 0.05 ... 0.9: the operating points tried
TREES = {"max_iter": 100, "learning_rate": 0.1, "max_leaf_nodes": 15, "early_stopping": False}  # kind "trees"


def count_f1_by_min_p(p: np.ndarray, y: np.ndarray, observable: int, grid=MIN_P_GRID) -> dict[str, float]:
    """The count stage's fruit F1 if it kept the candidates with p >= each threshold: 2 TP / (kept +
    observable true apples); the verifier's own F1 ignores the apples the segmenter never found, and with
    most of them missed (docs/model-card.md) the F1-best threshold is lower than the candidates' own."""
    out = {}
    for t in grid:
        keep = p >= t
        out[str(t)] = round(2.0 * float((keep & y).sum()) / max(int(keep.sum()) + observable, 1), 4)
    return out


def verifier_scores(p: np.ndarray, y: np.ndarray, min_p: float = DEFAULT_MIN_P) -> dict[str, float]:
    """The verifier's own precision/recall at ``min_p`` (positives: real fruits), and the candidates'."""
    keep = p >= min_p
    tp = int((keep & y).sum())
    return {"candidates": int(len(y)), "real": int(y.sum()), "kept": int(keep.sum()),
            "precision_before": float(y.mean()) if len(y) else float("nan"),
            "precision": tp / int(keep.sum()) if keep.any() else float("nan"),
            "recall": tp / int(y.sum()) if y.any() else float("nan"),
            "rejected_false": int((~keep & ~y).sum()), "rejected_real": int((~keep & y).sum()),
            "expected_count": float(p.sum()), "brier": float(np.mean((p - y) ** 2)) if len(y) else float("nan")}  # fmt: skip


def train(data_root: str | os.PathLike | list, work: str | os.PathLike, out: str | os.PathLike = VERIFIER_PATH,
          train_split: str = "train", calib_split: str = "val", model=None, seed: int = 0,
          ignore: tuple[str, ...] = (), platt_on: str = "val", tree_prior: float = 0.0,
          kind: str = "logistic") -> dict:  # fmt: skip
    """Fit the verifier on ``train_split`` of one or more data roots (run through the stages into ``work``),
    Platt-calibrate it, write ``out`` and return its info (scores and reliability on ``calib_split``).

    ``platt_on="val"`` (the shipped file's recipe) fits the calibration on ``calib_split``;
    ``"out-of-fold"`` on the training candidates' out-of-fold logits (5 folds of whole tiles), ``calib_split``
    then only scored: with few val tiles p follows their share of real candidates (5 % on the randomised
    val tiles against 23 % in training). Several roots pool their candidates, each root weighing the same.
    ``kind``: ``"logistic"`` regression on the standardised features, or gradient-boosted ``"trees"``
    (scikit-learn's HistGradientBoostingClassifier with ``TREES``, exported to the file as node tables).
    ``ignore``: features left out (held at their mean, coefficient 0). ``tree_prior``: the count stage's
    strength recorded in the file (0 = off); the operating point is then chosen on the val p adapted to
    each val tree, as the count stage will adapt it."""
    from sklearn.linear_model import LogisticRegression

    from orchard_yield.config import CountOptions
    from orchard_yield.runtime.files import atomic_write_json

    if platt_on not in ("val", "out-of-fold"):
        raise ValueError(f"platt_on must be val or out-of-fold (got {platt_on!r})")
    if kind not in ("logistic", "trees") or (kind == "trees" and platt_on != "val"):
        raise ValueError(f"kind must be logistic, or trees with platt_on val (got {kind!r}, {platt_on!r})")
    work = Path(work)
    mp = CountOptions().min_points
    roots = [data_root] if isinstance(data_root, (str, os.PathLike)) else list(data_root)
    if not (np.isfinite(tree_prior) and tree_prior >= 0):
        raise ValueError(f"tree_prior must be a pseudo-count >= 0 (got {tree_prior})")
    parts, val_parts, groups, observable, val_trees, val_tiles = [], [], [], [], [], []
    for i, root in enumerate(roots):  # each root's workspaces apart
        wr = work / f"root{i}" if len(roots) > 1 else work
        g: list[int] = []
        parts.append(_collect(root, train_split, wr, mp, model, tiles=g))
        groups += [1000 * i + k for k in g]
        vk: list[int] = []
        val_parts.append(_collect(root, calib_split, wr, mp, model, tiles=vk, observable=observable, trees=val_trees))
        val_tiles += [1000 * i + k for k in vk]
    x, y = np.concatenate([q[0] for q in parts]), np.concatenate([q[1] for q in parts])
    w = None  # one root: unweighted (the shipped recipe)
    if len(roots) > 1:  # each root weighs the same in total (randomised orchards give 10x the candidates)
        w = np.concatenate([np.full(len(q[1]), len(y) / (len(roots) * max(len(q[1]), 1))) for q in parts])
    xv, yv = np.concatenate([q[0] for q in val_parts]), np.concatenate([q[1] for q in val_parts])
    names_v = [n for q in val_parts for n in q[2]]
    mean = np.nanmean(x, axis=0)  # NaN: a colour feature of a cloud without canopy colour (counts as the mean)
    x = fill_colour(x, mean)
    scale = x.std(axis=0)
    scale[scale < 1e-9] = 1.0
    for f in ignore:
        j = FEATURES.index(f)
        x[:, j] = mean[j]
    z = (x - mean) / scale
    if kind == "trees":
        from sklearn.ensemble import HistGradientBoostingClassifier

        gb = HistGradientBoostingClassifier(**TREES, random_state=seed).fit(x, y, sample_weight=w)
        if gb.n_trees_per_iteration_ != 1:
            raise ValueError("the trees must be a binary classifier's")
        trees = TreeEnsemble.from_sklearn(gb)  # reads scikit-learn's node tables: checked against its own logits
        if not np.allclose(trees.raw(x), gb.decision_function(x), rtol=0, atol=1e-9):
            raise RuntimeError("this scikit-learn's tree tables are not read correctly; use --kind logistic")
        ver = Verifier(mean, scale, np.zeros(len(FEATURES)), 0.0, trees=trees)
    else:
        lr = LogisticRegression(C=1.0, max_iter=2000, random_state=seed).fit(z, y, sample_weight=w)
        ver = Verifier(mean, scale, lr.coef_[0].copy(), float(lr.intercept_[0]))
    tr_info: dict = {"split": train_split, "candidates": int(len(y)), "real": int(y.sum()), "ignored": list(ignore),
                     "platt_on": platt_on, "kind": kind}  # fmt: skip
    if platt_on == "val":
        platt = LogisticRegression(C=1e6, max_iter=2000).fit(ver.logit(xv)[:, None], yv)
        ver.prior = float(yv.mean())  # p is calibrated for the val candidates' share of real fruit
    else:
        oof = _out_of_fold_logits(z, y, np.asarray(groups), seed, np.ones(len(y)) if w is None else w)
        platt = LogisticRegression(C=1e6, max_iter=2000).fit(oof[:, None], y, sample_weight=w)
        ver.prior = float(np.average(y, weights=w))
        p_oof = platt.predict_proba(oof[:, None])[:, 1]
        tr_info.update(out_of_fold=verifier_scores(p_oof, y), f1_by_min_p=f1_by_threshold(p_oof, y))
    ver.platt_a, ver.platt_b = float(platt.coef_[0, 0]), float(platt.intercept_[0])
    pv = ver.predict(xv)
    ver.tree_prior = float(tree_prior)
    pv = _adapted(pv, val_tiles, val_trees, ver)  # p as the count stage gives it
    count_f1 = count_f1_by_min_p(pv, yv, sum(observable))
    ver.min_p = best_min_p(count_f1)
    per = {s: verifier_scores(pv[np.array(names_v) == s], yv[np.array(names_v) == s], ver.min_p)
           for s in sorted(set(names_v))}
    ver.info = {"train": tr_info,
                "calibration": {"split": calib_split, **verifier_scores(pv, yv, ver.min_p), "per_sensor": per,
                                "reliability": reliability(pv, yv), "f1_by_min_p": f1_by_threshold(pv, yv),
                                "observable": int(sum(observable)), "count_f1_by_min_p": count_f1,
                                "min_p": ver.min_p},
                "data_root": [str(r) for r in roots]}  # fmt: skip
    atomic_write_json(Path(out), ver.to_dict())
    return ver.info


def score(data_root: str | os.PathLike, work: str | os.PathLike, split: str = "test", model=None,
          verifier: Verifier | None = None) -> dict:  # fmt: skip
    """The verifier's own precision/recall (and reliability) on ``split`` run through tile -> segment, with
    p adapted to each tree as the count stage adapts it and at the file's operating point."""
    from orchard_yield.config import CountOptions

    obs: list[int] = []
    tiles: list[int] = []
    trees: list[int] = []
    x, y, names = _collect(data_root, split, Path(work), CountOptions().min_points, model, tiles=tiles,
                           observable=obs, trees=trees)  # fmt: skip
    ver = verifier or Verifier.load()
    p, t = _adapted(ver.predict(x), tiles, trees, ver), operating_min_p(ver, None)
    nm = np.array(names)
    return {"split": split, "min_p": t, **verifier_scores(p, y, t), "reliability": reliability(p, y),
            "observable": int(sum(obs)), "count_f1_by_min_p": count_f1_by_min_p(p, y, sum(obs)),
            "per_sensor": {s: verifier_scores(p[nm == s], y[nm == s], t) for s in sorted(set(names))}}  # fmt: skip


def main(argv: list[str] | None = None) -> None:
    """``python -m orchard_yield.training.fruit_verifier train --data ROOT --work DIR [--out FILE]`` (fit on
    ROOT/train, calibrate on ROOT/val) or ``... score --data ROOT --work DIR [--split test]``."""
    import argparse

    ap = argparse.ArgumentParser(prog="python -m orchard_yield.training.fruit_verifier")
    sub = ap.add_subparsers(dest="cmd", required=True)
    t = sub.add_parser("train", help="fit on ROOT/train, calibrate on ROOT/val (both run through the stages)")
    s = sub.add_parser("score", help="the verifier's precision/recall on a split run through the stages")
    t.add_argument("--data", required=True, action="append", help="data root (repeatable: pooled)")
    s.add_argument("--data", required=True)
    for q in (t, s):
        q.add_argument("--work", required=True)
        q.add_argument("--model", default=None)
    t.add_argument("--out", default=str(VERIFIER_PATH))
    t.add_argument("--platt-on", choices=("val", "out-of-fold"), default="val",
                   help="fit the calibration on the val split (the shipped recipe) or on out-of-fold training logits")
    t.add_argument("--ignore", action="append", default=[], choices=FEATURES, help="leave a feature out (repeatable)")
    t.add_argument("--kind", choices=("logistic", "trees"), default="logistic",
                   help="logistic regression or gradient-boosted trees (with --platt-on val)")
    t.add_argument("--tree-prior", type=float, default=0.0,
                   help="the count stage's tree_prior recorded in the file (0 = off); the operating point is chosen with it")
    s.add_argument("--split", default="test")
    a = ap.parse_args(argv)
    if a.cmd == "train":
        info = train(a.data, a.work, a.out, model=a.model, ignore=tuple(a.ignore), platt_on=a.platt_on,
                     tree_prior=a.tree_prior, kind=a.kind)
        print(json.dumps(info, indent=1))
    else:
        print(json.dumps(score(a.data, a.work, a.split, a.model), indent=1))


if __name__ == "__main__":
    main()
