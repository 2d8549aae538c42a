"""Tree delineation that uses the orchard's structure: rows, tree positions along them, fruit → tree.

The network's learnt tree embedding alone merges neighbouring trees and splits big ones (a
CPU-trained model reaches PQ_T 14–49). An orchard is regular, and growers rely on it:

1. **Rows** (:mod:`orchard_yield.orchard.rows`) from all tree matter (canopy, fruit, trunk positions).
2. **Tree positions** along each row from the trunk instances that stand on the ground (a trunk-labelled
   piece whose base is more than ``TRUNK_BASE_MAX`` above the ground points around it is a leader or
   branch piece, no tree: :func:`delineate_cloud`), checked against the in-row spacing
   (block-wide unless ``tree_spacing`` is given: a comb search over the trunk gaps and the crown tops'
   gaps, the largest spacing of which they are whole multiples, reconciled between the two; the gaps
   of the strong trunks first, of every trunk candidate when those are too few —
   :func:`comb_spacing`, :func:`_reconcile_spacing`): trunk fragments closer than 0.6 spacing are one
   tree (a trunk split in two); candidates off the comb of their neighbours (a pole or branch
   between two trees) are dropped; a gap of k spacings with tree matter in it gets k−1 trees (hidden
   trunks); the row's ends are extended by the spacing while tree matter continues; trees no trunk
   shows move to a nearby crown top (:func:`crown_tops`, the peaks of the row's height profile); a
   row whose trunks are few against regular crown tops (nadir UAV) takes the tops. A grower's tree
   map replaces all of this: its positions and IDs are the trees.
3. **Assignment**: every fruit, trunk and canopy position goes to the nearest row (within
   ``max_across`` of its curve) and, inside the row, to the nearest tree in (along, across)
   coordinates (the row's end trees reach one spacing beyond). Its confidence falls to 0.5 at a cell
   border: ``p = 1 − ½·exp(−b / (0.1·spacing))`` for a border distance b; the network's tree
   clusters vote for fruit near borders (:func:`vote`). Counts get an interval from the fruits near
   borders. docs/trees.md describes the method for users.

Everything here is in local metres (the caller subtracts its offset); tables carry absolute XY."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from orchard_yield.errors import InputError
from orchard_yield.orchard.rows import RowLine, RowModel, find_rows, merge_split_rows, row_structure

SOURCES = ("trunk", "trunks_merged", "spacing", "canopy", "map")
MERGE_FRACTION = 0.6  # trunk candidates closer than this × spacing are one tree
DENSITY_BIN = 0.1  # m, along-row canopy profile bin
DEFAULT_SPACING = 1.0  # m, only when nothing tells the spacing (one tree, no periodicity)
VEG_VOXEL = 0.05  # m, canopy positions are counted per voxel of this edge (bounded memory, density kept)


@dataclass
class Delineation:
    rows: RowModel
    tree_id: np.ndarray  # (t,) int64
    row: np.ndarray  # (t,) int32 row number (RowLine.row)
    xy: np.ndarray  # (t, 2) local positions
    s: np.ndarray  # (t,) along-row coordinate
    source: np.ndarray  # (t,) str, one of SOURCES
    trunk_points: np.ndarray  # (t,) int64
    tree_spacing: float
    tree_spacing_given: bool
    max_across: float
    extra: dict = field(default_factory=dict)
    frame: np.ndarray = field(default_factory=lambda: np.zeros(2))  # absolute XY of the local origin

    @property
    def n(self) -> int:
        return len(self.tree_id)

    def assign(self, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(tree id or 0, confidence p in [0.5, 1], distance to the cell border in m, the tree across
        that border or 0) of positions ``xy`` (local)."""
        xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
        n = len(xy)
        tid = np.zeros(n, np.int64)
        p = np.zeros(n)
        bd = np.zeros(n)
        other = np.zeros(n, np.int64)
        if n == 0 or self.n == 0:
            return tid, p, bd, other
        from scipy.spatial import cKDTree

        k, s, d = self.rows.nearest(xy)
        tau = 0.1 * self.tree_spacing
        for ri, line in enumerate(self.rows.rows):
            m = np.flatnonzero((k == ri) & (d <= self.max_across))
            sel = np.flatnonzero(self.row == line.row)
            if len(m) == 0 or len(sel) == 0:
                continue
            # nearest tree of the row in (along, across): staggered double rows partition right too
            t_s, t_d = line.local(self.xy[sel])
            q = np.column_stack(line.local(xy[m]))
            kk = min(2, len(sel))
            dist, j = cKDTree(np.column_stack([t_s, t_d])).query(q, k=kk)
            dist, j = dist.reshape(len(m), kk), j.reshape(len(m), kk)
            beyond = np.abs(q[:, 0] - t_s[j[:, 0]]) > self.tree_spacing  # past the row's end tree
            b = (dist[:, 1] - dist[:, 0]) / 2 if kk == 2 else np.full(len(m), np.inf)
            ok = ~beyond
            mm = m[ok]
            tid[mm] = self.tree_id[sel[j[ok, 0]]]
            bd[mm] = b[ok]
            p[mm] = 1.0 - 0.5 * np.exp(-b[ok] / tau)
            if kk == 2:
                other[mm] = self.tree_id[sel[j[ok, 1]]]
        return tid, p, bd, other

    def tables(self):
        """(trees DataFrame, rows DataFrame) with absolute XY (docs/workspace.md); the row curves'
        coefficients are in the local frame whose absolute origin is ``frame_x, frame_y``."""
        import pandas as pd

        off = self.frame
        spacing_of = self.extra.get("row_tree_spacing", {})
        trees = pd.DataFrame({
            "tree_id": self.tree_id.astype(np.int64), "row": self.row.astype(np.int32),
            "x": self.xy[:, 0] + off[0], "y": self.xy[:, 1] + off[1], "s": self.s,
            "source": pd.Series(self.source, dtype=object).astype(str), "trunk_points": self.trunk_points.astype(np.int64),
        })  # fmt: skip
        recs = []
        for line in self.rows.rows:
            c = np.zeros(4)
            c[: len(line.coef)] = line.coef[:4]
            pt = line.point
            recs.append({
                "row": line.row, "trees": int((self.row == line.row).sum()),
                "direction_x": float(line.direction[0]), "direction_y": float(line.direction[1]),
                "x": float(pt[0] + off[0]), "y": float(pt[1] + off[1]),
                "s_min": line.s_min, "s_max": line.s_max, "length_m": line.s_max - line.s_min,
                "tree_spacing_m": float(spacing_of.get(line.row, np.nan)),
                "c0": c[0], "c1": c[1], "c2": c[2], "c3": c[3], "frame_x": off[0], "frame_y": off[1],
            })  # fmt: skip
        cols = ["row", "trees", "direction_x", "direction_y", "x", "y", "s_min", "s_max", "length_m",
                "tree_spacing_m", "c0", "c1", "c2", "c3", "frame_x", "frame_y"]  # fmt: skip
        return trees, pd.DataFrame(recs, columns=cols)


