"""HAPT3D evaluation metrics: mIoU, panoptic quality (PQ) over the five classes, tree PQ (PQ_T), mPQ.

Counts are accumulated over every tile of a split and turned into scores once at the end:

- **mIoU** over classes 1..5 from one confusion matrix; points whose ground truth is void are ignored
  and a class that is absent everywhere (neither in the ground truth nor predicted) scores 0.
- **PQ** over the same five classes. Apple and trunk are *things* (one segment per instance id);
  ground, canopy and pole are *stuff* (one segment per class per tile). A predicted and a ground-truth
  segment of the same class match when IoU > 0.5, where the predicted segment's points on void are
  left out of the union. An unmatched predicted segment with more than half of its points on void is
  not a false positive. ``PQ_c = sum(IoU of matches) / (TP + FP/2 + FN/2)``; PQ is the mean over the
  five classes (a class with no segments anywhere scores 0, like mIoU).
- **PQ_T**: single-class PQ of the "tree" class (the paper's definition): ground-truth segments are
  the tree ids (``instance_h``) of apple and trunk points, predicted segments the predicted tree ids.
  The released HAPT3D code instead averages this with a background stuff class (every non-tree
  point); that number is reported separately as ``pq_tree_released_code``.
- **mPQ** = (PQ + PQ_T) / 2. Over several sensors the paper's "Average" is the mean mIoU over sensors
  and the mean of the 2 x n_sensors PQ and PQ_T numbers (:func:`sensor_average`).

Void for PQ: points whose ground-truth class is void, and thing points whose ground truth has no
instance id (for PQ) or no tree id (for PQ_T) -- they are unlabelled at that level, so they are
neither counted against nor for a prediction. Scores are fractions in [0, 1]; tables show percent.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np

from orchard_yield.errors import InputError
from orchard_yield.labels import APPLE as APPLE_CLASS
from orchard_yield.labels import CLASS_NAMES, NUM_CLASSES, STUFF_CLASSES, THING_CLASSES, VOID

EVAL_CLASSES = (1, 2, 3, 4, 5)
MATCH_IOU = 0.5


@dataclass
class SegmentCounts:
    """Panoptic counts of one class: true/false positives, false negatives, summed IoU of matches."""

    tp: int = 0
    fp: int = 0
    fn: int = 0
    iou_sum: float = 0.0

    def add(self, other: SegmentCounts) -> None:
        self.tp += other.tp
        self.fp += other.fp
        self.fn += other.fn
        self.iou_sum += other.iou_sum

    @property
    def pq(self) -> float:
        den = self.tp + 0.5 * self.fp + 0.5 * self.fn
        return float(self.iou_sum / den) if den > 0 else 0.0

    @property
    def sq(self) -> float:
        return float(self.iou_sum / self.tp) if self.tp > 0 else 0.0

    @property
    def rq(self) -> float:
        den = self.tp + 0.5 * self.fp + 0.5 * self.fn
        return float(self.tp / den) if den > 0 else 0.0


def match_segments(gt_seg: np.ndarray, pred_seg: np.ndarray, void: np.ndarray) -> SegmentCounts:
    """Panoptic counts of one class in one tile.

    ``gt_seg``/``pred_seg``: per-point segment ids, negative where the point is in no segment of this
    class. ``void``: points to leave out of every union (ground truth void/unlabelled); ground-truth
    segments must not contain void points. Segments are matched when IoU > 0.5, which makes the
    matching unique (two segments cannot both overlap a third by more than half)."""
    gt_seg = np.asarray(gt_seg, dtype=np.int64)
    pred_seg = np.asarray(pred_seg, dtype=np.int64)
    void = np.asarray(void, dtype=bool)
    if not (gt_seg.shape == pred_seg.shape == void.shape):
        raise InputError(f"segment arrays differ in shape: {gt_seg.shape}, {pred_seg.shape}, {void.shape}")
    in_gt = gt_seg >= 0
    in_pred = pred_seg >= 0
    if np.any(in_gt & void):
        raise InputError("a ground-truth segment contains void points")
    gt_ids, gt_inv = np.unique(gt_seg[in_gt], return_inverse=True)
    pred_ids, pred_inv = np.unique(pred_seg[in_pred], return_inverse=True)
    n_gt, n_pred = len(gt_ids), len(pred_ids)
    if n_gt == 0 and n_pred == 0:
        return SegmentCounts()
    gt_area = np.bincount(gt_inv, minlength=n_gt)
    pred_area = np.bincount(pred_inv, minlength=n_pred)
    pred_dense = np.full(len(pred_seg), -1, dtype=np.int64)
    pred_dense[in_pred] = pred_inv
    pred_void = np.bincount(pred_dense[in_pred & void], minlength=n_pred)
    gt_dense = np.full(len(gt_seg), -1, dtype=np.int64)
    gt_dense[in_gt] = gt_inv
    both = in_gt & in_pred
    pair, inter = np.unique(gt_dense[both] * max(n_pred, 1) + pred_dense[both], return_counts=True)
    g, p = pair // max(n_pred, 1), pair % max(n_pred, 1)
    union = gt_area[g] + pred_area[p] - inter - pred_void[p]
    iou = inter / union
    hit = iou > MATCH_IOU
    gt_matched = np.zeros(n_gt, dtype=bool)
    pred_matched = np.zeros(n_pred, dtype=bool)
    gt_matched[g[hit]] = True
    pred_matched[p[hit]] = True
    mostly_void = pred_void > 0.5 * pred_area
    return SegmentCounts(
        tp=int(hit.sum()),
        fp=int(np.sum(~pred_matched & ~mostly_void)),
        fn=int(np.sum(~gt_matched)),
        iou_sum=float(iou[hit].sum()),
    )


def _check_labels(name: str, arr: np.ndarray, n: int) -> np.ndarray:
    arr = np.asarray(arr)
    if arr.shape != (n,):
        raise InputError(f"'{name}' has shape {arr.shape}, expected ({n},)")
    if arr.size and not np.issubdtype(arr.dtype, np.integer):
        if not np.all(arr == np.rint(arr)):
            raise InputError(f"'{name}' holds non-integer labels")
    return arr.astype(np.int64)


@dataclass
class SplitMetrics:
    """Scores of one split (or one sensor of a split), fractions in [0, 1]."""

    miou: float
    iou: dict[str, float]
    pq: float
    pq_class: dict[str, float]
    sq_class: dict[str, float]
    rq_class: dict[str, float]
    pq_tree: float
    pq_tree_released_code: float
    mpq: float
    counts: dict[str, dict[str, float]] = field(default_factory=dict)
    n_tiles: int = 0
    n_points: int = 0

    def to_dict(self) -> dict:
        return asdict(self)


class PanopticEvaluator:
    """Accumulates semantic, panoptic and tree-panoptic counts over the tiles of a split.

    Call :meth:`add` once per tile with ground truth and prediction, then :meth:`result`."""

    def __init__(self) -> None:
        self.confusion = np.zeros((NUM_CLASSES, NUM_CLASSES), dtype=np.int64)  # rows GT, cols prediction
        self.classes = {c: SegmentCounts() for c in EVAL_CLASSES}
        self.tree = SegmentCounts()
        self.tree_background = SegmentCounts()
        self.n_tiles = 0
        self.n_points = 0

    def add(
        self,
        gt_semantic: np.ndarray,
        gt_instance: np.ndarray,
        gt_tree: np.ndarray,
        pred_semantic: np.ndarray,
        pred_instance: np.ndarray,
        pred_tree: np.ndarray,
    ) -> None:
        """Add one tile. Semantic ids are training ids 0..5 (0 void); instance and tree ids > 0 name a
        segment, 0 means none (ground-truth ids on non-thing points are ignored)."""
        n = len(np.asarray(gt_semantic))
        gs = _check_labels("gt_semantic", gt_semantic, n)
        gi = _check_labels("gt_instance", gt_instance, n)
        gtr = _check_labels("gt_tree", gt_tree, n)
        ps = _check_labels("pred_semantic", pred_semantic, n)
        pi = _check_labels("pred_instance", pred_instance, n)
        ptr = _check_labels("pred_tree", pred_tree, n)
        for name, arr in (("gt_semantic", gs), ("pred_semantic", ps)):
            if arr.size and (arr.min() < 0 or arr.max() >= NUM_CLASSES):
                raise InputError(f"'{name}' holds ids outside 0..{NUM_CLASSES - 1}")

        self.confusion += np.bincount(gs * NUM_CLASSES + ps, minlength=NUM_CLASSES**2).reshape(
            NUM_CLASSES, NUM_CLASSES
        )

        gt_void = gs == VOID
        gt_thing = np.isin(gs, THING_CLASSES)
        void_inst = gt_void | (gt_thing & (gi <= 0))
        for c in EVAL_CLASSES:
            if c in STUFF_CLASSES:
                gseg = np.where(gs == c, 0, -1)
                pseg = np.where(ps == c, 0, -1)
            else:
                gseg = np.where((gs == c) & (gi > 0), gi, -1)
                pseg = np.where((ps == c) & (pi > 0), pi, -1)
            self.classes[c].add(match_segments(gseg, pseg, void_inst))

        void_tree = gt_void | (gt_thing & (gtr <= 0))
        gseg = np.where(gt_thing & (gtr > 0), gtr, -1)
        pseg = np.where(ptr > 0, ptr, -1)
        self.tree.add(match_segments(gseg, pseg, void_tree))
        # Released-code variant: everything that is not tree is one background stuff segment per tile.
        gbg = np.where(~gt_void & ~gt_thing, 0, -1)
        pbg = np.where(ptr <= 0, 0, -1)
        self.tree_background.add(match_segments(gbg, pbg, void_tree))

        self.n_tiles += 1
        self.n_points += n

    def merge(self, other: PanopticEvaluator) -> None:
        """Add another evaluator's counts (e.g. from a parallel worker)."""
        self.confusion += other.confusion
        for c in EVAL_CLASSES:
            self.classes[c].add(other.classes[c])
        self.tree.add(other.tree)
        self.tree_background.add(other.tree_background)
        self.n_tiles += other.n_tiles
        self.n_points += other.n_points

    def iou_per_class(self) -> dict[int, float]:
        cm = self.confusion
        out = {}
        for c in EVAL_CLASSES:
            tp = cm[c, c]
            fn = cm[c, :].sum() - tp  # includes GT c predicted void
            fp = cm[1:, c].sum() - tp  # GT void rows ignored
            den = tp + fp + fn
            out[c] = float(tp / den) if den > 0 else 0.0
        return out

    def result(self) -> SplitMetrics:
        iou = self.iou_per_class()
        miou = float(np.mean([iou[c] for c in EVAL_CLASSES]))
        pq = float(np.mean([self.classes[c].pq for c in EVAL_CLASSES]))
        pq_tree = self.tree.pq
        counts = {CLASS_NAMES[c]: asdict(self.classes[c]) for c in EVAL_CLASSES}
        counts["tree"] = asdict(self.tree)
        counts["tree_background"] = asdict(self.tree_background)
        return SplitMetrics(
            miou=miou,
            iou={CLASS_NAMES[c]: iou[c] for c in EVAL_CLASSES},
            pq=pq,
            pq_class={CLASS_NAMES[c]: self.classes[c].pq for c in EVAL_CLASSES},
            sq_class={CLASS_NAMES[c]: self.classes[c].sq for c in EVAL_CLASSES},
            rq_class={CLASS_NAMES[c]: self.classes[c].rq for c in EVAL_CLASSES},
            pq_tree=pq_tree,
            pq_tree_released_code=0.5 * (pq_tree + self.tree_background.pq),
            mpq=0.5 * (pq + pq_tree),
            counts=counts,
            n_tiles=self.n_tiles,
            n_points=self.n_points,
        )


