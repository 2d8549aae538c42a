"""Orchard rows from the segmented cloud: direction, row lines (gently curved), inter-row spacing.

Input is any set of XY positions of tree matter (canopy, fruit and trunk points, or the trunk
positions alone), optionally weighted. An orchard block shares one row direction: projected
onto the row normal, tree matter piles up in one narrow peak per row, while along the rows it is
spread out. The direction is therefore the angle whose across-row profile is most concentrated
(sum of squared histogram bins, searched over 180° and refined); rows are the peaks of that
profile at least ``min_spacing`` apart; each row then gets a low-order polynomial of its
across-row offset against the along-row coordinate (curved rows), fitted with trimming and
refined by reassigning points twice. This handles one row, many rows, missing trees, headlands
(the profile ignores where along the row a tree stands) and curvature up to a few row widths
over the row's length. Rows are numbered 1.. by their offset across the row direction."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

PROFILE_BIN = 0.1  # m, across-row histogram bin
MAX_SAMPLES = 60_000  # positions used for the direction search (a deterministic stride)
# A block does not stand in rows when its tree matter fills the row bands evenly and leaves no alley
# open (row_structure): measured (docs/trees.md, "Clouds that are not orchards") on synthetic orchard
# blocks of every sensor and form (in_rows 0.70-1.00, open_alleys 0.07-0.78, never both low) and on the
# real forest clouds of ../shared/data (in_rows 0.50-0.62 and open_alleys 0.00-0.15)
IN_ROWS_MIN, OPEN_ALLEYS_MIN = 0.66, 0.2
ALLEY_BIN = 0.2  # m
SPLIT_ROW_GAP = 2.5  # m: row lines closer than this may be the two arms of one V-trellis row (merge_split_rows)
SPLIT_ROW_TRUNKS = 3  # trunk candidates between two lines, at least, to join them
DEGREE_LENGTH = 15.0  # m of row per polynomial degree of a row's curve (a straight line below 15 m)


@dataclass(frozen=True)
class RowLine:
    """A row: ``offset(s) = Σ coef[k]·s^k`` across the row at along-row coordinate ``s = xy·u``."""

    row: int  # 1-based, ordered by offset across the row direction
    direction: np.ndarray  # (2,) unit vector along the rows (shared by the block)
    coef: np.ndarray  # polynomial coefficients (lowest order first) of the across offset (xy·normal)
    s_min: float  # along-row extent of the row's tree matter
    s_max: float
    weight: float = 0.0  # tree matter (weighted positions) assigned to the row
    trees: int = 0  # filled in by the delineation

    @property
    def normal(self) -> np.ndarray:
        return np.array([-self.direction[1], self.direction[0]])

    def offset_at(self, s: np.ndarray) -> np.ndarray:
        return np.polynomial.polynomial.polyval(np.asarray(s, dtype=np.float64), self.coef)

    def local(self, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(along-row s, signed across-row distance from the row's curve) of positions ``xy`` (n, 2)."""
        xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
        s = xy @ self.direction
        return s, xy @ self.normal - self.offset_at(s)

    def xy_at(self, s: np.ndarray) -> np.ndarray:
        """Positions on the row's curve at along-row coordinates ``s``."""
        s = np.asarray(s, dtype=np.float64).reshape(-1)
        return s[:, None] * self.direction + self.offset_at(s)[:, None] * self.normal

    @property
    def point(self) -> np.ndarray:
        """The middle of the row (on its curve)."""
        return self.xy_at(np.array([(self.s_min + self.s_max) / 2]))[0]


