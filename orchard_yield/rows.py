"""Orchard rows from trunk positions.

Trees in a row stand ~0.5–1.5 m apart, rows 3–4 m apart, so each trunk's nearest neighbour is
almost always in its own row. The row direction is the mean of the nearest-neighbour directions
(angles doubled so that opposite vectors agree); trunks are then split into rows by gaps in
their offsets across that direction, and each row gets a PCA line. This works for one row,
for a square block of many rows, and for gently curved rows; RANSAC line search is not needed
because the direction is shared by the whole block."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class RowLine:
    row: int  # 1-based, ordered by offset across the row direction
    point: np.ndarray  # (2,) a point on the line (mean of its trunks, in the input coordinates)
    direction: np.ndarray  # (2,) unit vector along the row
    trees: int


def row_direction(xy: np.ndarray) -> np.ndarray:
    """Unit XY vector along the rows (x axis when fewer than two trunks)."""
    xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
    if len(xy) < 2:
        return np.array([1.0, 0.0])
    from scipy.spatial import cKDTree

    d, j = cKDTree(xy).query(xy, k=2)
    v = xy[j[:, 1]] - xy
    ang = np.arctan2(v[:, 1], v[:, 0])
    w = 1.0 / np.maximum(d[:, 1], 1e-6)  # closest pairs are the most reliable
    m = np.sum(w * np.exp(2j * ang))
    theta = np.angle(m) / 2.0
    u = np.array([np.cos(theta), np.sin(theta)])
    # a canonical sign: pointing to +x (or +y when along y) so numbering is stable
    if u[0] < -1e-9 or (abs(u[0]) <= 1e-9 and u[1] < 0):
        u = -u
    return u


def find_rows(xy: np.ndarray, min_gap: float = 1.5) -> tuple[np.ndarray, list[RowLine]]:
    """Row number (1-based) of each trunk position ``xy`` (n, 2) and the fitted row lines.

    Trunks whose offsets across the row direction differ by more than ``min_gap`` metres
    (between sorted neighbours) are in different rows; with ≥ 3 rows the gap threshold adapts to
    half the typical row spacing when that is larger."""
    xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
    n = len(xy)
    if n == 0:
        return np.zeros(0, dtype=np.int32), []
    u = row_direction(xy)
    normal = np.array([-u[1], u[0]])
    off = (xy - xy.mean(axis=0)) @ normal
    order = np.argsort(off, kind="stable")
    gaps = np.diff(off[order])
    thr = min_gap
    big = gaps[gaps > min_gap]
    if len(big) >= 2:
        thr = max(min_gap, 0.5 * float(np.median(big)))
    labels = np.zeros(n, dtype=np.int32)
    labels[order] = 1 + np.concatenate([[0], np.cumsum(gaps > thr)]).astype(np.int32)
    lines = []
    for r in range(1, int(labels.max()) + 1):
        pts = xy[labels == r]
        c = pts.mean(axis=0)
        d = u
        if len(pts) >= 3:
            ev = np.linalg.eigh(np.cov((pts - c).T))[1][:, -1]
            d = ev if ev @ u >= 0 else -ev
        lines.append(RowLine(r, c, d, len(pts)))
    return labels, lines