def sensor_average(per_sensor: dict[str, SplitMetrics]) -> dict[str, float]:
    """The paper's "Average" columns: mean mIoU over sensors, and mPQ as the mean of all the sensors'
    PQ and PQ_T numbers (Table III: 8 numbers for 4 sensors)."""
    if not per_sensor:
        raise InputError("no sensor results to average")
    m = list(per_sensor.values())
    return {
        "miou": float(np.mean([r.miou for r in m])),
        "mpq": float(np.mean([v for r in m for v in (r.pq, r.pq_tree)])),
    }


# ============================================================================ counting metrics
# Per-tree and per-fruit scores of what the count stage delivers (``evaluate --through-stages``).
# Pure functions of arrays: the staged runner in :mod:`orchard_yield.training.evaluate` feeds them.

FEW_POINTS = 20  # a missed true fruit with fewer points than this is "missed, few points"
OVERLAP_SHARE = 0.2  # a prediction "covers" a true fruit holding >= this share of the true fruit's points


def tree_spacing(xy: np.ndarray) -> float:
    """In-row tree spacing estimated from true trunk positions: the median nearest-neighbour distance
    (NaN with fewer than two trunks)."""
    xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
    if len(xy) < 2:
        return float("nan")
    from scipy.spatial import cKDTree

    d, _ = cKDTree(xy).query(xy, k=2)
    return float(np.median(d[:, 1]))


