"""Rows, tree positions and fruit → tree assignment on generated orchard layouts.

Each layout is trunk bases, canopy points (overlapping crowns along the row) and fruit positions
of known trees; the delineation must recover the trees and put the fruit on them."""

from __future__ import annotations

import numpy as np
import pytest

from orchard_yield.errors import InputError
from orchard_yield.orchard.delineation import delineate, delineate_from_map, read_tree_map, spacing_from_gaps
from orchard_yield.orchard.rows import find_rows


def layout(seed=0, rows=3, trees=8, spacing=1.0, row_spacing=3.5, curve=0.0, angle=20.0, missing=(),
           hidden=(), extra_trunks=0, split=(), crown=None, double=False):  # fmt: skip
    """Trunks (xy, points), canopy xy, fruit xy with their true tree index, true tree xy."""
    rng = np.random.default_rng(seed)
    crown = crown or min(0.75, 0.6 * spacing + 0.1)
    rot = np.array([[np.cos(np.radians(angle)), -np.sin(np.radians(angle))],
                    [np.sin(np.radians(angle)), np.cos(np.radians(angle))]])  # fmt: skip
    true, trunks, tw, canopy, fruit, ftree = [], [], [], [], [], []
    k = 0
    offsets = [r * row_spacing for r in range(rows)]
    if double:  # a double row: two lines 0.8 m apart per row, staggered by half the spacing
        offsets = [o + d for o in offsets for d in (0.0, 0.8)]
    for r, y0 in enumerate(offsets):
        for i in range(trees):
            if (r, i) in missing:
                continue
            x = (i + 0.5 * (double and r % 2)) * spacing + rng.normal(0, 0.04 * spacing)
            y = y0 + curve * (x / 10.0) ** 2 + rng.normal(0, 0.03)
            true.append((x, y))
            if (r, i) not in hidden:
                trunks.append((x, y))
                tw.append(int(rng.integers(80, 400)))
                if (r, i) in split:  # the trunk found as two pieces
                    trunks.append((x + 0.05, y + 0.02))
                    tw.append(40)
            c = rng.normal(0, 1, (400, 2)) * [crown / 2, 0.35] + (x, y)
            canopy.append(c)
            n_f = int(rng.integers(5, 40))
            f = rng.normal(0, 1, (n_f, 2)) * [crown / 2.5, 0.25] + (x, y)
            fruit.append(f)
            ftree += [k] * n_f
            k += 1
    for _ in range(extra_trunks):  # a pole or a branch mistaken for a trunk, beside a real trunk
        j = int(rng.integers(0, len(true)))
        trunks.append((true[j][0] + 0.15 * spacing, true[j][1]))
        tw.append(30)
    true = np.array(true) @ rot.T
    trunks = np.array(trunks).reshape(-1, 2) @ rot.T
    canopy = np.concatenate(canopy) @ rot.T
    fruit = np.concatenate(fruit) @ rot.T
    return trunks, np.array(tw), canopy, fruit, np.array(ftree), true


def score(d, fruit, ftree, true, spacing):
    """(recall, precision, fraction of fruit on the tree matched to their true tree, as a margin over
    what the nearest true tree gets: crowns overlap, so no partition can be right for every fruit)."""
    from scipy.optimize import linear_sum_assignment

    dist = np.linalg.norm(true[:, None] - d.xy[None], axis=2)
    ti, pi = linear_sum_assignment(dist)
    ok = dist[ti, pi] <= spacing / 2
    match = dict(zip(ti[ok], d.tree_id[pi[ok]]))
    tid, p, _, _ = d.assign(fruit)
    right = np.array([match.get(t, -1) == a for t, a in zip(ftree, tid)])
    oracle = np.argmin(np.linalg.norm(fruit[:, None] - true[None], axis=2), axis=1) == ftree
    return ok.sum() / len(true), ok.sum() / max(1, d.n), right.mean() - oracle.mean()


@pytest.mark.parametrize("spacing", [0.5, 1.0, 2.0, 4.0])
def test_straight_rows_any_spacing(spacing):
    tr, tw, can, fr, ft, true = layout(spacing=spacing, row_spacing=max(3.5, spacing + 2.0))
    d = delineate(tr, tw, can)
    assert len(d.rows.rows) == 3
    assert d.tree_spacing == pytest.approx(spacing, rel=0.05)
    rec, prec, right = score(d, fr, ft, true, spacing)
    assert rec == 1.0 and prec == 1.0
    assert right >= -0.02


