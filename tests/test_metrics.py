"""Metric tests against hand-computed cases (numbers worked out in the comments)."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from orchard_yield.errors import InputError
from orchard_yield.labels import APPLE, CANOPY, GROUND, POLE, TRUNK, VOID
from orchard_yield.training.metrics import PanopticEvaluator, SplitMetrics, match_segments, sensor_average


def tile(*rows):
    """rows of (count, gt_sem, gt_inst, gt_tree, pred_sem, pred_inst, pred_tree) -> the six arrays."""
    cols = [np.concatenate([np.full(r[0], r[k], dtype=np.int64) for r in rows]) for k in range(1, 7)]
    return cols


def evaluate(*tiles):
    ev = PanopticEvaluator()
    for t in tiles:
        ev.add(*t)
    return ev.result()


# A full tile: ground 10, canopy 12, apple #7 (5 pts, tree 1), apple #9 (4 pts, tree 2),
# trunk #3 (6 pts, tree 1), trunk #4 (5 pts, tree 2), pole 4, void 3.
FULL = [
    (10, GROUND, 0, 0),
    (12, CANOPY, 0, 0),
    (5, APPLE, 7, 1),
    (4, APPLE, 9, 2),
    (6, TRUNK, 3, 1),
    (5, TRUNK, 4, 2),
    (4, POLE, 0, 0),
    (3, VOID, 0, 0),
]


def test_perfect_prediction_scores_one():
    m = evaluate(tile(*[(n, s, i, t, s, i, t) for n, s, i, t in FULL]))
    assert m.miou == pytest.approx(1.0)
    assert m.pq == pytest.approx(1.0)
    assert m.pq_tree == pytest.approx(1.0)
    assert m.pq_tree_released_code == pytest.approx(1.0)
    assert m.mpq == pytest.approx(1.0)
    assert all(v == pytest.approx(1.0) for v in m.iou.values())
    assert m.counts["apple"]["tp"] == 2 and m.counts["trunk"]["tp"] == 2
    assert m.counts["ground"]["tp"] == 1  # stuff: one segment
    assert m.n_tiles == 1 and m.n_points == 49


def test_prediction_on_void_points_changes_nothing():
    # The 3 void points predicted canopy (joining the canopy stuff segment) and as a 4th apple instance:
    # void GT rows are ignored by IoU, and void is left out of the PQ unions.
    rows = [(n, s, i, t, s, i, t) for n, s, i, t in FULL[:-1]]
    m = evaluate(tile(*rows, (2, VOID, 0, 0, CANOPY, 0, 0), (1, VOID, 0, 0, APPLE, 7, 1)))
    assert m.miou == pytest.approx(1.0)
    assert m.pq == pytest.approx(1.0)
    assert m.pq_tree == pytest.approx(1.0)


def test_swapped_ids_score_one():
    swap_inst = {7: 9, 9: 7, 3: 4, 4: 3, 0: 0}
    swap_tree = {1: 2, 2: 1, 0: 0}
    m = evaluate(tile(*[(n, s, i, t, s, swap_inst[i] + 100, swap_tree[t] + 50 * (t > 0)) for n, s, i, t in FULL]))
    assert m.pq == pytest.approx(1.0)
    assert m.pq_tree == pytest.approx(1.0)
    # Instance ids are per class: apple #7 and trunk #7 are different segments.
    m = evaluate(tile((5, APPLE, 1, 1, APPLE, 7, 1), (6, TRUNK, 2, 1, TRUNK, 7, 1)))
    assert m.pq_class["apple"] == pytest.approx(1.0) and m.pq_class["trunk"] == pytest.approx(1.0)


def test_merged_instances():
    # GT apples A (6 pts) and B (4 pts) predicted as one segment of 10:
    # IoU(A) = 6/10 = 0.6 > 0.5 -> TP, B -> FN.  PQ_apple = 0.6 / (1 + 0 + 0.5) = 0.4.
    m = evaluate(tile((6, APPLE, 1, 1, APPLE, 5, 1), (4, APPLE, 2, 1, APPLE, 5, 1)))
    assert m.counts["apple"] == {"tp": 1, "fp": 0, "fn": 1, "iou_sum": pytest.approx(0.6)}
    assert m.pq_class["apple"] == pytest.approx(0.4)
    assert m.sq_class["apple"] == pytest.approx(0.6)
    assert m.rq_class["apple"] == pytest.approx(1 / 1.5)
    # The other four classes are absent everywhere and count 0: PQ = 0.4 / 5.
    assert m.pq == pytest.approx(0.08)
    assert m.iou["apple"] == pytest.approx(1.0) and m.miou == pytest.approx(0.2)
    # Equal halves merged: IoU 5/10 = 0.5 is not > 0.5: no match, 2 FN + 1 FP -> PQ 0.
    m = evaluate(tile((5, APPLE, 1, 1, APPLE, 5, 1), (5, APPLE, 2, 1, APPLE, 5, 1)))
    assert m.counts["apple"] == {"tp": 0, "fp": 1, "fn": 2, "iou_sum": 0.0}


def test_split_instance():
    # GT trunk of 10 predicted as 7 + 3: IoU 0.7 -> TP, the 3-point part -> FP.
    # PQ_trunk = 0.7 / (1 + 0.5) = 0.4667.
    m = evaluate(tile((7, TRUNK, 4, 1, TRUNK, 1, 1), (3, TRUNK, 4, 1, TRUNK, 2, 1)))
    assert m.counts["trunk"] == {"tp": 1, "fp": 1, "fn": 0, "iou_sum": pytest.approx(0.7)}
    assert m.pq_class["trunk"] == pytest.approx(0.7 / 1.5)


def test_void_handling():
    # canopy GT 10: pred 7 canopy, 1 apple (seg 2), 2 apple (seg 3)
    # apple GT #5 (4 pts): pred apple seg 1
    # void GT 9: pred 2 apple seg 1, 3 apple seg 2, 1 apple seg 3, 3 canopy
    m = evaluate(
        tile(
            (7, CANOPY, 0, 0, CANOPY, 0, 0),
            (1, CANOPY, 0, 0, APPLE, 2, 0),
            (2, CANOPY, 0, 0, APPLE, 3, 0),
            (4, APPLE, 5, 1, APPLE, 1, 0),
            (2, VOID, 0, 0, APPLE, 1, 0),
            (3, VOID, 0, 0, APPLE, 2, 0),
            (1, VOID, 0, 0, APPLE, 3, 0),
            (3, VOID, 0, 0, CANOPY, 0, 0),
        )
    )
    # IoU: canopy tp 7, fn 3, fp 0 (void rows ignored) = 0.7; apple tp 4, fp 3 (canopy->apple) = 4/7.
    assert m.iou["canopy"] == pytest.approx(0.7)
    assert m.iou["apple"] == pytest.approx(4 / 7)
    assert m.miou == pytest.approx((0.7 + 4 / 7) / 5)
    # PQ canopy: pred segment 7 canopy + 3 void; union = 10 + 10 - 7 - 3 (void) = 10 -> IoU 0.7, TP.
    assert m.counts["canopy"] == {"tp": 1, "fp": 0, "fn": 0, "iou_sum": pytest.approx(0.7)}
    # PQ apple: seg 1 = 4 apple + 2 void: union 4 + 6 - 4 - 2 = 4 -> IoU 1, TP.
    # seg 2 = 1 canopy + 3 void: mostly void -> not FP.  seg 3 = 2 canopy + 1 void -> FP.
    assert m.counts["apple"] == {"tp": 1, "fp": 1, "fn": 0, "iou_sum": pytest.approx(1.0)}
    assert m.pq_class["apple"] == pytest.approx(1 / 1.5)
    assert m.pq == pytest.approx((0.7 + 1 / 1.5) / 5)


def test_thing_points_without_instance_id_are_void_for_pq():
    # 4 apple points without an instance id, predicted as part of apple #1 (4 labelled points):
    # left out of the union -> IoU 1.  They still count for semantic IoU.
    m = evaluate(tile((4, APPLE, 1, 1, APPLE, 1, 1), (4, APPLE, 0, 0, APPLE, 1, 1)))
    assert m.pq_class["apple"] == pytest.approx(1.0)
    assert m.pq_tree == pytest.approx(1.0)
    assert m.iou["apple"] == pytest.approx(1.0)


def test_stuff_is_one_segment_per_tile_and_counts_accumulate():
    # Tile 1: ground 20 perfect (its GT and predicted "instance" ids vary and are ignored for stuff).
    # Tile 2: ground 10, only 4 predicted ground, 6 predicted void.
    t1 = tile((8, GROUND, 3, 0, GROUND, 1, 0), (12, GROUND, 4, 0, GROUND, 2, 0))
    t2 = tile((4, GROUND, 0, 0, GROUND, 0, 0), (6, GROUND, 0, 0, VOID, 0, 0))
    m = evaluate(t1, t2)
    # Tile 1: one TP of IoU 1. Tile 2: IoU 4/10 -> FN + FP.  PQ_ground = 1 / (1 + 0.5 + 0.5) = 0.5.
    assert m.counts["ground"] == {"tp": 1, "fp": 1, "fn": 1, "iou_sum": pytest.approx(1.0)}
    assert m.pq_class["ground"] == pytest.approx(0.5)
    # IoU accumulated over the split: 24 / 30 = 0.8 (not the per-tile mean 0.7).
    assert m.iou["ground"] == pytest.approx(0.8)
    assert m.n_tiles == 2
    # The same two tiles concatenated into one tile give one ground segment: IoU 24/30 -> TP.
    m1 = evaluate([np.concatenate([a, b]) for a, b in zip(t1, t2)])
    assert m1.counts["ground"] == {"tp": 1, "fp": 0, "fn": 0, "iou_sum": pytest.approx(0.8)}


def test_tree_pq_and_released_code_variant():
    # GT tree 1 = trunk #1 (5) + apple #2 (3); tree 2 = trunk #3 (4) + apple #4 (4); canopy 20.
    # Pred tree A = tree 1's 8 points + 2 canopy: IoU 8/10 = 0.8 -> TP.
    # Pred tree B = tree 2's trunk (4 of 8): IoU 0.5, not > 0.5 -> FP and FN.
    # PQ_T = 0.8 / (1 + 0.5 + 0.5) = 0.4.
    rows = [
        (5, TRUNK, 1, 1, TRUNK, 1, 11),
        (3, APPLE, 2, 1, APPLE, 2, 11),
        (4, TRUNK, 3, 2, TRUNK, 3, 12),
        (4, APPLE, 4, 2, APPLE, 4, 0),
        (2, CANOPY, 0, 0, CANOPY, 0, 11),
        (18, CANOPY, 0, 0, CANOPY, 0, 0),
    ]
    m = evaluate(tile(*rows))
    assert m.counts["tree"] == {"tp": 1, "fp": 1, "fn": 1, "iou_sum": pytest.approx(0.8)}
    assert m.pq_tree == pytest.approx(0.4)
    # Background (released code): GT 20 canopy; pred 18 canopy + 4 apple = 22; union 20 + 22 - 18 = 24
    # -> IoU 0.75, TP.  Variant = (0.4 + 0.75) / 2 = 0.575.
    assert m.counts["tree_background"]["iou_sum"] == pytest.approx(0.75)
    assert m.pq_tree_released_code == pytest.approx(0.575)
    # Semantics and instances perfect except pole/ground absent (0): PQ = 3/5, mPQ = (0.6 + 0.4)/2.
    assert m.pq == pytest.approx(0.6)
    assert m.mpq == pytest.approx(0.5)


def test_paper_average_from_table_iii():
    # Table III "Ours": TLS 57.7/49.5/55.4, UAV 65.2/51.9/48.9, UGV 42.6/35.2/42.1, SfM 47.7/34.5/39.1
    # -> Average mIoU 53.3, mPQ 44.6 (the mean of the 8 PQ and PQ_T numbers).
    paper = {"TLS": (57.7, 49.5, 55.4), "UAV": (65.2, 51.9, 48.9), "UGV": (42.6, 35.2, 42.1),
             "SFM": (47.7, 34.5, 39.1)}
    res = {
        s: SplitMetrics(miou=a, iou={}, pq=b, pq_class={}, sq_class={}, rq_class={}, pq_tree=c,
                        pq_tree_released_code=c, mpq=(b + c) / 2)
        for s, (a, b, c) in paper.items()
    }
    avg = sensor_average(res)
    assert round(avg["miou"], 1) == 53.3
    assert round(avg["mpq"], 1) == 44.6


def test_merge_equals_sequential():
    rng = np.random.default_rng(0)
    tiles = [[rng.integers(0, 6, 200), rng.integers(0, 4, 200), rng.integers(0, 3, 200),
              rng.integers(0, 6, 200), rng.integers(0, 4, 200), rng.integers(0, 3, 200)] for _ in range(4)]
    a = PanopticEvaluator()
    for t in tiles:
        a.add(*t)
    b, c = PanopticEvaluator(), PanopticEvaluator()
    for t in tiles[:2]:
        b.add(*t)
    for t in tiles[2:]:
        c.add(*t)
    b.merge(c)
    assert a.result() == b.result()


def test_bad_input_is_one_clear_error():
    ev = PanopticEvaluator()
    with pytest.raises(InputError, match="shape"):
        ev.add(np.zeros(3), np.zeros(3), np.zeros(3), np.zeros(4), np.zeros(3), np.zeros(3))
    with pytest.raises(InputError, match="outside"):
        ev.add(np.full(3, 7), np.zeros(3), np.zeros(3), np.zeros(3), np.zeros(3), np.zeros(3))
    with pytest.raises(InputError, match="void"):
        match_segments(np.array([0, 0]), np.array([0, 0]), np.array([True, False]))


@settings(max_examples=40, deadline=None)
@given(st.lists(st.tuples(st.integers(0, 5), st.integers(0, 3), st.integers(0, 2)), min_size=1, max_size=60),
       st.permutations(list(range(1, 8))))
def test_prediction_equal_to_gt_up_to_relabelling_is_perfect_on_present_classes(points, perm):
    gs = np.array([p[0] for p in points])
    thing = np.isin(gs, (APPLE, TRUNK))
    gi = np.where(thing, [p[1] for p in points], 0)
    gt = np.where(thing, [p[2] for p in points], 0)
    relabel = np.array([0, *perm])
    m = evaluate([gs, gi, gt, gs, relabel[gi], relabel[gt]])
    names = ["void", "ground", "canopy", "apple", "trunk", "pole"]
    for c in range(1, 6):
        present = bool(np.any(gs == c))
        assert m.iou[names[c]] == pytest.approx(1.0 if present else 0.0)
        labelled = present if c in (GROUND, CANOPY, POLE) else bool(np.any((gs == c) & (gi > 0)))
        assert m.pq_class[names[c]] == pytest.approx(1.0 if labelled else 0.0)
    assert m.counts["tree"]["fp"] == 0 and m.counts["tree"]["fn"] == 0


# ----------------------------------------------------------------------------- counting metrics
def test_tree_spacing_and_one_to_one_matching():
    from orchard_yield.training.metrics import match_by_distance, tree_spacing

    assert tree_spacing(np.array([[0, 0], [1, 0], [2.5, 0]])) == pytest.approx(1.0)  # NN 1, 1, 1.5 -> median 1
    assert np.isnan(tree_spacing(np.zeros((1, 2))))
    # Greedy nearest-first takes p0-t0 (0.1) and leaves p1 without a partner; the optimum pairs p0-t1, p1-t0.
    pred = np.array([[0.1], [-0.25]])
    true = np.array([[0.0], [0.3]])
    i, j = match_by_distance(pred, true, 0.3)
    assert sorted(zip(i.tolist(), j.tolist())) == [(0, 1), (1, 0)]
    # per-true limits; nothing within reach -> no pair
    i, j = match_by_distance(pred, true, np.array([0.05, 0.05]))
    assert len(i) == 0 and len(j) == 0
    assert len(match_by_distance(np.zeros((0, 2)), true.repeat(2, 1), 1.0)[0]) == 0


def test_score_trees_hand_computed():
    from orchard_yield.training.metrics import score_trees

    true_xy = np.array([[0, 0], [1, 0], [2, 0], [3, 0]], float)  # spacing 1 -> match within 0.5 m
    true_n = np.array([10, 20, 0, 5])
    pred_xy = np.array([[0.1, 0], [1.6, 0], [3.0, 0.45], [10, 10], [np.nan, np.nan]])  # last: the orphans
    pred_n = np.array([12, 20, 5, 3, 4])
    r = score_trees(pred_xy, pred_n, true_xy, true_n).result()
    # pairs p0-t0 (0.1 m), p1-t2 (0.4 m; t1 is 0.6 m away), p2-t3 (0.45 m); (10, 10) is a false tree
    assert (r["trees_matched"], r["trees_predicted"], r["trees_true"]) == (3, 4, 4)
    assert r["tree_precision"] == pytest.approx(0.75) and r["tree_recall"] == pytest.approx(0.75)
    assert r["per_tree_mae"] == pytest.approx((2 + 20 + 0) / 3)
    assert r["per_tree_mape"] == pytest.approx((0.2 + 0.0) / 2)  # t2 has no observable fruit: not in MAPE
    assert r["fruits_predicted"] == 44 and r["fruits_observable"] == 35
    assert r["block_total_error"] == pytest.approx(9 / 35)


def _fruit_case():
    """Per-point (true fruit, true class, predicted fruit, predicted class) of the hand-worked case:
    T1 found exactly (P1); P2 = T2 + T3 (IoU 0.5 each: merged); P3 = 8 canopy points + 2 of T7 (false on
    canopy); P4 = T4 (4 points, not observable) + 1 canopy point: ignored; P5, P6 halves of T6 (split);
    T5 predicted canopy (missed, not apple); P7 = 14 of T7's 30 points (partial)."""
    rows = []  # (n, true fruit, true class, pred fruit, pred class)
    rows += [(10, 1, APPLE, 1, APPLE)]
    rows += [(10, 2, APPLE, 2, APPLE), (10, 3, APPLE, 2, APPLE)]
    rows += [(8, 0, CANOPY, 3, APPLE), (2, 7, APPLE, 3, APPLE)]
    rows += [(4, 4, APPLE, 4, APPLE), (1, 0, CANOPY, 4, APPLE)]
    rows += [(5, 6, APPLE, 5, APPLE), (5, 6, APPLE, 6, APPLE)]
    rows += [(10, 5, APPLE, 0, CANOPY)]
    rows += [(14, 7, APPLE, 7, APPLE), (14, 7, APPLE, 0, APPLE)]
    rows += [(50, 0, GROUND, 0, GROUND)]
    return [np.concatenate([np.full(r[0], r[k]) for r in rows]) for k in range(1, 5)]


