"""Fruit verification: a probability that each apple instance of a labeled cloud is one real fruit.

The segmenter calls leaf clusters, trunk knots and fragments "apple" too. Before the count stage
counts an instance, :func:`verify_labeled` describes it by

- **shape**: algebraic sphere fit of its points (radius, RMS residual against the radius), PCA
  flatness and elongation, extent against an apple's diameter;
- **point count against the sensor's density**: its points against the median instance of the cloud;
- **how far its colour stands out from the canopy's**: the Mahalanobis distance of its mean
  chromaticity and brightness from the colours of the cloud's canopy (5 cm voxels), and from those of
  the canopy within 20 cm, each in units of that canopy's own colour spread. The distance has no
  direction, so a fruit counts as apple-coloured by being unlike the leaves, whether it is brighter
  (most synthetic orchards), redder and darker (the held-out shifted ones) or yellow; a signed colour
  difference learnt on one orchard flipped sign on the other (docs/model-card.md, "Fruit verifier");
- **position**: height above the local ground, distance to the canopy and the canopy around it,
  distance to the nearest pole;
- the segmenter's mean confidence,

and a classifier on those features (trained by ``training.fruit_verifier.train`` on synthetic train tiles
run through the stages, then Platt-calibrated on held-out val tiles) gives ``p_fruit``: gradient-boosted
trees (:class:`TreeEnsemble`) in the shipped file, or a logistic regression on the standardised features.
The weights are a small JSON file shipped beside the model (``models/fruit_verifier.json``).
Instances with ``p_fruit`` below ``min_p`` are not counted (the file's own operating point, chosen where
the training's estimate of the count stage's fruit F1 on its val tiles peaks; ``count --min-p-fruit``
overrides it); the expected count of a tree is the sum
of ``p_fruit`` over its candidates, rejected ones included (a calibrated p makes that sum an unbiased
count of the real fruits among them).

**The tree's own prior** (:func:`adapt_to_trees`). The regression's p is calibrated for the share of
real fruit among the candidates it was calibrated on (``Verifier.prior``, 7 % for the shipped file).
A tree that carries no fruit breaks that: all its candidates are leaves, and some of them still pass.
So p is re-weighted to each tree's own share of real candidates, estimated from the candidates
themselves (the fixed point of the EM of Saerens, Latinne & Decaestecker 2002, "Adjusting the outputs
of a classifier to new a priori probabilities", found by bisection): first the cloud's share
(``strength`` pseudo-candidates of the verifier's prior), then each tree's (``strength``
pseudo-candidates of the cloud's). A tree whose best candidates look like leaves ends with a share
near 0 and counts none; a loaded tree keeps its fruit. It is only as good as the regression's
likelihood ratios: with the signed colour differences of the first verifier it dropped nearly all the
fruit of the held-out shifted orchards, whose apples looked like leaves to it; with the colour-outlier
features it holds there, so the shipped file turns it on (``tree_prior`` 20; ``count --tree-prior 0``
turns it off; docs/model-card.md, "The tree's own prior" and "A colour cue that transfers").

Training: ``python -m orchard_yield.training.fruit_verifier train --data ROOT --work DIR --out FILE``
(orchard_yield/training/fruit_verifier.py). The first verifier was a logistic regression: on the 0.1.0
synthetic val tiles it scored F1 0.855 at p >= 0.5 against 0.876 for gradient boosting. On the held-out
shifted orchards the trees kept more of the fruit whose colour is like the leaves', whose shape is the
only cue, so they are shipped (``--kind trees``; docs/model-card.md, "A colour cue that transfers")."""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from orchard_yield.config import DEFAULT_MIN_P  # for verifier files that record no operating point
from orchard_yield.errors import InputError
from orchard_yield.labels import APPLE, CANOPY, GROUND, POLE