def test_curved_rows():
    tr, tw, can, fr, ft, true = layout(trees=30, curve=0.5, angle=-35.0, rows=2, row_spacing=4.0)
    d = delineate(tr, tw, can)
    assert len(d.rows.rows) == 2
    rec, prec, right = score(d, fr, ft, true, 1.0)
    assert rec >= 0.97 and prec >= 0.97 and right >= -0.02


def test_missing_hidden_split_and_extra_trunks():
    hidden = {(0, 2), (1, 5), (2, 0), (2, 7)}  # trunks not seen (nadir view), the trees are there
    missing = {(1, 3)}  # a tree that is not there at all (a gap in the row)
    tr, tw, can, fr, ft, true = layout(seed=3, trees=10, hidden=hidden, missing=missing, split={(0, 4)},
                                       extra_trunks=2)  # fmt: skip
    d = delineate(tr, tw, can)
    assert d.tree_spacing == pytest.approx(1.0, rel=0.05)
    rec, prec, right = score(d, fr, ft, true, 1.0)
    assert rec == 1.0 and prec == 1.0
    assert right >= -0.02
    assert {"spacing", "trunk"} <= set(d.source)


def test_no_trunks_at_all_uses_the_canopy_and_a_given_spacing():
    tr, tw, can, fr, ft, true = layout(seed=5, trees=6, rows=1, hidden={(0, i) for i in range(6)}, spacing=1.5)
    d = delineate(tr, tw, can, tree_spacing=1.5)
    assert d.tree_spacing_given
    rec, prec, right = score(d, fr, ft, true, 1.5)
    assert rec == 1.0 and prec == 1.0 and right >= -0.03


def test_double_rows_are_found():
    tr, tw, can, fr, ft, true = layout(seed=2, rows=2, double=True, row_spacing=4.5, crown=0.5)
    d = delineate(tr, tw, can)
    assert len(d.rows.rows) in (2, 4)  # a double row may be one wide row or two lines
    rec, prec, right = score(d, fr, ft, true, 0.5)
    assert rec >= 0.95 and prec >= 0.95 and right >= -0.05


def v_rows(seed=7, arms=1.2, near=0.6, trees=9, sp=0.8, row_spacing=4.0, rows=2, trunks_on_arms=False):
    """Rows whose canopy makes two lines ``arms`` apart: V-trellis leaders leaning to alternate sides (the
    trunks on the row line, ``near`` from one arm), or with ``trunks_on_arms`` a double row (two planted
    lines, trees staggered, the trunks on the lines). Trunks, weights, canopy, true trees."""
    rng = np.random.default_rng(seed)
    true, trunks, canopy = [], [], []
    for y0 in np.arange(rows) * row_spacing:
        for i in range(trees):
            x = i * sp + rng.normal(0, 0.02)
            side = y0 + (arms - near if i % 2 else -near)
            t = (x, side if trunks_on_arms else y0)
            true.append(t)
            trunks.append(np.array(t) + rng.normal(0, 0.02, 2))
            canopy.append(rng.normal(0, 1, (500, 2)) * [0.3, 0.15] + (x, side))
    return np.array(trunks), rng.integers(80, 300, len(trunks)), np.concatenate(canopy), np.array(true)


@pytest.mark.parametrize("arms, near", [(1.2, 0.6), (1.2, 0.3), (2.0, 0.4)])
def test_a_v_trellis_row_is_one_row(arms, near):
    """Leaders leaning across the row to alternate sides: two canopy lines, the trunks on one line between
    them (in the middle, or nearer one arm as a side view sees it); one row through the trunks, every
    tree found."""
    trunks, tw, canopy, true = v_rows(arms=arms, near=near)
    d = delineate(trunks, tw, canopy)
    assert len(d.rows.rows) == 2 and d.rows.extra.get("split_rows_joined") == 2
    dist = np.linalg.norm(true[:, None] - d.xy[None], axis=2)
    assert d.n == len(true) and (dist.min(axis=1) < 0.8 / 3).all()