def from_tables(trees, rows, tree_spacing: float, max_across: float) -> Delineation:
    """The delineation written by :meth:`Delineation.tables`, in its own local frame."""
    off = rows[["frame_x", "frame_y"]].to_numpy(np.float64)[0] if len(rows) else np.zeros(2)
    lines = []
    for r in rows.itertuples(index=False):
        coef = np.trim_zeros(np.array([r.c0, r.c1, r.c2, r.c3]), "b")
        coef = coef if len(coef) else np.zeros(1)
        u = np.array([r.direction_x, r.direction_y])
        lines.append(RowLine(int(r.row), u, coef, float(r.s_min), float(r.s_max), 0.0, int(r.trees)))
    model = RowModel(lines, lines[0].direction if lines else np.array([1.0, 0.0]), None)
    xy = trees[["x", "y"]].to_numpy(np.float64) - off[:2]
    return Delineation(model, trees["tree_id"].to_numpy(np.int64), trees["row"].to_numpy(np.int32), xy,
                       trees["s"].to_numpy(np.float64), trees["source"].to_numpy(object),
                       trees["trunk_points"].to_numpy(np.int64), tree_spacing, False, max_across, frame=off)  # fmt: skip


# ============================================================================ spacing
def spacing_from_gaps(gaps: np.ndarray) -> float | None:
    """In-row tree spacing from gaps between neighbouring trunk candidates (missing trunks give
    multiples of it, split trunks tiny gaps): median of the gaps divided by their multiple."""
    g = np.asarray(gaps, dtype=np.float64)
    g = g[(g >= 0.3) & (g <= 8.0)]
    if len(g) == 0:
        return None
    s0 = float(np.median(g))
    for _ in range(3):
        k = np.maximum(1, np.round(g / s0))
        ok = g >= 0.6 * s0
        if not ok.any():
            break
        s0 = float(np.median(g[ok] / k[ok]))
    return s0


COMB_ALPHA = 0.01  # a comb spacing must explain more gaps than chance would, at this level


def comb_spacing(gaps: np.ndarray, weights: np.ndarray | None = None, min_fit: float = 0.8) -> float | None:
    """The largest in-row spacing S (0.4–4 m) of which at least ``min_fit`` of the (weighted) gaps are
    whole multiples (within 0.15 S, at least 10 cm): trunks seen only at every k-th tree give gaps of
    k·S, crown tops give gaps of S, and a larger S would not explain the short ones. None when no S
    explains enough of them (a plain search: 361 candidates × the gaps).

    Any S explains some gaps by chance: a random gap lies within the tolerance of a multiple of S with
    probability 2·tol/S (0.3, and up to 0.5 at 0.4 m where the 10 cm floor applies), and a short S
    explains almost anything. So the largest S that fits is taken only when its hits are unlikely by
    chance: the binomial tail of its (unweighted) hit count at that rate must be below ``COMB_ALPHA``
    (at 0.3: at least 4 gaps, all explained; at 0.5: 7). Otherwise None: the search does not slide down
    to a shorter S, which would explain one gap more and pass (half or a third of the true spacing).
    Without this, a few irregular gaps of wide-spaced trees (trunk fragments, several tops per crown)
    gave 0.4 m spacings and twice to three times the trees on orchards unlike the training data
    (docs/trees.md, "Spacing on orchards the model has not seen")."""
    from scipy.special import bdtrc  # binomial upper tail; scipy.special is loaded already (scipy.signal)

    g = np.asarray(gaps, float)
    w = np.ones(len(g)) if weights is None else np.asarray(weights, float)
    ok = (g >= 0.3) & (g <= 12.0)
    g, w = g[ok], w[ok]
    if len(g) < 2:
        return None
    cand = np.round(np.arange(4.0, 0.399, -0.01), 2)
    k = np.maximum(1, np.round(g[None] / cand[:, None]))
    tol = np.maximum(0.15 * cand[:, None], 0.1)
    hit = np.abs(g[None] - k * cand[:, None]) <= tol
    fit = (hit * w[None]).sum(1) / w.sum()
    good = np.flatnonzero(fit >= min_fit)
    if len(good) == 0:
        return None
    i = good[0]
    chance = min(1.0, 2.0 * float(tol[i, 0]) / float(cand[i]))
    if bdtrc(int(hit[i].sum()) - 1, len(g), chance) > COMB_ALPHA:  # P(at least this many hits by chance)
        return None
    # refine: the mean of the explained gaps divided by their multiples
    m = hit[i]
    return float(np.average(g[m] / k[i][m], weights=w[m]))


def spacing_from_profile(prof: np.ndarray, bin_m: float = DENSITY_BIN) -> float | None:
    """In-row spacing from the periodicity of a canopy density profile (first autocorrelation peak
    between 0.4 and 4 m); None without a clear period."""
    from scipy.signal import find_peaks

    x = prof - prof.mean()
    if len(x) < int(1.0 / bin_m) or not np.any(x):
        return None
    ac = np.correlate(x, x, mode="full")[len(x) - 1 :]
    ac = ac / ac[0]
    lo, hi = int(0.4 / bin_m), min(len(ac) - 1, int(4.0 / bin_m))
    if hi <= lo:
        return None
    pk, props = find_peaks(ac[: hi + 1], height=0.1)
    pk = pk[pk >= lo]
    if len(pk) == 0:
        return None
    return float(pk[0] * bin_m)


# ============================================================================ positions
def _profile(s: np.ndarray, w: np.ndarray, lo: float, hi: float) -> tuple[np.ndarray, float]:
    from scipy.ndimage import gaussian_filter1d

    nb = max(1, int(np.ceil((hi - lo) / DENSITY_BIN)) + 1)
    b = np.clip(((s - lo) / DENSITY_BIN).astype(np.int64), 0, nb - 1)
    prof = np.bincount(b, weights=w, minlength=nb).astype(np.float64)
    return gaussian_filter1d(prof, sigma=2.0, mode="constant"), lo