@dataclass
class RowModel:
    """The rows of a block and what was estimated about them."""

    rows: list[RowLine]
    direction: np.ndarray
    row_spacing: float | None  # median distance between neighbouring rows (None with one row)
    row_spacing_given: bool = False
    extra: dict = field(default_factory=dict)

    def nearest(self, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(row index into ``rows`` or -1, along-row s, across distance) of each position."""
        xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
        n = len(xy)
        if not self.rows or n == 0:
            return np.full(n, -1, np.int64), np.zeros(n), np.full(n, np.inf)
        loc = [r.local(xy) for r in self.rows]
        dist = np.stack([np.abs(d) for _, d in loc], axis=1)
        k = np.argmin(dist, axis=1)
        s = np.stack([s for s, _ in loc], axis=1)[np.arange(n), k]
        return k.astype(np.int64), s, dist[np.arange(n), k]


def merge_split_rows(model: RowModel, trunk_xy: np.ndarray, max_gap: float = SPLIT_ROW_GAP) -> RowModel:
    """Join neighbouring row lines less than ``max_gap`` apart whose trunks stand on one line between them:
    the two arms of a V-trellis row (leaders leaning across the row to alternate sides) make two canopy
    peaks, one each side of the trunks (not always at equal distances: the near arms of a side view weigh
    more). The joined line runs through the trunks. A double row (two planted lines) has its trunks on both
    lines and stays two rows. Needs at least ``SPLIT_ROW_TRUNKS`` trunk candidates between the lines, and
    one per 4 m of their common length (nadir views without trunks keep what the canopy says), standing
    within 30 cm of each other across the row (quartiles; stray candidates in an alley spread wider);
    skipped when the row spacing is given. Not handled: arms so far apart that the trunks make a third
    line between them. Rows are renumbered."""
    rows = sorted(model.rows, key=lambda r: float(r.point @ r.normal))
    trunk_xy = np.asarray(trunk_xy, dtype=np.float64).reshape(-1, 2)
    if len(rows) < 2 or len(trunk_xy) < SPLIT_ROW_TRUNKS or model.row_spacing_given:
        return model
    out = [rows[0]]
    joined = 0
    for r in rows[1:]:
        a = out[-1]
        s_t = trunk_xy @ a.direction
        off_a = trunk_xy @ a.normal - a.offset_at(s_t)
        gap_t = off_a - (trunk_xy @ r.normal - r.offset_at(s_t))  # the lines' distance at each trunk (> 0)
        lo, hi = max(a.s_min, r.s_min), min(a.s_max, r.s_max)
        both = (s_t >= lo) & (s_t <= hi) & (gap_t > 0) & (gap_t < max_gap)
        t = np.full(len(s_t), np.nan)
        t[both] = off_a[both] / gap_t[both]  # 0 on line a, 1 on line b
        inside = both & (t > -0.5) & (t < 1.5)
        if inside.sum() >= max(SPLIT_ROW_TRUNKS, (hi - lo) / 4.0):
            ti = t[inside]
            # unweighted: a heavy line of near-side trunks must not hide the far line of a double row
            q25, q50, q75 = np.quantile(ti, [0.25, 0.5, 0.75])
            gap = float(np.median(gap_t[inside]))
            far = int((np.abs(ti - q50) > 0.6).sum())  # trunks about one gap away: the other line of a double row
            spread = q75 - q25
            if (spread < 0.35 and spread * gap < 0.3 and 0.1 < q50 < 0.9 and min(q50, 1 - q50) * gap >= 0.15
                    and far < max(2, 0.15 * len(ti))):  # fmt: skip
                out[-1] = RowLine(a.row, a.direction, _through_trunks(a, r, q50, lo, hi), min(a.s_min, r.s_min),
                                  max(a.s_max, r.s_max), a.weight + r.weight)  # fmt: skip
                joined += 1
                continue
        out.append(r)
    if not joined:
        return model
    lines = [RowLine(i + 1, r.direction, r.coef, r.s_min, r.s_max, r.weight) for i, r in enumerate(out)]
    mids = [float(r.point @ r.normal) for r in lines]
    est = float(np.median(np.diff(mids))) if len(mids) > 1 else None
    return RowModel(lines, model.direction, est, False, {**model.extra, "row_spacing_estimated": est,
                                                          "split_rows_joined": joined})  # fmt: skip


def _through_trunks(a: RowLine, b: RowLine, q: float, lo: float, hi: float) -> np.ndarray:
    """The curve a fraction ``q`` of the way from line ``a`` to line ``b``: exact over their common extent
    [lo, hi]; beyond it, the line that reaches there shifted by the gap at the common end (a short arm's
    polynomial is not extrapolated), refitted with the degree ``find_rows`` gives that length."""
    s0, s1 = min(a.s_min, b.s_min), max(a.s_max, b.s_max)
    s = np.linspace(s0, s1, max(8, int((s1 - s0) / 0.25) + 1))
    g = b.offset_at(np.clip(s, lo, hi)) - a.offset_at(np.clip(s, lo, hi))
    on_a = (s >= a.s_min) & (s <= a.s_max)
    y = np.where(on_a, a.offset_at(s) + q * g, b.offset_at(s) - (1 - q) * g)
    degree = _degree(s1 - s0)
    return np.polynomial.Polynomial.fit(s, y, degree).convert().coef if degree else np.array([float(np.mean(y))])


def row_structure(model: RowModel, xy: np.ndarray, weights: np.ndarray | None = None) -> dict:
    """How much the tree matter at ``xy`` looks like an orchard's rows, two ways, on the row lines as
    found (``model`` before :func:`merge_split_rows`: the arms of a V-trellis are where its matter is).
    Both None with fewer than 3 lines (one or two rows, or one V-trellis row, say nothing about a layout):

    - ``in_rows``: the share of its weight within a quarter of the row spacing of its row's curve (the
      inner half of each row's band): about 0.5 for matter spread evenly, as in a forest; near 1 in an
      orchard, lower where wide crowns or the arms of V-trellises spread across the band;
    - ``open_alleys``: the share of the across-row profile between the outermost rows (0.2 m bins,
      offsets taken from the middle row's curve) holding less than a tenth of the profile's 90th
      percentile: about (row spacing - crown width) / row spacing in an orchard, near 0 in a forest
      whose crowns fill the space between its "rows"."""
    out: dict = {"in_rows": None, "open_alleys": None}
    if len(model.rows) < 3 or not model.row_spacing:
        return out
    xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
    w = np.ones(len(xy)) if weights is None else np.asarray(weights, dtype=np.float64).reshape(-1)
    xy, w = _subsample(xy, w, MAX_SAMPLES)
    if not len(xy) or w.sum() <= 0:
        return out
    _, _, dist = model.nearest(xy)
    out["in_rows"] = float(w[dist <= 0.25 * model.row_spacing].sum() / w.sum())
    mid = model.rows[len(model.rows) // 2]
    s = xy @ model.direction
    bend = mid.offset_at(s) - mid.offset_at(np.array([(mid.s_min + mid.s_max) / 2]))[0]
    off = xy @ mid.normal - bend
    centres = np.sort([float(r.point @ r.normal) for r in model.rows])
    lo, hi = centres[0], centres[-1]
    m = (off >= lo) & (off <= hi)
    nbin = int((hi - lo) / ALLEY_BIN) + 1
    prof = np.bincount(np.minimum(((off[m] - lo) / ALLEY_BIN).astype(np.int64), nbin - 1), weights=w[m], minlength=nbin)
    ref = float(np.percentile(prof, 90))
    out["open_alleys"] = float(np.mean(prof < 0.1 * ref)) if ref > 0 else None
    return out


def stands_in_rows(structure: dict) -> bool | None:
    """Whether a :func:`row_structure` looks like an orchard's rows (None: too few rows to tell). Not rows
    only when both measures say so: wide crowns lower one or the other, a forest both."""
    v, o = structure.get("in_rows"), structure.get("open_alleys")
    if v is None or o is None:
        return None
    return not (v < IN_ROWS_MIN and o < OPEN_ALLEYS_MIN)


def layout_note(structure: dict) -> str | None:
    """The one line for a block whose tree matter does not stand in rows (a :func:`row_structure` dict;
    segment prints it, count's summary and the report carry it), or None. Shares are rounded down, so
    that a value just under its threshold never reads as the threshold."""
    if stands_in_rows(structure) is not False:
        return None
    v, o = math.floor(100 * structure["in_rows"]), math.floor(100 * structure["open_alleys"])
    return (f"the trees do not stand in rows: {v} % of the tree matter lies within a quarter row spacing of a "
            f"row line and {o} % of the block's width is open alley (an orchard has at least "
            f"{100 * IN_ROWS_MIN:.0f} % or {100 * OPEN_ALLEYS_MIN:.0f} %); this does not look like an orchard "
            f"and its per-tree numbers assume one. If it is an orchard, give its trees with --tree-map")  # fmt: skip


def _degree(length: float, max_degree: int = 3) -> int:
    """The polynomial degree of a row's curve over ``length`` m of row."""
    return int(min(max_degree, length // DEGREE_LENGTH))


def _subsample(xy: np.ndarray, w: np.ndarray, limit: int) -> tuple[np.ndarray, np.ndarray]:
    if len(xy) <= limit:
        return xy, w
    step = int(np.ceil(len(xy) / limit))
    return xy[::step], w[::step] * step


def _concentration(proj: np.ndarray, w: np.ndarray) -> float:
    b = np.floor((proj - proj.min()) / PROFILE_BIN).astype(np.int64)
    c = np.bincount(b, weights=w)
    return float((c**2).sum())


def row_direction(xy: np.ndarray, weights: np.ndarray | None = None) -> np.ndarray:
    """Unit XY vector along the rows: the direction whose across-row profile is most concentrated.

    Canonical sign (pointing to +x, or +y when along y) so that numbering is stable."""
    xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
    if len(xy) < 2:
        return np.array([1.0, 0.0])
    w = np.ones(len(xy)) if weights is None else np.asarray(weights, dtype=np.float64)
    xy, w = _subsample(xy - xy.mean(axis=0), w, MAX_SAMPLES)

    def score(theta: float) -> float:
        normal = np.array([-np.sin(theta), np.cos(theta)])
        return _concentration(xy @ normal, w)

    coarse = np.radians(np.arange(0.0, 180.0, 1.0))
    best = coarse[int(np.argmax([score(t) for t in coarse]))]
    fine = best + np.radians(np.arange(-1.0, 1.01, 0.1))
    theta = fine[int(np.argmax([score(t) for t in fine]))]
    u = np.array([np.cos(theta), np.sin(theta)])
    if u[0] < -1e-9 or (abs(u[0]) <= 1e-9 and u[1] < 0):
        u = -u
    return u


def _profile_peaks(off: np.ndarray, w: np.ndarray, min_spacing: float) -> np.ndarray:
    """Across-row offsets of the rows: peaks of the smoothed weighted profile."""
    from scipy.ndimage import gaussian_filter1d
    from scipy.signal import find_peaks

    lo = off.min() - 1.0
    b = np.floor((off - lo) / PROFILE_BIN).astype(np.int64)
    prof = np.bincount(b, weights=w, minlength=int(b.max()) + 12)
    sm = gaussian_filter1d(prof, sigma=max(1.0, 0.25 / PROFILE_BIN), mode="constant")
    dist = max(1, int(round(min_spacing / PROFILE_BIN)))
    peaks, _ = find_peaks(sm, distance=dist, height=0.12 * sm.max(), prominence=0.1 * sm.max())
    if len(peaks) == 0:
        peaks = np.array([int(np.argmax(sm))])
    return lo + (peaks + 0.5) * PROFILE_BIN


def _fit_offset(s: np.ndarray, o: np.ndarray, w: np.ndarray, degree: int) -> np.ndarray:
    """Trimmed weighted least squares of across offset against along s (degree ≤ 3)."""
    keep = np.ones(len(s), bool)
    coef = np.array([np.average(o, weights=w)])
    for _ in range(3):
        if keep.sum() <= degree + 1:
            break
        sc = s[keep]
        # Polynomial.fit rescales s to [-1, 1] internally: well conditioned for long rows
        p = np.polynomial.Polynomial.fit(sc, o[keep], degree, w=np.sqrt(w[keep]))
        coef = p.convert().coef
        res = np.abs(o - np.polynomial.polynomial.polyval(s, coef))
        thr = max(0.25, 2.5 * float(np.median(res[keep])))
        keep = res <= thr
    return np.pad(coef, (0, max(0, 1 - len(coef))))


def find_rows(
    xy: np.ndarray,
    weights: np.ndarray | None = None,
    row_spacing: float | None = None,
    min_spacing: float = 0.6,
    max_degree: int = 3,
) -> RowModel:
    """The rows of tree matter at ``xy`` (n, 2): see the module docstring.

    ``row_spacing`` (m), when known, sets the minimum distance between row peaks (0.6×) and is
    reported as given; otherwise the spacing is estimated from the rows found."""
    xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
    w = np.ones(len(xy)) if weights is None else np.asarray(weights, dtype=np.float64).reshape(-1)
    if len(xy) == 0:
        return RowModel([], np.array([1.0, 0.0]), row_spacing, row_spacing is not None)
    u = row_direction(xy, w)
    normal = np.array([-u[1], u[0]])
    sub, ws = _subsample(xy, w, 4 * MAX_SAMPLES)
    s, off = sub @ u, sub @ normal
    sep = 0.6 * row_spacing if row_spacing else min_spacing
    centres = _profile_peaks(off, ws, sep)
    coefs = [np.array([c]) for c in centres]
    half = 0.5 * (row_spacing or (float(np.median(np.diff(centres))) if len(centres) > 1 else 4.0))
    def nearest_curve(coefs: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
        res = np.stack([np.abs(off - np.polynomial.polynomial.polyval(s, c)) for c in coefs], axis=1)
        k = np.argmin(res, axis=1)
        return k, res[np.arange(len(s)), k] <= max(half, 0.75)

    for _ in range(2):  # assign → fit curves → reassign
        k, near = nearest_curve(coefs)
        new = []
        for r in range(len(coefs)):
            m = near & (k == r)
            if m.sum() < 10:
                new.append(coefs[r])
                continue
            length = float(np.ptp(s[m]))
            degree = _degree(length, max_degree)
            new.append(_fit_offset(s[m], off[m], ws[m], degree))
        coefs = new
    k, near = nearest_curve(coefs)
    lines = []
    for r in range(len(coefs)):
        m = near & (k == r)
        if not m.any():
            continue
        lo, hi = np.percentile(s[m], [0.5, 99.5])
        mid = float(np.polynomial.polynomial.polyval((lo + hi) / 2, coefs[r]))
        lines.append((mid, coefs[r], float(lo), float(hi), float(ws[m].sum())))
    # rows with very little tree matter next to big rows are fragments (a branch, a stray cluster)
    big = max(t[4] for t in lines)
    lines = [t for t in lines if t[4] >= 0.05 * big]
    lines.sort(key=lambda t: t[0])
    rows = [RowLine(i + 1, u, c, lo, hi, wsum) for i, (_, c, lo, hi, wsum) in enumerate(lines)]
    mids = [t[0] for t in lines]
    est = float(np.median(np.diff(mids))) if len(mids) > 1 else None
    return RowModel(rows, u, float(row_spacing) if row_spacing else est, row_spacing is not None,
                    {"row_spacing_estimated": est})  # fmt: skip