def test_score_fruits_hand_computed_with_causes():
    from orchard_yield.training.metrics import FruitCounts, score_fruits

    tf, ts, pf, ps = _fruit_case()
    c = score_fruits(tf, ts, pf, ps)
    r = c.result()
    # observable true fruits T1 T2 T3 T5 T6 T7 (T4 has 4 points); predictions P1 P2 P3 P5 P6 P7 (P4 ignored)
    assert (r["fruits_true"], r["fruits_predicted"], r["tp"], r["ignored_predictions"]) == (6, 6, 1, 1)
    assert r["precision"] == pytest.approx(1 / 6) and r["recall"] == pytest.approx(1 / 6)
    assert r["f1"] == pytest.approx(1 / 6)
    assert r["false_by_cause"] == {"canopy": 1, "merged": 1, "partial": 1, "split": 2}
    assert r["missed_by_cause"] == {"merged": 2, "not_apple": 1, "partial": 1, "split": 1}
    assert r["missed_few_points"] == 4  # T2, T3, T5, T6 have 10 points (< 20); T7 has 30
    both = FruitCounts()
    both.add(c)
    both.add(c)
    assert both.result()["false_by_cause"]["split"] == 4 and both.result()["tp"] == 2


def test_score_fruits_perfect_and_by_centre():
    from orchard_yield.training.metrics import score_fruits

    tf = np.repeat([0, 4, 9], 10)
    ts = np.where(tf > 0, APPLE, CANOPY)
    pf = np.repeat([0, 20, 30], 10)  # other ids, same sets
    r = score_fruits(tf, ts, pf, ts).result()
    assert r["precision"] == r["recall"] == r["f1"] == 1.0 and r["false"] == r["missed"] == 0
    # by centre: true (0,0,0) r 4 cm and (1,0,0); predictions 3 cm off the first, 5 cm off the second
    tc = np.array([[0, 0, 0], [1, 0, 0]], float)
    pc = np.array([[0.03, 0, 0], [1, 0.05, 0]], float)
    r = score_fruits(tf, ts, pf, ts, tc, np.array([0.04, 0.04]), pc).result()
    assert r["tp_centre"] == 1 and r["precision_centre"] == pytest.approx(0.5) and r["f1_centre"] == pytest.approx(0.5)
    with pytest.raises(InputError, match="centre arrays"):
        score_fruits(tf, ts, pf, ts, tc[:1], np.array([0.04]), pc)
    with pytest.raises(InputError, match="differ in length"):
        score_fruits(tf[:-1], ts, pf, ts)


def test_missed_fruit_covered_by_a_rejected_candidate_is_not_counted():
    from orchard_yield.training.metrics import score_fruits

    tf = np.repeat([1, 2], 10)
    ts = np.full(20, APPLE)
    pf = np.repeat([5, 0], 10)  # T1 counted; T2's instance 6 was a candidate the count stage rejected
    cand = np.repeat([5, 6], 10)
    r = score_fruits(tf, ts, pf, ts, candidate_fruit=cand).result()
    assert r["tp"] == 1 and r["missed_by_cause"] == {"not_counted": 1}
    assert score_fruits(tf, ts, pf, ts).result()["missed_by_cause"] == {"no_instance": 1}