def match_by_distance(pred: np.ndarray, true: np.ndarray, max_dist: float | np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """One-to-one matching of predicted to true positions minimising the summed distance (Hungarian,
    scipy's ``linear_sum_assignment``), a pair allowed only within ``max_dist`` (a scalar, or one
    value per true position). Returns (pred index, true index) arrays of the matched pairs."""
    from scipy.optimize import linear_sum_assignment
    from scipy.spatial.distance import cdist

    pred = np.asarray(pred, dtype=np.float64)
    true = np.asarray(true, dtype=np.float64)
    if len(pred) == 0 or len(true) == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    d = cdist(pred.reshape(len(pred), -1), true.reshape(len(true), -1))
    lim = np.broadcast_to(np.asarray(max_dist, dtype=np.float64), (len(true),))[None, :]
    ok = d <= lim
    big = 1e6 * (1.0 + float(np.nanmax(np.where(ok, d, 0.0))))  # forbidden pairs cost more than any allowed set
    i, j = linear_sum_assignment(np.where(ok, d, big))
    keep = ok[i, j]
    return i[keep].astype(np.int64), j[keep].astype(np.int64)


@dataclass
class TreeCounts:
    """Tree detection and per-tree count errors, accumulated over clouds."""

    tp: int = 0
    fp: int = 0
    fn: int = 0
    abs_err: list[float] = field(default_factory=list)  # |predicted - observable| per matched tree
    rel_err: list[float] = field(default_factory=list)  # ... / observable, trees with observable > 0
    pred_total: int = 0
    true_total: int = 0
    rel_err_expected: list[float] = field(default_factory=list)  # the same with the expected counts (sum p)
    expected_total: float = float("nan")

    def add(self, other: TreeCounts) -> None:
        self.tp += other.tp
        self.fp += other.fp
        self.fn += other.fn
        self.abs_err += other.abs_err
        self.rel_err += other.rel_err
        self.pred_total += other.pred_total
        self.true_total += other.true_total
        self.rel_err_expected += other.rel_err_expected
        self.expected_total = float(np.nansum([self.expected_total, other.expected_total])) if not (
            np.isnan(self.expected_total) and np.isnan(other.expected_total)) else float("nan")  # fmt: skip

    def result(self) -> dict[str, float]:
        nan = float("nan")
        return {
            "trees_true": self.tp + self.fn, "trees_predicted": self.tp + self.fp, "trees_matched": self.tp,
            "tree_precision": self.tp / (self.tp + self.fp) if self.tp + self.fp else nan,
            "tree_recall": self.tp / (self.tp + self.fn) if self.tp + self.fn else nan,
            "per_tree_mae": float(np.mean(self.abs_err)) if self.abs_err else nan,
            "per_tree_mape": float(np.mean(self.rel_err)) if self.rel_err else nan,
            "fruits_predicted": self.pred_total, "fruits_observable": self.true_total,
            "block_total_error": (self.pred_total - self.true_total) / self.true_total if self.true_total else nan,
            "per_tree_mape_expected": float(np.mean(self.rel_err_expected)) if self.rel_err_expected else nan,
            "fruits_expected": self.expected_total,
            "block_total_error_expected": (self.expected_total - self.true_total) / self.true_total
            if self.true_total else nan,
        }  # fmt: skip


def score_trees(
    pred_xy: np.ndarray, pred_counts: np.ndarray, true_xy: np.ndarray, true_counts: np.ndarray,
    spacing: float | None = None, pred_expected: np.ndarray | None = None,
) -> TreeCounts:  # fmt: skip
    """Tree detection (a predicted tree matches a true trunk base within half the tree spacing,
    one-to-one) and the count errors over matched trees. ``pred_counts``: fruits counted per predicted
    tree; ``true_counts``: observable fruits per true tree. The block total sums every predicted fruit
    given here (pass the orphans' count as a tree at NaN position to include them); ``pred_expected``
    (optional): expected counts (sum of p_fruit) per predicted tree, scored the same way."""
    pred_xy = np.asarray(pred_xy, dtype=np.float64).reshape(-1, 2)
    true_xy = np.asarray(true_xy, dtype=np.float64).reshape(-1, 2)
    pc = np.asarray(pred_counts, dtype=np.float64)
    tc = np.asarray(true_counts, dtype=np.float64)
    if spacing is None:
        spacing = tree_spacing(true_xy)
    if not np.isfinite(spacing):
        spacing = 2.0  # one true tree: no spacing to measure; 1 m either side
    finite = np.all(np.isfinite(pred_xy), axis=1)
    fi = np.flatnonzero(finite)
    i, j = match_by_distance(pred_xy[fi], true_xy, spacing / 2)
    i = fi[i]
    out = TreeCounts(tp=len(i), fp=int(finite.sum()) - len(i), fn=len(true_xy) - len(j),
                     pred_total=int(round(pc.sum())), true_total=int(round(tc.sum())))  # fmt: skip
    out.abs_err = [float(abs(pc[a] - tc[b])) for a, b in zip(i, j)]
    out.rel_err = [float(abs(pc[a] - tc[b]) / tc[b]) for a, b in zip(i, j) if tc[b] > 0]
    if pred_expected is not None:  # expected counts (sum of p_fruit) per predicted tree, same order
        pe = np.asarray(pred_expected, dtype=np.float64)
        out.rel_err_expected = [float(abs(pe[a] - tc[b]) / tc[b]) for a, b in zip(i, j) if tc[b] > 0]
        out.expected_total = float(np.nansum(pe))
    return out


@dataclass
class FruitCounts:
    """Per-fruit detection counts, accumulated over clouds: matches at IoU > 0.5 and by centre
    distance, with the false and missed fruits by cause."""

    n_pred: int = 0
    n_true: int = 0
    tp_iou: int = 0
    tp_centre: int = 0
    false_by_cause: dict[str, int] = field(default_factory=dict)
    missed_by_cause: dict[str, int] = field(default_factory=dict)
    missed_few_points: int = 0
    ignored_pred: int = 0  # predictions matching a true fruit too small to be observable

    def add(self, other: FruitCounts) -> None:
        self.n_pred += other.n_pred
        self.n_true += other.n_true
        self.tp_iou += other.tp_iou
        self.tp_centre += other.tp_centre
        for mine, theirs in ((self.false_by_cause, other.false_by_cause), (self.missed_by_cause, other.missed_by_cause)):
            for k, v in theirs.items():
                mine[k] = mine.get(k, 0) + v
        self.missed_few_points += other.missed_few_points
        self.ignored_pred += other.ignored_pred

    def result(self) -> dict[str, Any]:
        def prf(tp: int) -> tuple[float, float, float]:
            p = tp / self.n_pred if self.n_pred else float("nan")
            r = tp / self.n_true if self.n_true else float("nan")
            f = 2 * tp / (self.n_pred + self.n_true) if self.n_pred + self.n_true else float("nan")
            return p, r, f

        p, r, f = prf(self.tp_iou)
        pc, rc, fc = prf(self.tp_centre)
        return {
            "fruits_predicted": self.n_pred, "fruits_true": self.n_true,
            "precision": p, "recall": r, "f1": f, "tp": self.tp_iou,
            "false": self.n_pred - self.tp_iou, "missed": self.n_true - self.tp_iou,
            "precision_centre": pc, "recall_centre": rc, "f1_centre": fc, "tp_centre": self.tp_centre,
            "false_by_cause": dict(sorted(self.false_by_cause.items())),
            "missed_by_cause": dict(sorted(self.missed_by_cause.items())),
            "missed_few_points": self.missed_few_points, "ignored_predictions": self.ignored_pred,
        }  # fmt: skip


def _dense(ids: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(unique positive ids, per-element index into them or -1)."""
    ids = np.asarray(ids, dtype=np.int64)
    m = ids > 0
    u, inv = np.unique(ids[m], return_inverse=True)
    out = np.full(len(ids), -1, np.int64)
    out[m] = inv
    return u, out


def score_fruits(
    true_fruit: np.ndarray, true_semantic: np.ndarray, pred_fruit: np.ndarray, pred_semantic: np.ndarray | None = None,
    true_centres: np.ndarray | None = None, true_radii: np.ndarray | None = None,
    pred_centres: np.ndarray | None = None, min_points: int = 5, few_points: int = FEW_POINTS,
    candidate_fruit: np.ndarray | None = None,
) -> FruitCounts:  # fmt: skip
    """Per-fruit detection in one cloud.

    Per point: ``true_fruit`` the true apple instance id (> 0 on apple points only), ``true_semantic``
    the true class, ``pred_fruit`` the id of the counted fruit the point belongs to (0 none),
    ``pred_semantic`` the predicted class (to tell why a fruit was missed). True fruits with at least
    ``min_points`` points are the targets (observable); a prediction matching a smaller one at IoU > 0.5
    is neither right nor wrong (``ignored_pred``). IoU is of point sets.

    Centre matching (optional): ``true_centres``/``true_radii`` per observable-or-not true fruit in the
    order of ``np.unique`` of its positive ids, ``pred_centres`` per prediction in the order of
    ``np.unique`` of ``pred_fruit``'s positive ids; one-to-one within one true radius.

    Causes. False (unmatched predictions): ``merged`` covers >= 2 true fruits (each >= 20 % of its
    points), ``split`` a fragment of a true fruit that >= 2 predictions cover, ``canopy``/``trunk``/
    ``ground``/``pole``/``void`` most of its points are that true class, else ``partial``. Missed
    (unmatched observable true fruits): ``merged`` (inside a merged prediction), ``split``, ``not_apple``
    (most of its points predicted another class, when ``pred_semantic`` is given), ``not_counted`` (an
    apple instance of ``candidate_fruit`` -- every instance before the count stage's checks -- covers it
    but was not counted: rejected by the verifier or too small), ``no_instance`` (no counted fruit
    covers it), else ``partial``; ``missed_few_points`` counts the missed ones with fewer
    than ``few_points`` points."""
    tf = np.asarray(true_fruit, dtype=np.int64)
    ts = np.asarray(true_semantic, dtype=np.int64)
    pf = np.asarray(pred_fruit, dtype=np.int64)
    n = len(tf)
    if ts.shape != (n,) or pf.shape != (n,) or (pred_semantic is not None and np.shape(pred_semantic) != (n,)):
        raise InputError("fruit label arrays differ in length")
    o = _fruit_overlaps(tf, pf, min_points)
    out = FruitCounts(n_pred=int(o.npred - o.p_ignored.sum()), n_true=int(o.observable.sum()),
                      tp_iou=int(o.t_hit.sum()), ignored_pred=int(o.p_ignored.sum()))  # fmt: skip
    _false_causes(o, ts, out)
    _missed_causes(o, pred_semantic, candidate_fruit, few_points, out)
    if true_centres is not None and pred_centres is not None:
        tc = np.asarray(true_centres, dtype=np.float64).reshape(-1, 3)
        pcen = np.asarray(pred_centres, dtype=np.float64).reshape(-1, 3)
        if len(tc) != o.nt or len(pcen) != o.npred:
            raise InputError(f"centre arrays have {len(tc)} / {len(pcen)} rows for {o.nt} true / {o.npred} "
                             "predicted fruits")  # fmt: skip
        rad = np.asarray(true_radii, dtype=np.float64).reshape(-1)
        keep_p = np.flatnonzero(~o.p_ignored)
        obs = np.flatnonzero(o.observable)
        i, _ = match_by_distance(pcen[keep_p], tc[obs], rad[obs])
        out.tp_centre = len(i)
    return out


@dataclass
class _Overlaps:
    """True × predicted fruit overlaps of one cloud (dense indices; ``g``/``p``/``inter`` per touching pair)."""

    t_inv: np.ndarray
    p_inv: np.ndarray
    nt: int
    npred: int
    t_area: np.ndarray
    p_area: np.ndarray
    g: np.ndarray
    p: np.ndarray
    inter: np.ndarray
    observable: np.ndarray
    t_hit: np.ndarray
    p_hit: np.ndarray
    p_ignored: np.ndarray
    cover: np.ndarray  # pair covers >= OVERLAP_SHARE of its true fruit
    n_true_covered: np.ndarray  # true fruits each prediction covers
    n_pred_covering: np.ndarray  # predictions covering each true fruit


def _fruit_overlaps(tf: np.ndarray, pf: np.ndarray, min_points: int) -> _Overlaps:
    t_ids, t_inv = _dense(tf)
    p_ids, p_inv = _dense(pf)
    nt, npred = len(t_ids), len(p_ids)
    t_area = np.bincount(t_inv[t_inv >= 0], minlength=nt)
    p_area = np.bincount(p_inv[p_inv >= 0], minlength=npred)
    both = (t_inv >= 0) & (p_inv >= 0)
    key, inter = np.unique(t_inv[both] * max(npred, 1) + p_inv[both], return_counts=True)
    g, p = key // max(npred, 1), key % max(npred, 1)
    iou = inter / (t_area[g] + p_area[p] - inter)
    hit = iou > MATCH_IOU  # unique on both sides (IoU > 0.5)
    observable = t_area >= min_points
    t_hit = np.zeros(nt, bool)
    p_hit = np.zeros(npred, bool)
    p_ignored = np.zeros(npred, bool)
    for a, b in zip(g[hit], p[hit]):
        if observable[a]:
            t_hit[a] = p_hit[b] = True
        else:
            p_ignored[b] = True
    cover = inter >= OVERLAP_SHARE * t_area[g]
    return _Overlaps(t_inv, p_inv, nt, npred, t_area, p_area, g, p, inter, observable, t_hit, p_hit, p_ignored,
                     cover, np.bincount(p[cover], minlength=npred), np.bincount(g[cover], minlength=nt))  # fmt: skip


def _false_causes(o: _Overlaps, ts: np.ndarray, out: FruitCounts) -> None:
    """Why each unmatched prediction is false: merged, split, the true class it mostly covers, or partial."""
    p_cls = np.zeros(o.npred, np.int64)
    if o.npred:
        sel = o.p_inv >= 0
        cm = np.bincount(o.p_inv[sel] * NUM_CLASSES + np.clip(ts[sel], 0, NUM_CLASSES - 1),
                         minlength=o.npred * NUM_CLASSES).reshape(o.npred, NUM_CLASSES)  # fmt: skip
        p_cls = cm.argmax(axis=1)
        p_apple_frac = cm[:, APPLE_CLASS] / np.maximum(o.p_area, 1)
    main_true = np.full(o.npred, -1, np.int64)  # the true fruit sharing most points with each prediction
    best = np.zeros(o.npred, np.int64)
    for a, b, c in zip(o.g, o.p, o.inter):
        if c > best[b]:
            best[b], main_true[b] = c, a
    for b in np.flatnonzero(~o.p_hit & ~o.p_ignored):
        if o.n_true_covered[b] >= 2:
            cause = "merged"
        elif p_apple_frac[b] <= 0.5:
            cause = CLASS_NAMES[int(p_cls[b])] if int(p_cls[b]) != APPLE_CLASS else "partial"
        elif main_true[b] >= 0 and o.n_pred_covering[main_true[b]] >= 2:
            cause = "split"
        else:
            cause = "partial"
        out.false_by_cause[cause] = out.false_by_cause.get(cause, 0) + 1


def _missed_causes(o: _Overlaps, pred_semantic, candidate_fruit, few_points: int, out: FruitCounts) -> None:
    """Why each unmatched observable true fruit was missed (see score_fruits)."""
    merged_true = np.zeros(o.nt, bool)
    for a, b in zip(o.g[o.cover], o.p[o.cover]):
        if o.n_true_covered[b] >= 2 and not o.p_hit[b]:
            merged_true[a] = True
    ps = None if pred_semantic is None else np.asarray(pred_semantic, dtype=np.int64)
    covered_any = np.bincount(o.g, weights=o.inter, minlength=o.nt)
    cand_cover = np.zeros(o.nt)
    if candidate_fruit is not None:  # points of each true fruit in a not-counted candidate instance
        cf = np.asarray(candidate_fruit, dtype=np.int64)
        nc = (o.t_inv >= 0) & (cf > 0) & (o.p_inv < 0)
        if nc.any():
            ti, ci = o.t_inv[nc], cf[nc]
            key_c, cnt_c = np.unique(ti * (int(ci.max()) + 1) + ci, return_counts=True)
            np.maximum.at(cand_cover, key_c // (int(ci.max()) + 1), cnt_c)
    for a in np.flatnonzero(o.observable & ~o.t_hit):
        share = OVERLAP_SHARE * o.t_area[a]
        if merged_true[a]:
            cause = "merged"
        elif o.n_pred_covering[a] >= 2:
            cause = "split"
        elif ps is not None and np.mean(ps[o.t_inv == a] == APPLE_CLASS) < 0.5:
            cause = "not_apple"
        elif covered_any[a] < share and cand_cover[a] >= share:
            cause = "not_counted"
        elif covered_any[a] < share:
            cause = "no_instance"
        else:
            cause = "partial"
        out.missed_by_cause[cause] = out.missed_by_cause.get(cause, 0) + 1
        out.missed_few_points += int(o.t_area[a] < few_points)


def matched_predictions(true_fruit: np.ndarray, pred_fruit: np.ndarray, min_points: int = 5) -> dict[int, bool]:
    """Per predicted fruit id: whether it matches (IoU > 0.5) a true fruit with at least ``min_points``
    points -- the label a fruit verifier learns."""
    t_ids, t_inv = _dense(true_fruit)
    p_ids, p_inv = _dense(pred_fruit)
    npred = max(len(p_ids), 1)
    t_area = np.bincount(t_inv[t_inv >= 0], minlength=len(t_ids))
    p_area = np.bincount(p_inv[p_inv >= 0], minlength=len(p_ids))
    both = (t_inv >= 0) & (p_inv >= 0)
    key, inter = np.unique(t_inv[both] * npred + p_inv[both], return_counts=True)
    g, p = key // npred, key % npred
    hit = (inter / (t_area[g] + p_area[p] - inter) > MATCH_IOU) & (t_area[g] >= min_points)
    out = dict.fromkeys(p_ids.tolist(), False)
    for b in p[hit].tolist():
        out[int(p_ids[b])] = True
    return out