def test_double_rows_and_stray_trunks_are_not_joined():
    """A double row (trunks on both lines, heavier on the near one as a side view sees them) stays two
    lines; two rows 2.4 m apart seen from above (no trunks) with two stray trunk candidates in the alley
    stay two rows."""
    from orchard_yield.orchard.rows import merge_split_rows

    trunks, tw, canopy, true = v_rows(arms=1.4, near=0.0, trunks_on_arms=True, sp=1.0)
    tw = np.where(np.arange(len(tw)) % 2, 60, 300)
    d = delineate(trunks, tw, canopy)
    assert len(d.rows.rows) == 4 and not d.rows.extra.get("split_rows_joined")
    _, _, canopy, _ = v_rows(arms=2.4, near=0.0, trees=10, rows=1)
    m = find_rows(canopy)
    assert len(m.rows) == 2
    assert len(merge_split_rows(m, np.array([[2.0, 1.2], [5.0, 1.2]])).rows) == 2
    rng = np.random.default_rng(0)  # four stray candidates anywhere in the alley: rarely on one line
    joined = sum(len(merge_split_rows(m, np.c_[rng.uniform(0, 7, 4), rng.uniform(0.3, 2.1, 4)]).rows) == 1
                 for _ in range(100))  # fmt: skip
    assert joined <= 25, joined


def test_a_joined_row_follows_the_longer_arm_beyond_the_shorter_one():
    """A long curved row whose second canopy line was found only along part of it: beyond the short
    line, the joined row follows the long one (shifted to the trunks), not the short line's polynomial."""
    from orchard_yield.orchard.rows import RowLine, RowModel, merge_split_rows

    u = np.array([1.0, 0.0])
    long = RowLine(1, u, np.array([0.0, 0.0, 2e-4]), 0.0, 150.0)  # bends 4.5 m over 150 m
    short = RowLine(2, u, np.array([1.2, 0.0, 2e-4, 1e-6]), 0.0, 45.0)  # its cubic runs off beyond 45 m
    s = np.arange(1.0, 45.0, 0.8)
    trunks = np.c_[s, 0.5 + 2e-4 * s**2]
    m = merge_split_rows(RowModel([long, short], u, 1.2), trunks)
    assert len(m.rows) == 1
    far = np.array([60.0, 90.0, 120.0, 150.0])
    assert np.abs(m.rows[0].offset_at(far) - (0.5 + 2e-4 * far**2)).max() < 0.2


def test_one_row_is_one_row():
    tr, tw, can, fr, ft, true = layout(seed=1, rows=1, trees=4)
    m = find_rows(np.r_[can, tr])
    assert len(m.rows) == 1 and m.row_spacing is None
    d = delineate(tr, tw, can)
    assert d.n == 4


def forest(seed=0, trees=120, side=25.0):
    """Trunks (xy, points) and canopy xy of trees standing anywhere in a square (no rows)."""
    rng = np.random.default_rng(seed)
    trunks = rng.uniform(0, side, (trees, 2))
    canopy = np.concatenate([t + rng.normal(0, 1, (300, 2)) * rng.uniform(0.5, 1.5) for t in trunks])
    return trunks, rng.integers(80, 400, trees), canopy


@pytest.mark.parametrize("crown", [None, 1.2])
def test_row_structure_tells_an_orchard_from_a_forest(crown):
    """Orchard rows (narrow or wide crowns) keep most of their matter in the row bands and their alleys
    open; a forest is read as rows too, but its matter fills the bands evenly (in_rows about 0.5) and
    leaves no alley."""
    from orchard_yield.orchard.rows import stands_in_rows

    tr, tw, can, _, _, _ = layout(seed=4, rows=4, trees=8, spacing=1.5, crown=crown)
    d = delineate(tr, tw, can)
    assert d.extra["in_rows"] > 0.9 and d.extra["open_alleys"] > 0.5 and stands_in_rows(d.extra)
    for seed in range(3):
        tr, tw, can = forest(seed)
        d = delineate(tr, tw, can)
        assert len(d.rows.rows) >= 3 and d.extra["in_rows"] < 0.65 and d.extra["open_alleys"] < 0.15, d.extra
        assert stands_in_rows(d.extra) is False
    tr, tw, can, _, _, _ = layout(seed=1, rows=1, trees=4)
    d = delineate(tr, tw, can)
    assert d.extra["in_rows"] is None and stands_in_rows(d.extra) is None  # one row says nothing
    assert stands_in_rows({"in_rows": 0.7, "open_alleys": 0.07}) and stands_in_rows({"in_rows": 0.5, "open_alleys": 0.3})


def test_spacing_from_gaps_ignores_missing_and_split():
    assert spacing_from_gaps(np.array([1.0, 1.02, 2.0, 0.98, 3.01, 1.0])) == pytest.approx(1.0, abs=0.02)


