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

import numpy as np

from .errors import InputError
from .labels import CLASS_NAMES, NUM_CLASSES, STUFF_CLASSES, THING_CLASSES, VOID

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