VERIFIER_PATH = Path(__file__).resolve().parents[1] / "models" / "fruit_verifier.json"
Z_CLIP = 4.0
APPLE_DIAMETER_M = 0.07
CONTEXT_VOXEL_M = 0.05  # canopy/pole context kept on a 5 cm grid (bounded memory on any cloud)
GROUND_CELL_M = 0.5
COLOUR_RADIUS_M = 0.2
LOCAL_COLOUR_MIN_VOXELS = 8  # fewer canopy voxels: no spread (within COLOUR_RADIUS_M: the cloud's is used)
COLOUR_VARIANCE_FLOOR = 1e-5  # added to the canopy colour covariance (a uniform canopy is not infinitely tight)
FEATURES = (
    "log_points", "log_points_rel", "sphere_radius", "sphere_rms_rel", "flatness", "elongation", "extent_rel",
    "colour_outlier", "colour_outlier_local", "height", "canopy_distance", "log_canopy_near",
    "pole_distance", "confidence",
)  # fmt: skip
COLUMN = {f: k for k, f in enumerate(FEATURES)}  # feature name -> its column
COLOUR_COLUMNS = [COLUMN[f] for f in ("colour_outlier", "colour_outlier_local")]
SHAPE_COLUMNS = [COLUMN[f] for f in ("log_points", "log_points_rel", "sphere_radius", "sphere_rms_rel", "flatness",
                                     "elongation", "extent_rel")]  # fmt: skip


# ============================================================================ features
@dataclass
class Candidates:
    """Apple instances of a labeled cloud: ``ids`` (sorted), ``features`` (n, len(FEATURES); the colour
    features NaN where the cloud's canopy has no colour to compare with), the majority ``tree`` label of
    each, and ``points`` per instance."""

    ids: np.ndarray
    features: np.ndarray
    tree: np.ndarray
    points: np.ndarray
    has_rgb: bool = True