def test_comb_spacing_does_not_read_chance_as_a_short_spacing():
    """Irregular gaps of wide-spaced trees (1-3 m, six of them) used to give a spacing under 0.9 m in 85
    of 200 draws (a short comb explains almost any gaps within its 10 cm tolerance); the largest comb
    that fits must now explain more gaps than chance would, and a failing one does not slide down to
    half of itself. Regular rows keep theirs, hidden trunks included."""
    from orchard_yield.orchard.delineation import comb_spacing

    rng = np.random.default_rng(3)
    short = sum(1 for _ in range(200) if (s := comb_spacing(rng.uniform(1.0, 3.0, 6))) is not None and s < 0.9)
    assert short <= 10, short  # 3 today; 85 before
    assert comb_spacing(np.array([3.0, 3.0, 3.0, 3.0, 4.2])) is None  # not 1.48 (4.2 = 3 x 1.4)
    assert comb_spacing(np.full(10, 0.5) + rng.normal(0, 0.03, 10)) == pytest.approx(0.5, abs=0.03)
    assert comb_spacing(np.r_[np.full(8, 0.76), 1.52, 2.28]) == pytest.approx(0.76, abs=0.01)
    assert comb_spacing(np.array([1.0, 2.0, 1.0])) is None  # three gaps cannot beat chance at 1 %


def test_small_trunks_set_the_spacing_when_the_strong_ones_are_too_few():
    """A shifted SFM tile (docs/model-card.md, "Test-time augmentation"): seven trees 1.22 m apart, five
    trunks found, three of them small (33-38 points), so only three are "strong" (at least half the
    median trunk) and their two gaps (1.32 and 2.36 m) are too few for the comb to beat chance. Their
    median made a 1.84 m spacing and 5 trees; the gaps between all five trunks pass the comb, and one
    strong gap is a single spacing of it: 7 trees, at the trunks and, beyond them, one spacing on while the
    canopy continues."""
    from orchard_yield.orchard.delineation import comb_spacing

    rng = np.random.default_rng(0)
    true = np.array([0.63, 1.90, 3.13, 4.33, 5.62, 6.89, 8.02])
    found = np.array([3.11, 4.33, 5.65, 6.87, 8.01])
    points = np.array([33, 188, 134, 38, 96])
    canopy = np.concatenate([rng.normal(0, 1, (400, 2)) * [0.4, 0.35] + (x, 0.0) for x in true])
    assert comb_spacing(np.diff(found[points >= 0.5 * np.median(points)])) is None
    d = delineate(np.c_[found, np.zeros(5)], points, canopy)
    assert d.n == 7 and d.tree_spacing == pytest.approx(1.22, abs=0.05)
    assert d.extra["tree_spacing_from"] == "all trunk candidates' gaps"
    assert np.abs(np.sort(d.xy[:, 0]) - true).max() < 0.1
    # weak strays at the midpoints of three strong trunks pass the comb at half the spacing; no strong gap
    # is one such spacing, so they do not split the trees (found by a review: 13 trees for 6 without)
    true = np.arange(6) * 1.2 + 0.6
    canopy = np.concatenate([rng.normal(0, 1, (400, 2)) * [0.4, 0.35] + (x, 0.0) for x in true])
    found = np.array([1.8, 2.4, 3.0, 3.6, 4.2, 4.8])
    d = delineate(np.c_[found, np.zeros(6)], np.array([100, 15, 100, 15, 100, 15]), canopy)
    assert d.n == 6 and d.tree_spacing == pytest.approx(1.2, abs=0.05)


def labeled_row(seed=0, trees=7, sp=1.2, leaders=(), ground=True):
    """Per-point semantic, instance and xyz of one row seen from the side: ground, a trunk per tree
    (0-0.8 m), canopy (1-2.5 m), and at the tree indices in ``leaders`` a leader piece labelled trunk
    half-way to the next tree, starting 1.5 m up (as the network finds leaning leaders)."""
    from orchard_yield.labels import CANOPY, GROUND, TRUNK

    rng = np.random.default_rng(seed)
    sem, inst, xyz = [], [], []
    iid = 1
    if ground:
        g = np.c_[rng.uniform(-1, trees * sp + 1, 6000), rng.uniform(-1.5, 1.5, 6000), rng.normal(0, 0.01, 6000)]
        xyz.append(g), sem.append(np.full(len(g), GROUND)), inst.append(np.zeros(len(g), int))
    for i in range(trees):
        x = i * sp
        t = np.c_[x + rng.normal(0, 0.03, 150), rng.normal(0, 0.03, 150), rng.uniform(0.0, 0.8, 150)]
        xyz.append(t), sem.append(np.full(150, TRUNK)), inst.append(np.full(150, iid))
        iid += 1
        c = np.c_[x + rng.normal(0, 0.35, 1500), rng.normal(0, 0.3, 1500), rng.uniform(1.0, 2.5, 1500)]
        xyz.append(c), sem.append(np.full(1500, CANOPY)), inst.append(np.zeros(1500, int))
        if i in leaders:  # heavier than the trunks: a long, well seen piece
            f = np.c_[x + sp / 2 + rng.normal(0, 0.03, 200), rng.normal(0, 0.03, 200), rng.uniform(1.5, 2.4, 200)]
            xyz.append(f), sem.append(np.full(200, TRUNK)), inst.append(np.full(200, iid))
            iid += 1
    return (np.concatenate(sem).astype(np.int32), np.concatenate(inst).astype(np.int32),
            np.concatenate(xyz) + [500.0, 200.0, 30.0])  # fmt: skip