def _has_matter(prof: np.ndarray, lo: float, at: np.ndarray, frac: float = 0.25) -> np.ndarray:
    if prof.max() <= 0:
        return np.zeros(len(at), bool)
    ref = float(np.median(prof[prof > 0.05 * prof.max()]))
    b = np.clip(((np.asarray(at) - lo) / DENSITY_BIN).astype(np.int64), 0, len(prof) - 1)
    return prof[b] >= frac * ref


def merge_candidates(s: np.ndarray, w: np.ndarray, spacing: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Trunk candidates (sorted s, weights w) → tree positions: candidates closer than
    MERGE_FRACTION·spacing are one tree, at the heaviest candidate (a pole or a branch beside a
    trunk does not move it), or at their weighted mean when they lie within 0.3 spacing (one trunk
    split in pieces). Returns (positions, summed weights, number of candidates merged)."""
    order = np.argsort(s, kind="stable")
    s, w = np.asarray(s, float)[order], np.asarray(w, float)[order]
    if len(s) == 0:
        return s, w, np.zeros(0, np.int64)
    cut = np.flatnonzero(np.diff(s) >= MERGE_FRACTION * spacing) + 1
    pos, wt, cnt = [], [], []
    for gs, gw in zip(np.split(s, cut), np.split(w, cut)):
        if np.ptp(gs) <= 0.3 * spacing:
            pos.append(float(np.average(gs, weights=gw)))
        else:
            pos.append(float(gs[int(np.argmax(gw))]))
        wt.append(float(gw.sum()))
        cnt.append(len(gs))
    return np.array(pos), np.array(wt), np.array(cnt, np.int64)


def strong(w: np.ndarray) -> np.ndarray:
    """Trunk candidates with at least half the median weight: the ones that set the spacing."""
    w = np.asarray(w, float)
    return w >= 0.5 * float(np.median(w)) if len(w) else np.zeros(0, bool)


def fits_comb(pos: np.ndarray, w: np.ndarray, spacing: float) -> np.ndarray:
    """Weak candidates off the comb of the strong ones (strong + k·spacing, within 0.3 spacing) are not
    trees: a stray trunk-labelled branch between two trees. Strong candidates always stay."""
    st = strong(w)
    keep = st.copy()
    if not st.any():
        return np.ones(len(pos), bool)
    ref = pos[st]
    for i in np.flatnonzero(~st):
        d = (pos[i] - ref) / spacing
        near = np.abs(d) <= 3.5
        keep[i] = bool(near.any() and np.min(np.abs(d[near] - np.round(d[near]))) * spacing <= 0.3 * spacing)
    return keep


def on_local_comb(pos: np.ndarray, spacing: float, reach: float = 3.5, tol: float = 0.3) -> np.ndarray:
    """Candidates whose distances to their neighbours (within ``reach`` spacings, at least three of them)
    are mostly not whole multiples of the spacing (median residual > ``tol`` spacing) stand between two
    trees: a trellis pole or a branch labelled trunk, however many points it has."""
    keep = np.ones(len(pos), bool)
    for i in range(len(pos)):
        d = np.abs(pos - pos[i])
        nb = (d > 0.3 * spacing) & (d <= reach * spacing)
        if nb.sum() < 3:
            continue
        r = np.abs(d[nb] - np.maximum(1, np.round(d[nb] / spacing)) * spacing)
        keep[i] = float(np.median(r)) <= tol * spacing
    return keep


def row_tree_positions(
    trunk_s: np.ndarray, trunk_w: np.ndarray, veg_s: np.ndarray, veg_w: np.ndarray, spacing: float,
    s_lo: float, s_hi: float, tops: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:  # fmt: skip
    """Tree positions along one row: (s, source, trunk weight) — see the module docstring. ``tops``
    (crown tops along the row, :func:`crown_tops`) place trees that no trunk shows: a tree filled in by
    the spacing moves to a crown top within 0.35 spacing, and a row without trunks starts from them."""
    from scipy.signal import find_peaks

    lo = min(s_lo, float(trunk_s.min(initial=s_lo))) - spacing
    hi = max(s_hi, float(trunk_s.max(initial=s_hi))) + spacing
    prof, p0 = _profile(veg_s, veg_w, lo, hi)
    pos, wt, cnt = merge_candidates(trunk_s, trunk_w, spacing)
    keep = fits_comb(pos, wt, spacing) & on_local_comb(pos, spacing)
    pos, wt, cnt = pos[keep], wt[keep], cnt[keep]
    src = np.where(cnt > 1, "trunks_merged", "trunk").astype(object)
    if len(pos) == 0 and tops is not None and len(tops) >= 2:  # no trunk: the crowns' tops
        pos, wt = np.asarray(tops, float), np.zeros(len(tops))
        src = np.full(len(pos), "canopy", dtype=object)
    if len(pos) == 0:  # no trunk, no tops: canopy density peaks at the spacing
        pk, _ = find_peaks(prof, distance=max(1, int(0.7 * spacing / DENSITY_BIN)), height=0.2 * max(prof.max(), 1e-9))
        if len(pk) == 0:
            if prof.max() <= 0:
                return np.zeros(0), np.zeros(0, object), np.zeros(0)
            pk = np.array([int(np.argmax(prof))])
        pos = p0 + (pk + 0.5) * DENSITY_BIN
        wt = np.zeros(len(pos))
        src = np.full(len(pos), "canopy", dtype=object)
    # gaps of k spacings with tree matter in them: k-1 hidden trees
    new_s, new_src, new_w = [pos[:1]], [src[:1]], [wt[:1]]
    for a, b, sb, wb in zip(pos[:-1], pos[1:], src[1:], wt[1:]):
        k = int(np.round((b - a) / spacing))
        if k >= 2:
            fill = a + (b - a) * np.arange(1, k) / k
            fill = fill[_has_matter(prof, p0, fill)]
            new_s.append(fill)
            new_src.append(np.full(len(fill), "spacing", dtype=object))
            new_w.append(np.zeros(len(fill)))
        new_s.append(np.array([b]))
        new_src.append(np.array([sb], dtype=object))
        new_w.append(np.array([wb]))
    pos, src, wt = np.concatenate(new_s), np.concatenate(new_src), np.concatenate(new_w)
    # the row's ends: continue by the spacing while the tree matter does
    def snap(x: float) -> float:  # to a crown top near the spacing's guess: no drift along a long row end
        if tops is None or not len(tops):
            return x
        j = int(np.argmin(np.abs(tops - x)))
        return float(tops[j]) if abs(tops[j] - x) <= 0.35 * spacing else x

    ext_lo, ext_hi = [], []
    x = snap(pos[0] - spacing)
    while x >= s_lo - 0.25 * spacing and _has_matter(prof, p0, np.array([x]), 0.4)[0]:
        ext_lo.append(x)
        x = snap(x - spacing)
    x = snap(pos[-1] + spacing)
    while x <= s_hi + 0.25 * spacing and _has_matter(prof, p0, np.array([x]), 0.4)[0]:
        ext_hi.append(x)
        x = snap(x + spacing)
    pos = np.r_[ext_lo[::-1], pos, ext_hi]
    src = np.r_[np.full(len(ext_lo), "spacing", dtype=object), src, np.full(len(ext_hi), "spacing", dtype=object)]
    wt = np.r_[np.zeros(len(ext_lo)), wt, np.zeros(len(ext_hi))]
    if tops is not None and len(tops):
        for i in np.flatnonzero(src == "spacing"):
            pos[i] = snap(pos[i])
        order = np.argsort(pos, kind="stable")
        pos, src, wt = pos[order], src[order], wt[order]
    return pos, src, wt


def crown_tops(s: np.ndarray, top: np.ndarray, spacing: float, bin_m: float = VEG_VOXEL) -> np.ndarray:
    """Along-row positions of crown tops (a central leader is the tree's highest point): peaks of the
    row's height profile (highest point per bin, gaps bridged by their neighbours, smoothed over two
    bins), at least half a spacing apart and 5 cm above their surroundings."""
    from scipy.ndimage import gaussian_filter1d, maximum_filter1d
    from scipy.signal import find_peaks

    ok = np.isfinite(top)
    if ok.sum() < 10:
        return np.zeros(0)
    s, top = s[ok], top[ok]
    lo = float(s.min())
    b = ((s - lo) / bin_m).astype(np.int64)
    prof = np.full(int(b.max()) + 1, -np.inf)
    np.maximum.at(prof, b, top)
    fill = np.isfinite(prof)
    bridged = maximum_filter1d(np.where(fill, prof, -1e9), 3)
    prof = np.where(fill, prof, np.where(bridged > -1e9, bridged, float(prof[fill].min())))
    sm = gaussian_filter1d(prof, 2.0 * 0.05 / bin_m)
    pk, _ = find_peaks(sm, distance=max(1, int(0.5 * spacing / bin_m)), prominence=0.05)
    return lo + (pk + 0.5) * bin_m


def delineate(
    trunk_xy: np.ndarray, trunk_points: np.ndarray, veg_xy: np.ndarray, veg_w: np.ndarray | None = None,
    tree_spacing: float | None = None, row_spacing: float | None = None, max_across: float | None = None,
    veg_top: np.ndarray | None = None,
) -> Delineation:  # fmt: skip
    """Rows and tree positions from trunk instances (base XY, point counts) and tree matter positions
    (``veg_top``: the highest point per position, for the crowns' tops)."""
    trunk_xy = np.asarray(trunk_xy, dtype=np.float64).reshape(-1, 2)
    trunk_points = np.asarray(trunk_points, dtype=np.float64).reshape(-1)
    veg_xy = np.asarray(veg_xy, dtype=np.float64).reshape(-1, 2)
    veg_w = np.ones(len(veg_xy)) if veg_w is None else np.asarray(veg_w, dtype=np.float64)
    # trunks weigh in the row search as much as a metre of canopy: rows are where the trunks stand
    tw = np.full(len(trunk_xy), max(1.0, float(veg_w.sum()) / max(1, len(veg_xy))) * 50.0)
    found = find_rows(np.r_[veg_xy, trunk_xy], np.r_[veg_w, tw], row_spacing)
    model = merge_split_rows(found, trunk_xy)  # the two canopy arms of a V-trellis row are one row
    across = max_across or _max_across(model, veg_xy)
    # block-wide spacing: trunk gaps pooled over the rows, else the canopy's periodicity
    per_row = []
    gaps: list[np.ndarray] = []
    all_gaps: list[np.ndarray] = []  # between every merged candidate, weak ones too
    row_gaps: list[np.ndarray] = []
    vk, vs, vd = model.nearest(veg_xy)
    tk, ts, td = model.nearest(trunk_xy)
    td_signed = np.array([model.rows[k].local(trunk_xy[i : i + 1])[1][0] for i, k in enumerate(tk)]) if len(
        model.rows) else np.zeros(len(trunk_xy))  # fmt: skip
    for ri in range(len(model.rows)):
        tm = (tk == ri) & (td <= min(across, 0.75))
        vm = (vk == ri) & (vd <= across)
        per_row.append((tm, vm))
        g = np.zeros(0)
        if tm.sum() >= 2:
            pos, wt, _ = merge_candidates(ts[tm], trunk_points[tm], 0.3 / MERGE_FRACTION)
            g = np.diff(pos[strong(wt)])
            gaps.append(g)
            all_gaps.append(np.diff(pos))
        row_gaps.append(g)
    spacing = tree_spacing
    how = "given"
    if spacing is None:
        spacing, how = _reconcile_spacing(gaps, per_row, vs, veg_top, model, all_gaps)
    if spacing is None:
        cands = []
        for ri, line in enumerate(model.rows):
            vm = per_row[ri][1]
            if vm.sum() > 100:
                prof, _ = _profile(vs[vm], veg_w[vm], line.s_min, line.s_max)
                sp = spacing_from_profile(prof)
                if sp:
                    cands.append(sp)
        spacing = float(np.median(cands)) if cands else DEFAULT_SPACING
        how = "canopy periodicity" if cands else "default"
    rows, xys, ss, srcs, tps = [], [], [], [], []
    row_spacing_of = {}
    for ri, line in enumerate(model.rows):
        tm, vm = per_row[ri]
        sp = spacing
        if tree_spacing is None and len(row_gaps[ri]) >= 3:  # a row with enough trunks keeps its own spacing
            own = spacing_from_gaps(row_gaps[ri])
            sp = own if own and 0.7 * spacing <= own <= 1.4 * spacing else spacing
        top = None if veg_top is None else crown_tops(vs[vm], np.asarray(veg_top)[vm], sp)
        t_s, t_w = ts[tm], trunk_points[tm]
        n_strong = int(strong(merge_candidates(t_s, t_w, 0.3 / MERGE_FRACTION)[1]).sum()) if len(t_s) else 0
        if top is not None and len(top) >= 3 and n_strong < 0.6 * len(top) and _regular(top, sp):
            # trunks hidden (nadir views): the regular crown tops are the trees, stray "trunks" (poles,
            # branches between two trees) would shift the whole row by half a spacing
            t_s, t_w = np.zeros(0), np.zeros(0)
        pos, src, wt = row_tree_positions(t_s, t_w, vs[vm], veg_w[vm], sp, line.s_min, line.s_max, top)
        if len(pos) >= 2:
            row_spacing_of[line.row] = float(np.median(np.diff(pos)))
        rows.append(np.full(len(pos), line.row, np.int32))
        xys.append(_at_trunks(line, pos, src, ts[tm], td_signed[tm], trunk_points[tm], spacing))
        ss.append(pos)
        srcs.append(src)
        tps.append(wt)
    if rows:
        row = np.concatenate(rows)
        xy, s, src, tp = np.concatenate(xys), np.concatenate(ss), np.concatenate(srcs), np.concatenate(tps)
    else:
        row, xy, s, src, tp = np.zeros(0, np.int32), np.zeros((0, 2)), np.zeros(0), np.zeros(0, object), np.zeros(0)
    model.rows = [_with_trees(line, int((row == line.row).sum())) for line in model.rows]
    d = Delineation(model, np.arange(1, len(row) + 1, dtype=np.int64), row, xy, s, src, tp.astype(np.int64),
                    float(spacing), tree_spacing is not None, float(across),
                    {"tree_spacing_from": how, "row_tree_spacing": row_spacing_of,
                     **row_structure(found, np.r_[veg_xy, trunk_xy], np.r_[veg_w, tw])})  # fmt: skip
    return d


def _regular(tops: np.ndarray, spacing: float) -> bool:
    """Most gaps between neighbouring crown tops are whole multiples of the spacing (± 0.2 spacing)."""
    g = np.diff(np.sort(tops))
    k = np.maximum(1, np.round(g / spacing))
    return bool(np.mean(np.abs(g - k * spacing) <= 0.2 * spacing) >= 0.75) if len(g) else False


def _reconcile_spacing(gaps, per_row, vs, veg_top, model, all_gaps=None) -> tuple[float | None, str]:
    """Block spacing from the trunks' gaps or the crown tops' gaps: the tops when they are regular and
    the trunks are few (fewer than 0.6 strong trunks per crown top: nadir views hide trunks, so their
    gaps are multiples of the spacing), else the trunks. When the strong trunks' gaps do not pass the
    comb (too few of them to beat chance), the gaps between all trunk candidates (``all_gaps``, weak
    ones too) get the same test. Its spacing is taken only when one of the strong trunks' gaps is a
    single spacing of it: small trunks may fill in trees between strong ones, not split every strong
    gap (weak strays at the midpoints would otherwise pass the comb at half the spacing)."""
    tg = np.concatenate(gaps) if gaps else np.zeros(0)
    s_comb = comb_spacing(tg) if len(tg) else None
    ag = np.concatenate(all_gaps) if all_gaps else np.zeros(0)
    from_all = False
    if s_comb is None and len(ag) > len(tg):
        s_all = comb_spacing(ag)
        if s_all is not None and np.any(np.abs(tg - s_all) <= max(0.15 * s_all, 0.1)):
            s_comb, from_all = s_all, True
    # too few gaps for a comb to beat chance (3 trees: 2 gaps): their median, taken as whole multiples;
    # a single gap may span several trees, the canopy's periodicity decides then
    s_trunk = s_comb or (spacing_from_gaps(tg) if len(tg) >= 2 else None)
    n_tops, top_g = 0, []
    if veg_top is not None:
        for ri in range(len(model.rows)):
            vm = per_row[ri][1]
            t = crown_tops(vs[vm], np.asarray(veg_top)[vm], 0.8)
            n_tops += len(t)
            top_g.append(np.diff(t))
    cg = np.concatenate(top_g) if top_g else np.zeros(0)
    s_top = comb_spacing(cg) if len(cg) else None
    n_trunks = sum(len(g) + 1 for g in gaps)
    if s_top is not None and (s_trunk is None or n_trunks < 0.6 * n_tops):
        return s_top, "crown tops"
    if s_top is None and s_comb is None and len(cg):  # neither is regular alone: what explains most of both
        s_both = comb_spacing(np.r_[tg, cg], min_fit=0.6)
        if s_both is not None:
            return s_both, "trunk gaps and crown tops"
    if s_top is not None and s_trunk is not None:
        r = s_trunk / s_top
        both = np.r_[tg, cg]
        if abs(r - round(r)) > 0.2 and _fit(both, s_top) > _fit(both, s_trunk):
            return s_top, "crown tops"  # the trunks' gaps fit no multiple of the regular crowns
    return s_trunk, "all trunk candidates' gaps" if from_all else "trunk gaps"


def _fit(gaps: np.ndarray, spacing: float) -> float:
    g = gaps[(gaps >= 0.3) & (gaps <= 12.0)]
    if not len(g):
        return 0.0
    k = np.maximum(1, np.round(g / spacing))
    return float(np.mean(np.abs(g - k * spacing) <= max(0.15 * spacing, 0.1)))


def _at_trunks(line: RowLine, pos: np.ndarray, src: np.ndarray, ts: np.ndarray, td: np.ndarray, tw: np.ndarray,
               spacing: float) -> np.ndarray:  # fmt: skip
    """XY of tree positions: on the row's curve, moved across it to where their trunks stand."""
    xy = line.xy_at(pos)
    for i in np.flatnonzero((src == "trunk") | (src == "trunks_merged")):
        m = np.abs(ts - pos[i]) <= 0.3 * spacing
        if m.any():
            xy[i] += float(np.average(td[m], weights=tw[m] + 1e-9)) * line.normal
    return xy


def _max_across(model: RowModel, veg_xy: np.ndarray) -> float:
    """How far across its row a tree's fruit may hang: 1.25 × the 98th percentile of the tree matter's
    distance from the row curves (at least 1 m), at most 0.45 row spacings (3 m for a single row)."""
    cap = 0.45 * model.row_spacing if model.row_spacing else 3.0
    if len(veg_xy) == 0 or not model.rows:
        return float(min(cap, 1.5))
    _, _, d = model.nearest(veg_xy)
    d = d[d <= cap]
    wide = 1.25 * float(np.percentile(d, 98)) if len(d) else 1.0
    return float(min(cap, max(1.0, wide)))


def _with_trees(line: RowLine, n: int) -> RowLine:
    from dataclasses import replace

    return replace(line, trees=n)


def delineate_from_map(
    map_xy: np.ndarray, map_ids: np.ndarray, veg_xy: np.ndarray, row_spacing: float | None = None,
    max_across: float | None = None,
) -> Delineation:  # fmt: skip
    """Trees fixed by a grower's map (local XY, IDs): rows through the mapped trees, cells between them."""
    map_xy = np.asarray(map_xy, dtype=np.float64).reshape(-1, 2)
    model = find_rows(map_xy, None, row_spacing, min_spacing=1.0)
    k, s, dist = model.nearest(map_xy)
    rows_num = np.array([model.rows[i].row for i in k], np.int32) if len(model.rows) else np.zeros(0, np.int32)
    gaps = []
    for line in model.rows:
        m = rows_num == line.row
        if m.sum() >= 2:
            gaps.append(np.diff(np.sort(s[m])))
    spacing = spacing_from_gaps(np.concatenate(gaps)) if gaps else None
    spacing = spacing or DEFAULT_SPACING
    across = max_across or _max_across(model, veg_xy)
    # along the row the map positions are the trees; the rows' extents cover them
    from dataclasses import replace

    model.rows = [replace(line, s_min=float(min(line.s_min, s[rows_num == line.row].min(initial=line.s_min))),
                          s_max=float(max(line.s_max, s[rows_num == line.row].max(initial=line.s_max))),
                          trees=int((rows_num == line.row).sum())) for line in model.rows]  # fmt: skip
    return Delineation(model, np.asarray(map_ids, np.int64), rows_num, map_xy, s,
                       np.full(len(map_xy), "map", dtype=object), np.zeros(len(map_xy), np.int64),
                       float(spacing), False, float(across), {"tree_spacing_from": "tree map"})  # fmt: skip


# ============================================================================ tree maps
def read_tree_map(path, cloud_lo: np.ndarray, cloud_hi: np.ndarray) -> tuple[np.ndarray, np.ndarray, bool]:
    """A grower's tree map: CSV ``x,y[,tree_id]`` (cloud coordinates) or GeoJSON points (``tree_id``
    property optional). Returns (absolute XY (n, 2), IDs, whether the file gave the IDs).

    Bad maps are one line: missing/unreadable, no points, non-numeric or non-finite coordinates,
    duplicate or non-positive IDs, no tree within the cloud's XY bounds (± 2 m)."""
    import json
    from pathlib import Path

    p = Path(path)
    hint = "a tree map is a CSV with columns x,y[,tree_id] or GeoJSON points, in the cloud's coordinates"
    if not p.is_file():
        raise InputError(f"tree map {p} does not exist", hint)
    ids = None
    if p.suffix.lower() in (".geojson", ".json"):
        try:
            doc = json.loads(p.read_text())
            feats = doc["features"] if doc.get("type") == "FeatureCollection" else [doc]
            xy, idl = [], []
            for f in feats:
                g = f.get("geometry") or {}
                if g.get("type") != "Point":
                    raise InputError(f"tree map {p}: a feature is a {g.get('type')}, not a Point", hint)
                xy.append([float(g["coordinates"][0]), float(g["coordinates"][1])])
                idl.append((f.get("properties") or {}).get("tree_id"))
        except (ValueError, KeyError, TypeError, AttributeError) as exc:
            raise InputError(f"tree map {p} is not valid GeoJSON ({type(exc).__name__}: {exc})", hint) from None
        xy = np.array(xy, dtype=np.float64).reshape(-1, 2)
        if any(v is not None for v in idl):
            if any(v is None for v in idl):
                raise InputError(f"tree map {p}: some points have a tree_id and some do not", hint)
            ids = idl
    else:
        import pandas as pd

        try:
            df = pd.read_csv(p)
        except Exception as exc:  # pandas raises many parser errors; all mean the same to a user
            raise InputError(f"tree map {p} cannot be read as CSV ({type(exc).__name__})", hint) from None
        cols = {c.strip().lower(): c for c in df.columns}
        if "x" not in cols or "y" not in cols:
            raise InputError(f"tree map {p} has no x and y columns (found: {', '.join(map(str, df.columns))})", hint)
        try:
            xy = df[[cols["x"], cols["y"]]].astype(np.float64).to_numpy()
        except (ValueError, TypeError):
            raise InputError(f"tree map {p}: x/y are not all numbers", hint) from None
        if "tree_id" in cols:
            ids = df[cols["tree_id"]].tolist()
    if len(xy) == 0:
        raise InputError(f"tree map {p} has no trees", hint)
    if not np.all(np.isfinite(xy)):
        raise InputError(f"tree map {p}: x/y are not all finite numbers", hint)
    given = ids is not None
    if given:
        try:
            arr = np.array([int(v) for v in ids], dtype=np.int64)
            if not np.all(np.array([float(v) for v in ids]) == arr):
                raise ValueError
        except (ValueError, TypeError):
            raise InputError(f"tree map {p}: tree_id values must be whole numbers", hint) from None
        if np.any(arr <= 0):
            raise InputError(f"tree map {p}: tree_id values must be positive", hint)
        u, c = np.unique(arr, return_counts=True)
        if np.any(c > 1):
            raise InputError(f"tree map {p}: duplicate tree_id {', '.join(map(str, u[c > 1][:5]))}", hint)
    else:
        arr = np.arange(1, len(xy) + 1, dtype=np.int64)
    lo, hi = np.asarray(cloud_lo)[:2] - 2.0, np.asarray(cloud_hi)[:2] + 2.0
    inside = np.all((xy >= lo) & (xy <= hi), axis=1)
    if not inside.any():
        raise InputError(
            f"tree map {p}: none of its {len(xy)} trees lies within the cloud's XY bounds "
            f"({lo[0] + 2:.1f}..{hi[0] - 2:.1f}, {lo[1] + 2:.1f}..{hi[1] - 2:.1f})",
            "the map must use the cloud's coordinates (same CRS, no local offset)",
        )
    return xy[inside], arr[inside], given


# ============================================================================ the stitched cloud
BASE_BAND = 0.05  # m, a trunk's base: centroid of its points within this of its 2nd z percentile
GROUND_CELL = 0.5  # m, ground height cells (mean z of the ground points in each)
TRUNK_BASE_MAX = 1.0  # m above the ground: a trunk-labelled piece starting higher is no tree's base
_CELL_BIAS, _CELL_SPAN = 1 << 30, 1 << 31  # ground cell (i, j) -> one int64 key (clouds up to 5e8 m across)


@dataclass
class CloudTrees:
    """What :func:`delineate_cloud` found: the delineation and the tree of every instance."""

    delineation: Delineation
    instance_tree: dict[int, tuple[int, float, float, int]]  # instance id → (tree, p, border m, other tree)
    base_z: np.ndarray  # (t,) absolute trunk base z per tree (NaN without a trunk)


def _voxel_top(ij: np.ndarray, z: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(unique voxel XY indices, points per voxel, highest z per voxel) of one chunk."""
    u, inv, c = np.unique(ij, axis=0, return_inverse=True, return_counts=True)
    top = np.full(len(u), -np.inf)
    np.maximum.at(top, inv.reshape(-1), z)
    return u, c.astype(np.float64), top


def _instance_groups(inst: np.ndarray) -> tuple[np.ndarray, list[np.ndarray]]:
    order = np.argsort(inst, kind="stable")
    u, start = np.unique(inst[order], return_index=True)
    return u, np.split(order, start[1:])


def _tree_matter(semantic, instance, xyz, n: int, chunk: int):
    """(frame, rows of fruit and trunk instance points, canopy voxel tops per chunk, ground cells per
    chunk: (cell keys, z sum, point count) of the ground points per GROUND_CELL; a key packs the cell's
    (i, j) into one int64), read in chunks."""
    from orchard_yield.labels import APPLE, CANOPY, GROUND, TRUNK

    sel_idx, vox, ground = [], [], []
    frame = None
    for s in range(0, n, chunk):
        e = min(n, s + chunk)
        sem = np.asarray(semantic[s:e])
        x = np.asarray(xyz[s:e])
        ok = np.all(np.isfinite(x), axis=1)
        if frame is None and ok.any():
            frame = np.floor(x[ok][0, :2])
        th = ok & np.isin(sem, (APPLE, TRUNK)) & (np.asarray(instance[s:e]) > 0)
        sel_idx.append(np.flatnonzero(th) + s)
        cm = ok & (sem == CANOPY)
        if cm.any():
            vox.append(_voxel_top(np.floor((x[cm, :2] - frame) / VEG_VOXEL).astype(np.int64), x[cm, 2]))
        gm = ok & (sem == GROUND)
        if gm.any():  # one int64 key per cell: a 1-D unique is several times faster than unique(axis=0)
            ij = np.floor((x[gm, :2] - frame) / GROUND_CELL).astype(np.int64) + _CELL_BIAS
            u, inv = np.unique(ij[:, 0] * _CELL_SPAN + ij[:, 1], return_inverse=True)
            inv = inv.reshape(-1)
            ground.append((u, np.bincount(inv, weights=x[gm, 2], minlength=len(u)),
                           np.bincount(inv, minlength=len(u)).astype(np.float64)))  # fmt: skip
    frame = np.zeros(2) if frame is None else frame
    return frame, (np.concatenate(sel_idx) if sel_idx else np.zeros(0, np.int64)), vox, ground


def _ground_height(ground: list, xy: np.ndarray, reach: float = 2.0) -> np.ndarray:
    """Ground z under each local ``xy``: the median of the mean ground z of the (up to) 4 nearest ground
    cells within ``reach`` metres (a trunk's own cell often has no ground points under its crown). NaN
    where no ground cell is that near (no ground class, the edge of a scan)."""
    xy = np.asarray(xy, float).reshape(-1, 2)
    if not ground or not len(xy):
        return np.full(len(xy), np.nan)
    from scipy.spatial import cKDTree

    u, inv = np.unique(np.concatenate([g[0] for g in ground]), return_inverse=True)
    inv = inv.reshape(-1)
    zs = np.bincount(inv, weights=np.concatenate([g[1] for g in ground]), minlength=len(u))
    cnt = np.bincount(inv, weights=np.concatenate([g[2] for g in ground]), minlength=len(u))
    ij = np.stack([u // _CELL_SPAN, u % _CELL_SPAN], axis=1) - _CELL_BIAS
    k = min(4, len(u))
    _, nn = cKDTree((ij + 0.5) * GROUND_CELL).query(xy, k=k, distance_upper_bound=reach)
    z = np.r_[zs / cnt, np.nan][np.asarray(nn).reshape(len(xy), k)]  # index len(u): none within reach
    out = np.full(len(xy), np.nan)
    found = np.isfinite(z).any(axis=1)
    out[found] = np.nanmedian(z[found], axis=1)
    return out


def _vegetation(vox: list, apple_xy: np.ndarray):
    """(xy, weight, top) of the tree matter: canopy voxels and every fruit (a canopy voxel's worth each)."""
    if vox:
        ij = np.concatenate([v[0] for v in vox])
        u, inv = np.unique(ij, axis=0, return_inverse=True)
        inv = inv.reshape(-1)
        veg_w = np.bincount(inv, weights=np.concatenate([v[1] for v in vox]), minlength=len(u))
        veg_top = np.full(len(u), -np.inf)
        np.maximum.at(veg_top, inv, np.concatenate([v[2] for v in vox]))
        veg_xy = (u + 0.5) * VEG_VOXEL
    else:
        veg_xy, veg_w, veg_top = np.zeros((0, 2)), np.zeros(0), np.zeros(0)
    veg_xy = np.r_[veg_xy, apple_xy]
    veg_w = np.r_[veg_w, np.full(len(apple_xy), float(np.median(veg_w)) if len(veg_w) else 1.0)]
    veg_top = np.r_[veg_top, np.full(len(apple_xy), -np.inf)]
    return veg_xy, veg_w, veg_top


def delineate_cloud(
    semantic, instance, xyz, n: int, chunk: int = 2_000_000, tree_spacing: float | None = None,
    row_spacing: float | None = None, tree_map: tuple[np.ndarray, np.ndarray] | None = None,
    learnt_tree=None, vote_below: float = 0.8,
) -> CloudTrees:  # fmt: skip
    """Delineate the trees of a stitched labeled cloud (per-point arrays or memmaps of ``n``).

    ``tree_map`` is (absolute XY, IDs) from :func:`read_tree_map`. ``learnt_tree`` (per point, the
    network's stitched tree clusters) votes for fruit near a cell border (:func:`vote`). Reads the
    arrays in chunks: memory is the fruit and trunk points plus one canopy voxel per 10 cm."""
    from orchard_yield.labels import APPLE, TRUNK

    frame, idx, vox, ground = _tree_matter(semantic, instance, xyz, n, chunk)
    p_xyz = np.asarray(xyz[idx]) if len(idx) else np.zeros((0, 3))
    p_sem = np.asarray(semantic[idx]) if len(idx) else np.zeros(0, np.int32)
    p_inst = np.asarray(instance[idx]).astype(np.int64) if len(idx) else np.zeros(0, np.int64)
    p_learnt = np.asarray(learnt_tree[idx]).astype(np.int64) if learnt_tree is not None and len(idx) else None
    ids, groups = _instance_groups(p_inst) if len(idx) else (np.zeros(0, np.int64), [])
    apple_learnt = []
    trunk_xy, trunk_n, trunk_z, trunk_ids, apple_xy, apple_ids = [], [], [], [], [], []
    for iid, g in zip(ids.tolist(), groups):
        pts = p_xyz[g]
        if (p_sem[g] == TRUNK).sum() > (p_sem[g] == APPLE).sum():
            z = pts[:, 2]
            low = pts[z <= np.percentile(z, 2) + BASE_BAND]
            trunk_xy.append(low[:, :2].mean(axis=0) - frame)
            trunk_z.append(float(low[:, 2].mean()))
            trunk_n.append(len(g))
            trunk_ids.append(iid)
        else:
            apple_xy.append(pts[:, :2].mean(axis=0) - frame)
            apple_ids.append(iid)
            if p_learnt is not None:
                lt = p_learnt[g][p_learnt[g] > 0]
                apple_learnt.append(int(np.bincount(lt).argmax()) if len(lt) else 0)
    trunk_xy = np.array(trunk_xy).reshape(-1, 2)
    apple_xy = np.array(apple_xy).reshape(-1, 2)
    veg_xy, veg_w, veg_top = _vegetation(vox, apple_xy)
    base_h = np.asarray(trunk_z) - _ground_height(ground, trunk_xy)
    rooted = ~(base_h > TRUNK_BASE_MAX)  # NaN (no ground found) keeps the candidate
    if tree_map is not None:
        d = delineate_from_map(tree_map[0] - frame, tree_map[1], veg_xy, row_spacing)
    else:
        d = delineate(trunk_xy[rooted], np.array(trunk_n)[rooted], veg_xy, veg_w, tree_spacing, row_spacing,
                      veg_top=veg_top)  # fmt: skip
    d.frame = frame
    # trunks and fruit → trees
    inst_tree: dict[int, tuple[int, float, float, int]] = {}
    for xy, iids in ((trunk_xy, trunk_ids), (apple_xy, apple_ids)):
        tid, p, bd, other = d.assign(xy)
        if iids is apple_ids and p_learnt is not None and len(iids):
            tid, p, other = vote(tid, p, other, np.array(apple_learnt), vote_below)
        for k, iid in enumerate(iids):
            inst_tree[int(iid)] = (int(tid[k]), float(p[k]), float(bd[k]), int(other[k]))
    base_z = np.full(d.n, np.nan)
    if len(trunk_xy):
        tid, _, _, _ = d.assign(trunk_xy)
        pos = {int(t): i for i, t in enumerate(d.tree_id)}
        best = np.full((d.n, 2), -np.inf)  # per tree: (on the ground, points) of the piece giving base_z
        for k, t in enumerate(tid):  # the heaviest piece on the ground gives the base (else the heaviest)
            if t > 0:
                i = pos[int(t)]
                key = (float(rooted[k]), float(trunk_n[k]))
                if key > tuple(best[i]):
                    best[i], base_z[i] = key, trunk_z[k]
        counts = np.bincount([pos[int(t)] for t in tid if t > 0], weights=[trunk_n[k] for k, t in enumerate(tid)
                             if t > 0], minlength=d.n) if (tid > 0).any() else np.zeros(d.n)  # fmt: skip
        d.trunk_points = counts.astype(np.int64)
    return CloudTrees(d, inst_tree, base_z)


def vote(tid: np.ndarray, p: np.ndarray, other: np.ndarray, learnt: np.ndarray, below: float = 0.8):
    """The network's tree clusters as a vote for fruit near a cell border (p < ``below``).

    A learnt cluster speaks for the delineated tree that most of its confident fruit (p ≥ ``below``)
    are on. An uncertain fruit whose cluster speaks for the tree across its border moves there; its
    confidence becomes the cluster's agreement (the fraction of its confident fruit on that tree),
    and the tree it left becomes ``other``. Fruit without a cluster, or clusters without confident
    fruit, keep the partition's answer."""
    tid, p, other = tid.copy(), p.copy(), other.copy()
    conf = (p >= below) & (learnt > 0) & (tid > 0)
    if not conf.any():
        return tid, p, other
    pairs, cnt = np.unique(np.stack([learnt[conf], tid[conf]], 1), axis=0, return_counts=True)
    best: dict[int, tuple[int, int, int]] = {}  # cluster → (tree, votes, total)
    for (c, t), k in zip(pairs.tolist(), cnt.tolist()):
        b = best.get(c, (0, 0, 0))
        best[c] = (t, k, b[2] + k) if k > b[1] else (b[0], b[1], b[2] + k)
    for i in np.flatnonzero(~conf & (learnt > 0) & (tid > 0) & (other > 0)):
        b = best.get(int(learnt[i]))
        if b and b[0] == other[i] and b[1] / b[2] > 0.5:
            tid[i], other[i] = other[i], tid[i]
            p[i] = max(0.5, b[1] / b[2])
    return tid, p, other


def write_tree_field(tree_out, semantic, instance, n: int, instance_tree: dict, chunk: int = 2_000_000) -> None:
    """Set the per-point ``tree`` field from the delineation: an instance's tree on its fruit and trunk
    points, 0 elsewhere (as in HOPS: tree instances are trunks and their fruit)."""
    from orchard_yield.labels import APPLE, TRUNK

    if instance_tree:
        keys = np.array(sorted(instance_tree), dtype=np.int64)
        vals = np.array([instance_tree[k][0] for k in keys.tolist()], dtype=np.int32)
    else:
        keys, vals = np.zeros(0, np.int64), np.zeros(0, np.int32)
    for s in range(0, n, chunk):
        e = min(n, s + chunk)
        inst = np.asarray(instance[s:e]).astype(np.int64)
        th = np.isin(np.asarray(semantic[s:e]), (APPLE, TRUNK)) & (inst > 0)
        t = np.zeros(e - s, np.int32)
        if len(keys) and th.any():
            j = np.clip(np.searchsorted(keys, inst[th]), 0, len(keys) - 1)
            hit = keys[j] == inst[th]
            tt = np.zeros(int(th.sum()), np.int32)
            tt[hit] = vals[j[hit]]
            t[th] = tt
        tree_out[s:e] = t