def _voxel_means(xyz: np.ndarray, vals: np.ndarray, size: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(voxel keys (m, 3) int64, summed values (m, k), counts (m,)) of points on a ``size`` grid."""
    key = np.floor(xyz / size).astype(np.int64)
    u, inv, cnt = np.unique(key, axis=0, return_inverse=True, return_counts=True)
    inv = inv.reshape(-1)
    sums = np.stack([np.bincount(inv, weights=vals[:, j], minlength=len(u)) for j in range(vals.shape[1])], axis=1)
    return u, sums, cnt


def _merge_voxels(parts: list[tuple[np.ndarray, np.ndarray, np.ndarray]]) -> tuple[np.ndarray, np.ndarray]:
    """Merge per-chunk voxel sums -> (voxel centres' keys, mean values)."""
    if not parts:
        return np.zeros((0, 3), np.int64), np.zeros((0, 4))
    keys = np.concatenate([p[0] for p in parts])
    sums = np.concatenate([p[1] for p in parts])
    cnts = np.concatenate([p[2] for p in parts])
    u, inv = np.unique(keys, axis=0, return_inverse=True)
    inv = inv.reshape(-1)
    s = np.stack([np.bincount(inv, weights=sums[:, j], minlength=len(u)) for j in range(sums.shape[1])], axis=1)
    c = np.bincount(inv, weights=cnts, minlength=len(u))
    return u, s / c[:, None]


def _chroma(rgb: np.ndarray) -> np.ndarray:
    """(r/(r+g+b), g/(r+g+b), (r+g+b)/765) of rows of RGB 0..255."""
    rgb = np.asarray(rgb, dtype=np.float64)
    tot = rgb.sum(axis=1)
    safe = np.maximum(tot, 1.0)
    return np.stack([rgb[:, 0] / safe, rgb[:, 1] / safe, tot / 765.0], axis=1)


def _colour_spread(colours: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
    """Mean and inverse covariance (floored by COLOUR_VARIANCE_FLOOR) of rows of (r, g, brightness);
    None when they cannot say what the canopy's colour is: fewer than LOCAL_COLOUR_MIN_VOXELS rows, or
    one colour throughout (total variance under the floor: a cloud stored with a constant RGB)."""
    if len(colours) < LOCAL_COLOUR_MIN_VOXELS:
        return None
    cov = np.cov(colours.T)
    if np.trace(cov) < COLOUR_VARIANCE_FLOOR:
        return None
    return colours.mean(axis=0), np.linalg.inv(cov + COLOUR_VARIANCE_FLOOR * np.eye(3))


def _mahalanobis(diff: np.ndarray, inv_cov: np.ndarray) -> np.ndarray:
    """log(1 + Mahalanobis distance) of rows of colour differences (log: heavy tails of bright fruit)."""
    return np.log1p(np.sqrt(np.maximum(np.einsum("ij,jk,ik->i", diff, inv_cov, diff), 0.0)))


def candidates_from_arrays(
    xyz: np.ndarray, rgb: np.ndarray | None, semantic: np.ndarray, instance: np.ndarray, tree: np.ndarray,
    confidence: np.ndarray,
) -> Candidates:  # fmt: skip
    """Features of every apple instance of one cloud held in memory (tests, training)."""
    return _features(_Accumulator.of(xyz, rgb, semantic, instance, tree, confidence))


class _Accumulator:
    """What the features need, gathered chunk by chunk: the apple points, and the canopy, pole and
    ground on coarse grids."""

    def __init__(self) -> None:
        self.apple: dict[str, list[np.ndarray]] = {k: [] for k in ("xyz", "rgb", "inst", "tree", "conf")}
        self.canopy: list = []
        self.pole: list = []
        self.ground: list = []
        self.has_rgb = True

    @classmethod
    def of(cls, xyz, rgb, semantic, instance, tree, confidence) -> _Accumulator:
        acc = cls()
        acc.add(np.asarray(xyz, np.float64), rgb, np.asarray(semantic), np.asarray(instance), np.asarray(tree),
                np.asarray(confidence, np.float64))  # fmt: skip
        return acc

    def add(self, xyz, rgb, sem, inst, tree, conf) -> None:
        ok = np.all(np.isfinite(xyz), axis=1)
        if rgb is None:
            self.has_rgb = False
            rgb = np.full((len(xyz), 3), 128, np.uint8)
        m = ok & (sem == APPLE) & (inst > 0)
        for k, v in (("xyz", xyz), ("rgb", rgb), ("inst", inst), ("tree", tree), ("conf", conf)):
            self.apple[k].append(np.asarray(v)[m])
        c = ok & (sem == CANOPY)
        if c.any():
            self.canopy.append(_voxel_means(xyz[c], np.c_[_chroma(rgb[c]), np.ones(int(c.sum()))], CONTEXT_VOXEL_M))
        p = ok & (sem == POLE)
        if p.any():
            self.pole.append(_voxel_means(xyz[p], np.ones((int(p.sum()), 1)), CONTEXT_VOXEL_M))
        g = ok & (sem == GROUND)
        if g.any():
            cell = np.floor(xyz[g, :2] / GROUND_CELL_M).astype(np.int64)
            u, inv = np.unique(cell, axis=0, return_inverse=True)
            zlow = np.full(len(u), np.inf)
            np.minimum.at(zlow, inv.reshape(-1), xyz[g, 2])
            self.ground.append((u, zlow))


def _features(acc: _Accumulator) -> Candidates:
    from scipy.spatial import cKDTree

    from orchard_yield.geometry.spherefit import fit_sphere_algebraic

    a = {k: (np.concatenate(v) if v else np.zeros((0, 3) if k in ("xyz", "rgb") else 0)) for k, v in acc.apple.items()}
    inst = a["inst"].astype(np.int64)
    if len(inst) == 0:
        return Candidates(np.zeros(0, np.int64), np.zeros((0, len(FEATURES))), np.zeros(0, np.int64),
                          np.zeros(0, np.int64))  # fmt: skip
    order = np.argsort(inst, kind="stable")
    ids, start, counts = np.unique(inst[order], return_index=True, return_counts=True)
    groups = np.split(order, start[1:])
    ckeys, cvals = _merge_voxels(acc.canopy)
    pkeys, _ = _merge_voxels(acc.pole)
    c_xyz = (ckeys + 0.5) * CONTEXT_VOXEL_M
    c_kd = cKDTree(c_xyz) if len(c_xyz) else None
    p_kd = cKDTree((pkeys + 0.5) * CONTEXT_VOXEL_M) if len(pkeys) else None
    gz: dict[tuple[int, int], float] = {}
    for u, z in acc.ground:
        for (i, j), zz in zip(u.tolist(), z.tolist()):
            gz[(i, j)] = min(gz.get((i, j), np.inf), zz)
    g_keys = np.array(list(gz.keys()), dtype=np.float64).reshape(-1, 2)
    g_z = np.array(list(gz.values()), dtype=np.float64)
    g_kd = cKDTree((g_keys + 0.5) * GROUND_CELL_M) if len(g_keys) else None
    z_floor = float(np.percentile(a["xyz"][:, 2], 1)) if g_kd is None else 0.0
    med_n = float(np.median(counts))
    chroma = _chroma(a["rgb"])
    feats = np.zeros((len(ids), len(FEATURES)))
    trees = np.zeros(len(ids), np.int64)
    centres = np.zeros((len(ids), 3))
    colours = np.zeros((len(ids), 3))
    for k, g in enumerate(groups):
        p = a["xyz"][g]
        c = p.mean(axis=0)
        centres[k] = c
        q = p - c
        ev = np.sort(np.linalg.eigvalsh(q.T @ q / max(len(p), 1)))[::-1] if len(p) >= 3 else np.array([1.0, 0, 0])
        ev = np.maximum(ev, 1e-12)
        if len(p) >= 5:
            sc, sr = fit_sphere_algebraic(p)
        else:
            sc, sr = np.full(3, np.nan), float("nan")
        if np.isfinite(sr):
            rms = float(np.sqrt(np.mean((np.linalg.norm(p - sc, axis=1) - sr) ** 2)))
            radius = float(np.clip(sr, 0.0, 0.2))
            rms_rel = float(np.clip(rms / max(sr, 1e-3), 0, 2))
        else:
            radius, rms_rel = 0.2, 2.0
        extent = float(np.ptp(p, axis=0).max()) if len(p) > 1 else 0.0
        t = a["tree"][g]
        t = t[t > 0]
        trees[k] = int(np.bincount(t).argmax()) if len(t) else 0
        feats[k, SHAPE_COLUMNS] = [np.log(len(p)), np.log(len(p) / med_n), radius, rms_rel, ev[2] / ev[0], ev[1] / ev[0],
                        extent / APPLE_DIAMETER_M]  # fmt: skip
        feats[k, COLUMN["confidence"]] = float(a["conf"][g].mean())
        colours[k] = chroma[g].mean(axis=0)
    # colour outlier against the cloud's and the nearby canopy, canopy distance and crowd, pole distance, height
    if c_kd is not None:
        d, _ = c_kd.query(centres)
        feats[:, COLUMN["canopy_distance"]] = np.minimum(d, 2.0)
        near = c_kd.query_ball_point(centres, COLOUR_RADIUS_M)
        cc = cvals[:, :3]
        spread = _colour_spread(cc)
        cloud_out = _mahalanobis(colours - spread[0], spread[1]) if spread else np.full(len(ids), np.nan)
        feats[:, COLUMN["colour_outlier"]] = cloud_out
        for k, nb in enumerate(near):
            feats[k, COLUMN["log_canopy_near"]] = np.log1p(len(nb))
            local = _colour_spread(cc[nb]) if spread else None
            feats[k, COLUMN["colour_outlier_local"]] = (
                _mahalanobis(colours[k : k + 1] - local[0], local[1])[0] if local else cloud_out[k])
    else:  # no canopy to stand out from: no colour evidence
        feats[:, COLUMN["canopy_distance"]] = 2.0
        feats[:, COLOUR_COLUMNS] = np.nan
    feats[:, COLUMN["pole_distance"]] = np.minimum(p_kd.query(centres)[0], 2.0) if p_kd is not None else 2.0
    if g_kd is not None:
        _, j = g_kd.query(centres[:, :2])
        feats[:, COLUMN["height"]] = centres[:, 2] - g_z[j]
    else:
        feats[:, COLUMN["height"]] = centres[:, 2] - z_floor
    return Candidates(ids.astype(np.int64), feats, trees, counts.astype(np.int64), acc.has_rgb)


def candidates_from_labeled(path: str | os.PathLike, chunk_points: int = 2_000_000) -> Candidates:
    """Features of every apple instance of a ``segment/labeled.ply`` (one streamed pass)."""
    from orchard_yield.io import iter_cloud

    acc = _Accumulator()
    for c in iter_cloud(path, chunk_points):
        f = c.fields
        if "semantic" not in f or "instance" not in f:
            raise InputError(f"{path} lacks semantic/instance fields", "rerun `orchard-yield segment`")
        conf = f.get("confidence", np.ones(len(c)))
        acc.add(c.xyz + c.offset, c.rgb, np.asarray(f["semantic"]), np.asarray(f["instance"]),
                np.asarray(f.get("tree", np.zeros(len(c)))), np.asarray(conf, np.float64))  # fmt: skip
    return _features(acc)


def fill_colour(x: np.ndarray, mean: np.ndarray) -> np.ndarray:
    """``x`` (modified) with each NaN colour feature replaced by ``mean``'s value for it."""
    c = x[:, COLOUR_COLUMNS]
    x[:, COLOUR_COLUMNS] = np.where(np.isfinite(c), c, mean[COLOUR_COLUMNS])
    return x


# ============================================================================ the model
TREE_FIELDS = {"feature": np.int64, "threshold": np.float64, "left": np.int64, "right": np.int64,
               "missing_left": bool, "leaf": bool, "value": np.float64}  # node table columns and their types


@dataclass
class TreeEnsemble:
    """Gradient-boosted regression trees on the raw features (a binary classifier's logit), exported
    from scikit-learn's ``HistGradientBoostingClassifier`` and evaluated here: the verifier file stays
    plain JSON read with numpy, and the count stage needs no scikit-learn. Node arrays of all trees
    concatenated; ``roots`` the first node of each tree; a row goes left where its feature is
    <= ``threshold`` (a NaN where ``missing_left``)."""

    baseline: float
    roots: np.ndarray
    feature: np.ndarray
    threshold: np.ndarray
    left: np.ndarray
    right: np.ndarray
    missing_left: np.ndarray
    leaf: np.ndarray
    value: np.ndarray

    def raw(self, x: np.ndarray) -> np.ndarray:
        """The ensemble's logit per row of ``x``: the baseline plus the leaf value each tree sends it to."""
        x = np.asarray(x, np.float64)
        out = np.full(len(x), self.baseline)
        for root in self.roots.tolist():
            node = np.full(len(x), root, np.int64)
            rows = np.arange(len(x))
            while len(rows):
                n = node[rows]
                inner = ~self.leaf[n]
                rows, n = rows[inner], n[inner]
                v = x[rows, self.feature[n]]
                left = np.where(np.isnan(v), self.missing_left[n], v <= self.threshold[n])
                node[rows] = np.where(left, self.left[n], self.right[n])
            out += self.value[node]
        return out

    @classmethod
    def from_sklearn(cls, clf) -> TreeEnsemble:
        """From a fitted binary ``HistGradientBoostingClassifier`` without categorical features."""
        parts, roots, offset = [], [], 0
        for (pred,) in clf._predictors:  # one tree per iteration (binary); scikit-learn's node table
            nd = pred.nodes
            if np.any(nd["is_categorical"]):
                raise ValueError("categorical splits are not exported")
            roots.append(offset)
            parts.append({"feature": nd["feature_idx"], "threshold": nd["num_threshold"], "left": nd["left"] + offset,
                          "right": nd["right"] + offset, "missing_left": nd["missing_go_to_left"],
                          "leaf": nd["is_leaf"], "value": nd["value"]})  # fmt: skip
            offset += len(nd)
        return cls._of(float(np.ravel(clf._baseline_prediction)[0]), roots,
                       {k: np.concatenate([q[k] for q in parts]) for k in TREE_FIELDS})  # fmt: skip

    @classmethod
    def _of(cls, baseline: float, roots, columns: dict) -> TreeEnsemble:
        return cls(float(baseline), np.asarray(roots, np.int64),
                   **{k: np.asarray(columns[k]).astype(t) for k, t in TREE_FIELDS.items()})  # fmt: skip

    def to_dict(self) -> dict[str, Any]:
        return {"baseline": self.baseline, "roots": self.roots.tolist(),
                **{k: getattr(self, k).tolist() for k in TREE_FIELDS}}  # fmt: skip

    @classmethod
    def from_dict(cls, d: dict, n_features: int) -> TreeEnsemble:
        """Checked: equal lengths, features and children in range, finite thresholds and values."""
        a = {k: np.asarray(d[k]) for k in TREE_FIELDS}
        n = len(a["value"])
        if n == 0 or any(v.ndim != 1 or len(v) != n for v in a.values()) or np.ndim(d["roots"]) != 1:
            raise ValueError("trees: node arrays of unequal or zero length, or not flat lists")
        if any(a[k].dtype.kind not in "iub" for k in ("feature", "left", "right", "missing_left", "leaf")):
            raise ValueError("trees: feature, left, right, missing_left and leaf must be integers or booleans")
        t = cls._of(d["baseline"], d["roots"], a)
        inner = ~t.leaf
        if (len(t.roots) == 0 or np.any((t.roots < 0) | (t.roots >= n)) or not np.isfinite(t.baseline)
                or np.any((t.feature[inner] < 0) | (t.feature[inner] >= n_features))
                or np.any(t.left[inner] <= np.arange(n)[inner]) or np.any(t.right[inner] <= np.arange(n)[inner])
                or np.any(t.left[inner] >= n) or np.any(t.right[inner] >= n)
                or not np.all(np.isfinite(t.value)) or np.any(np.isnan(t.threshold[inner]))):  # fmt: skip
            raise ValueError("trees: a node points outside its table, to itself or backwards, or holds no number")
        return t


@dataclass
class Verifier:
    """A classifier's logit with Platt calibration, p = sigmoid(a * logit + c): a standardised logistic
    regression (logit = w . z + b) or, when ``trees`` is set, gradient-boosted trees on the raw features."""

    mean: np.ndarray
    scale: np.ndarray
    coef: np.ndarray
    intercept: float
    platt_a: float = 1.0
    platt_b: float = 0.0
    info: dict | None = None
    file: str = VERIFIER_PATH.name  # the file it was loaded from (named in the count summary)
    prior: float | None = None  # share of real fruit among the candidates p is calibrated for
    tree_prior: float = 0.0  # adapt_to_trees' strength (pseudo-candidates) that the count stage uses; 0 = off
    min_p: float | None = None  # its operating point: the count stage's min_p_fruit (None: DEFAULT_MIN_P)
    trees: TreeEnsemble | None = None  # gradient-boosted trees instead of the regression (coef unused)

    def logit(self, x: np.ndarray) -> np.ndarray:
        # standardised features clipped to +-Z_CLIP: a linear model must not extrapolate without bound
        # from a feature that barely varied in training (e.g. the canopy distance of synthetic fruit)
        x = fill_colour(np.array(x, dtype=np.float64), self.mean)
        if self.trees is not None:  # trees split on raw values and extrapolate flat by themselves
            return self.trees.raw(x)
        z = np.clip((x - self.mean) / self.scale, -Z_CLIP, Z_CLIP)
        return z @ self.coef + self.intercept

    def predict(self, x: np.ndarray, has_rgb: bool = True) -> np.ndarray:
        """Calibrated probability per row of features; without colour (or with a NaN colour feature:
        no canopy colour to compare with) the colour features count as their training mean (no evidence
        either way)."""
        x = np.array(x, dtype=np.float64)
        if not has_rgb:
            x[:, COLOUR_COLUMNS] = self.mean[COLOUR_COLUMNS]
        s = self.platt_a * self.logit(x) + self.platt_b
        return 1.0 / (1.0 + np.exp(-np.clip(s, -50, 50)))

    def to_dict(self) -> dict[str, Any]:
        return {"format": 2, "features": list(FEATURES), "mean": self.mean.tolist(), "scale": self.scale.tolist(),
                "coef": self.coef.tolist(), "intercept": self.intercept, "platt_a": self.platt_a,
                "platt_b": self.platt_b, "prior": self.prior, "tree_prior": self.tree_prior, "min_p": self.min_p,
                "trees": None if self.trees is None else self.trees.to_dict(), "info": self.info or {}}  # fmt: skip

    @classmethod
    def load(cls, path: str | os.PathLike = VERIFIER_PATH) -> Verifier:
        p = Path(path)
        if p.is_dir():
            raise InputError(f"fruit verifier {p} is a folder; expected a .json verifier file")
        if not p.is_file():
            fix = "reinstall orchard-yield or train one" if p == VERIFIER_PATH else "check the --fruit-verifier path"
            raise InputError(f"fruit verifier {p} is missing", fix)
        try:
            d = json.loads(p.read_text())
            if list(d["features"]) != list(FEATURES):
                raise InputError(f"fruit verifier {p} was trained on other features", "retrain it")
            arrays = [np.asarray(d[k], dtype=np.float64) for k in ("mean", "scale", "coef")]
            if any(a.shape != (len(FEATURES),) or not np.all(np.isfinite(a)) for a in arrays):
                raise ValueError(f"mean, scale and coef must be {len(FEATURES)} finite numbers each")
            prior = d.get("prior")
            tree_prior = float(d.get("tree_prior") or 0.0)  # absent or null: off
            if prior is not None and not 0.0 < float(prior) < 1.0:
                raise ValueError(f"prior must lie strictly between 0 and 1 (got {prior})")
            if not (np.isfinite(tree_prior) and tree_prior >= 0):
                raise ValueError(f"tree_prior must be a pseudo-count >= 0 (got {tree_prior})")
            min_p = d.get("min_p")
            if min_p is not None and not (np.isfinite(float(min_p)) and 0.0 <= float(min_p) <= 1.0):
                raise ValueError(f"min_p must lie between 0 and 1 (got {min_p})")
            if tree_prior > 0 and prior is None:
                raise ValueError("tree_prior needs the prior the verifier was calibrated for: add \"prior\" or set tree_prior 0")
            trees = TreeEnsemble.from_dict(d["trees"], len(FEATURES)) if d.get("trees") is not None else None
            if trees is None and ((d.get("info") or {}).get("train") or {}).get("kind") == "trees":
                raise ValueError("trained as trees, but its trees are missing")
            return cls(*arrays, float(d["intercept"]), float(d["platt_a"]), float(d["platt_b"]), d.get("info"), p.name,
                       None if prior is None else float(prior), tree_prior,
                       None if min_p is None else float(min_p), trees)  # fmt: skip
        except (ValueError, KeyError, TypeError, IndexError) as e:
            raise InputError(f"fruit verifier {p} is not a valid verifier file ({e})") from None


# ============================================================================ the tree's own prior
BISECTIONS = 60  # halvings of [0, 1]: every share to 1e-18


def _posterior(share: np.ndarray, ratio: np.ndarray) -> np.ndarray:
    """P(real) of a candidate with likelihood ratio ``ratio`` on a tree whose share of real fruit is ``share``."""
    return share * ratio / (share * ratio + 1 - share)


def _shares(ratio: np.ndarray, g: np.ndarray, w: np.ndarray, n_groups: int, anchor: np.ndarray,
            strength: float) -> np.ndarray:  # fmt: skip
    """Per group k, the share pi solving the EM fixed point pi = (sum of w * posterior(pi) over k +
    strength * anchor[k]) / (sum of w over k + strength), by bisection on [0, 1]: the fixed point is
    unique (pi minus the right side is -strength * anchor / (n + strength) at 0, >= 0 at 1 and crosses
    once), and bisection reaches it however weak the evidence, where plain EM iterations crawl."""
    n = np.bincount(g, weights=w, minlength=n_groups)
    lo, hi = np.zeros(n_groups), np.ones(n_groups)
    for _ in range(BISECTIONS):
        mid = 0.5 * (lo + hi)
        post = _posterior(mid[g], ratio)
        f = mid * (n + strength) - np.bincount(g, weights=post * w, minlength=n_groups) - strength * anchor
        below = f < 0
        lo = np.where(below, mid, lo)
        hi = np.where(below, hi, mid)
    return 0.5 * (lo + hi)


def adapt_to_trees(p: np.ndarray, tree: np.ndarray, prior: float, strength: float,
                   used: np.ndarray | None = None) -> tuple[np.ndarray, float, dict[int, float]]:  # fmt: skip
    """``p`` (calibrated for a share ``prior`` of real candidates) re-weighted to each tree's own share,
    estimated as an EM fixed point (module docstring): returns (adapted p, the cloud's share, {tree: its share}).

    ``tree`` per candidate, 0 = on no tree (those take the cloud's share); ``strength`` the
    pseudo-candidates that pull the cloud's share to ``prior`` and a tree's to the cloud's (0 = no
    adaptation: p unchanged); ``used`` (bool) the candidates the shares are estimated from (default all;
    the count stage leaves out those too small to count). A p that is not a number is left as it is and
    not used. Written here: the fixed point is a few lines of numpy, and no kept library offers
    prior-shift adaptation of a fixed classifier."""
    p = np.asarray(p, np.float64)
    tree = np.asarray(tree, np.int64)
    if strength <= 0 or len(p) == 0:
        return p.copy(), float("nan"), {}
    if not 0.0 < prior < 1.0:
        raise ValueError(f"prior must lie strictly between 0 and 1 (got {prior})")
    ok = np.isfinite(p)
    w = (np.ones(len(p)) if used is None else np.asarray(used, np.float64)) * ok
    q = np.clip(np.where(ok, p, 0.5), 1e-9, 1 - 1e-9)
    ratio = q / (1 - q) * (1 - prior) / prior  # P(features | real) / P(features | false): free of the prior
    share_c = float(_shares(ratio, np.zeros(len(p), np.int64), w, 1, np.array([prior]), strength)[0])
    ids, g = np.unique(tree, return_inverse=True)
    g = g.reshape(-1)
    share = _shares(ratio, g, w, len(ids), np.full(len(ids), share_c), strength)
    share[ids == 0] = share_c
    out = np.where(ok, _posterior(share[g], ratio), p)
    return out, share_c, dict(zip(ids.tolist(), share.tolist()))


def tree_prior_strength(ver: Verifier, tree_prior: float | None) -> float:
    """The count stage's strength: ``tree_prior`` when given, else the verifier file's; one line when
    the verifier cannot adapt (it records no calibration prior)."""
    strength = ver.tree_prior if tree_prior is None else float(tree_prior)
    if strength > 0 and ver.prior is None:
        cal = (ver.info or {}).get("calibration", {})
        known = cal.get("precision_before") if cal.get("split") == "val" else None
        fix = (f'add "prior": {known} to the file (its val candidates\' share of real fruit) or count with --tree-prior 0'
               if known is not None else "count with --tree-prior 0, or retrain the verifier (it records the prior)")
        raise InputError(f"fruit verifier {ver.file} records no calibration prior, so it cannot adapt to trees", fix)
    return strength


def operating_min_p(ver: Verifier, min_p_fruit: float | None) -> float:
    """The count stage's min_p_fruit: the option when given, else the verifier file's operating point
    (chosen when it was trained), else DEFAULT_MIN_P (files that record none)."""
    if min_p_fruit is not None:
        return float(min_p_fruit)
    return DEFAULT_MIN_P if ver.min_p is None else float(ver.min_p)


# ============================================================================ count stage hook
@dataclass
class Verification:
    """p_fruit per candidate instance (adapted to its tree when ``tree_prior`` > 0) and which were rejected."""

    ids: np.ndarray
    p: np.ndarray
    tree: np.ndarray
    rejected: np.ndarray  # bool per candidate
    min_p: float
    file: str = VERIFIER_PATH.name
    tree_prior: float = 0.0
    cloud_share: float = float("nan")  # the cloud's estimated share of real candidates (tree_prior > 0)
    tree_share: dict | None = None  # {segment tree id: its share}

    def annotate(self, per_tree, fruits, summary: dict) -> None:
        """Add ``p_fruit`` to the fruits table, ``n_fruits_expected`` (sum of p over the tree's counted
        and rejected candidates) and ``fruit_share`` (the tree's estimated share of real candidates; NaN
        when not adapted) to the per-tree table, and the totals to the summary (in place)."""
        p_of = dict(zip(self.ids.tolist(), self.p.tolist()))
        fruits["p_fruit"] = np.array([p_of.get(int(i), np.nan) for i in fruits["fruit_id"]], dtype=np.float64)
        exp = fruits.groupby("tree_id")["p_fruit"].sum().to_dict()
        for t, p in zip(self.tree[self.rejected].tolist(), self.p[self.rejected].tolist()):
            exp[t] = exp.get(t, 0.0) + p
        if per_tree is not None:
            per_tree["n_fruits_expected"] = [float(exp.get(int(t), 0.0)) for t in per_tree["tree_id"]]
            shares = self.tree_share or {}
            per_tree["fruit_share"] = [float(shares.get(int(t), self.cloud_share)) for t in per_tree["tree_id"]]
        summary["fruits_expected"] = round(float(fruits["p_fruit"].sum() + self.p[self.rejected].sum()), 3)
        summary["fruits_rejected"] = int(self.rejected.sum())
        summary["fruit_verifier"] = {"min_p_fruit": self.min_p, "file": self.file, "tree_prior": self.tree_prior}
        if self.tree_prior > 0:
            summary["fruit_verifier"]["cloud_fruit_share"] = round(self.cloud_share, 4) if np.isfinite(self.cloud_share) else None


def verify_labeled(path: str | os.PathLike, pts, min_p: float | None = None, chunk_points: int = 2_000_000,
                   verifier: Verifier | None = None, tree_prior: float | None = None,
                   min_points: int = 0) -> Verification:  # fmt: skip
    """p_fruit of every apple instance of the labeled cloud at ``path``, adapted to each tree's share
    of real candidates (:func:`adapt_to_trees`, strength ``tree_prior``, None = the verifier file's,
    estimated from the candidates of at least ``min_points`` points); the instances below ``min_p`` are
    taken out of ``pts`` (the count stage's points: their instance id set to 0, so they are not counted);
    ``min_p`` None: the verifier file's operating point (:func:`operating_min_p`)."""
    cand = candidates_from_labeled(path, chunk_points)
    ver = verifier or Verifier.load()
    min_p = operating_min_p(ver, min_p)
    p = ver.predict(cand.features, cand.has_rgb) if len(cand.ids) else np.zeros(0)
    strength = tree_prior_strength(ver, tree_prior)
    cloud_share, shares = float("nan"), None
    if strength > 0:
        p, cloud_share, shares = adapt_to_trees(p, cand.tree, ver.prior, strength, cand.points >= min_points)
    rejected = p < min_p
    if rejected.any():
        drop = np.isin(pts.instance, cand.ids[rejected]) & (pts.semantic == APPLE)
        pts.instance[drop] = 0
    return Verification(cand.ids, p, cand.tree, rejected, min_p, ver.file, strength, cloud_share, shares)
