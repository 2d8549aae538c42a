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

from dataclasses import dataclass, field

import numpy as np

PROFILE_BIN = 0.1  # m, across-row histogram bin
MAX_SAMPLES = 60_000  # positions used for the direction search (a deterministic stride)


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
            degree = int(min(max_degree, length // 15.0))  # a straight line below 15 m of row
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