def test_trunk_pieces_that_start_high_above_the_ground_are_no_trees():
    """Leader pieces labelled trunk that start 1.5 m above the ground, half-way between trees, are not
    tree positions (they made a comb at half the spacing pass: twice the trees); trunks standing on the
    ground are. Without ground points every piece counts as before."""
    from orchard_yield.orchard import delineation as D

    sem, inst, xyz = labeled_row(leaders=(0, 2, 4))
    ct = D.delineate_cloud(sem, inst, xyz, len(xyz))
    d = ct.delineation
    assert d.n == 7 and d.tree_spacing == pytest.approx(1.2, rel=0.05)
    x_true = 500.0 + 1.2 * np.arange(7)
    assert np.abs(np.sort(d.xy[:, 0] + d.frame[0]) - x_true).max() < 0.2
    # the base height comes from the trunk on the ground, not from the heavier leader piece of the tree
    assert np.abs(ct.base_z - 30.0).max() < 0.1  # the leader pieces start at 31.5
    keep = D.TRUNK_BASE_MAX
    try:  # the same cloud, every piece taken as a trunk (before segment CODE_VERSION 7)
        D.TRUNK_BASE_MAX = np.inf
        assert D.delineate_cloud(sem, inst, xyz, len(xyz)).delineation.n > 7
    finally:
        D.TRUNK_BASE_MAX = keep
    sem, inst, xyz = labeled_row(leaders=(0, 2, 4), ground=False)  # no ground: nothing to measure from
    assert D.delineate_cloud(sem, inst, xyz, len(xyz)).delineation.n > 7


def test_tree_map_with_and_without_ids(tmp_path):
    tr, tw, can, fr, ft, true = layout(seed=4, rows=2, trees=5)
    off = np.array([361000.0, 5620000.0])
    lo, hi = can.min(axis=0) + off, can.max(axis=0) + off
    ids = np.arange(101, 101 + len(true))
    csv = tmp_path / "map.csv"
    csv.write_text("x,y,tree_id\n" + "".join(f"{x + off[0]},{y + off[1]},{i}\n" for (x, y), i in zip(true, ids)))
    xy, got, given = read_tree_map(csv, lo, hi)
    assert given and list(got) == list(ids)
    d = delineate_from_map(xy - off, got, can)
    tid, p, _, _ = d.assign(fr)
    assert (tid == ids[ft]).mean() >= 0.95
    plain = tmp_path / "map2.csv"
    plain.write_text("x,y\n" + "".join(f"{x + off[0]},{y + off[1]}\n" for x, y in true))
    _, got2, given2 = read_tree_map(plain, lo, hi)
    assert not given2 and list(got2) == list(range(1, len(true) + 1))
    gj = tmp_path / "map.geojson"
    import json

    gj.write_text(json.dumps({"type": "FeatureCollection", "features": [
        {"type": "Feature", "geometry": {"type": "Point", "coordinates": [x + off[0], y + off[1]]},
         "properties": {"tree_id": int(i)}} for (x, y), i in zip(true, ids)]}))  # fmt: skip
    _, got3, _ = read_tree_map(gj, lo, hi)
    assert list(got3) == list(ids)


@pytest.mark.parametrize(
    "text, msg",
    [("x,y,tree_id\n1,2,1\n3,4,1\n", "duplicate tree_id 1"), ("x,y\na,b\n", "not all numbers"),
     ("x,y\n0,0\n1,1\n", "none of its 2 trees"), ("east,north\n1,2\n", "no x and y columns"),
     ("x,y,tree_id\n361001,5620001,1.5\n", "whole numbers")],
)  # fmt: skip
def test_bad_tree_maps_are_one_line(tmp_path, text, msg):
    p = tmp_path / "m.csv"
    p.write_text(text)
    with pytest.raises(InputError, match=msg):
        read_tree_map(p, np.array([361000.0, 5620000.0]), np.array([361010.0, 5620010.0]))
