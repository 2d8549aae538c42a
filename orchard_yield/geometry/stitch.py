"""Tile predictions → one consistent labeled orchard: overlap resolution and instance stitching.

A point inside the overlap of two (or four) tiles has one prediction per tile. It keeps the
prediction of the tile in which it lies farthest from the border (``border_distance``, ties go
to the tile that comes first). Instance and tree ids are local to a tile (the network numbers
its clusters per tile), so an apple or a tree cut by a tile border has a different id on each
side. Neighbouring tiles predicted the same points in their shared strip: two local instances
whose points there mostly coincide (overlap coefficient |A∩B| / min(|A|, |B|) over the shared
``point_index``) are the same object. Matches are joined with union-find and every merged object
gets one global id, numbered by its first point in input order (deterministic and independent of
the tiling and of the order in which tiles were processed).

Memory: the passes load one or two tiles' units at a time; the per-point outputs are arrays of N
(``numpy.memmap`` files for big clouds), so nothing holds all tiles' predictions at once.
"""

from __future__ import annotations

from collections.abc import Callable, MutableMapping, Sequence
from dataclasses import dataclass, field

import numpy as np

LABEL_FIELDS = ("instance", "tree")


@dataclass(frozen=True)
class TilePos:
    """A tile's grid position (``i`` along x, ``j`` along y)."""

    tile_id: str
    i: int
    j: int


def neighbour_pairs(tiles: Sequence[TilePos]) -> list[tuple[int, int]]:
    """Index pairs (a < b) of tiles that touch, diagonals included (their overlaps share points)."""
    where = {(t.i, t.j): k for k, t in enumerate(tiles)}
    pairs = []
    for k, t in enumerate(tiles):
        for di in (-1, 0, 1):
            for dj in (-1, 0, 1):
                o = where.get((t.i + di, t.j + dj))
                if o is not None and o > k:
                    pairs.append((k, o))
    return sorted(pairs)


def claim(
    best: np.ndarray, owner: np.ndarray, point_index: np.ndarray, border: np.ndarray, tile: int
) -> None:
    """Give tile ``tile`` the points where it lies farther from its border than every tile so far.

    ``best`` (N float32, start -inf) and ``owner`` (N int32, start -1) are updated in place; a tie
    keeps the earlier tile, so the result does not depend on anything but the tile order."""
    better = border > best[point_index]
    idx = point_index[better]
    best[idx] = border[better]
    owner[idx] = tile


def compact_labels(labels: np.ndarray) -> np.ndarray:
    """Renumber positive labels to 1..k by first appearance (0 and negatives → 0)."""
    labels = np.asarray(labels)
    out = np.zeros(len(labels), dtype=np.int32)
    pos = labels > 0
    if not pos.any():
        return out
    uniq, first, inv = np.unique(labels[pos], return_index=True, return_inverse=True)
    rank = np.empty(len(uniq), dtype=np.int64)
    rank[np.argsort(first, kind="stable")] = np.arange(1, len(uniq) + 1)
    out[pos] = rank[inv.reshape(-1)]
    return out


def match_labels(
    pi_a: np.ndarray, lab_a: np.ndarray, pi_b: np.ndarray, lab_b: np.ndarray,
    min_overlap: float = 0.5, min_points: int = 3,
) -> np.ndarray:  # fmt: skip
    """Pairs (label in A, label in B) that are one object, from the points both tiles predicted.

    ``pi_*`` are the tiles' ``point_index`` arrays (unique), ``lab_*`` their local labels (0 none).
    A pair matches when it shares at least ``min_points`` points and its overlap coefficient
    |A∩B| / min(|A|, |B|), counted inside the shared region, is at least ``min_overlap``."""
    _, ia, ib = np.intersect1d(pi_a, pi_b, assume_unique=True, return_indices=True)
    if len(ia) == 0:
        return np.zeros((0, 2), dtype=np.int64)
    la = lab_a[ia].astype(np.int64)
    lb = lab_b[ib].astype(np.int64)
    na = dict(zip(*np.unique(la[la > 0], return_counts=True)))
    nb = dict(zip(*np.unique(lb[lb > 0], return_counts=True)))
    both = (la > 0) & (lb > 0)
    if not both.any():
        return np.zeros((0, 2), dtype=np.int64)
    width = int(lb.max()) + 1
    keys, n_ab = np.unique(la[both] * width + lb[both], return_counts=True)  # 1-D keys: much faster than axis=0
    keep = []
    for (a, b), n in zip(zip((keys // width).tolist(), (keys % width).tolist()), n_ab.tolist()):
        if n >= min_points and n / min(na[a], nb[b]) >= min_overlap:
            keep.append((a, b))
    return np.array(keep, dtype=np.int64).reshape(-1, 2)


class UnionFind:
    """Disjoint sets over 0..n-1 (path halving; the smaller index becomes the root: deterministic)."""

    def __init__(self, n: int) -> None:
        self.parent = np.arange(n, dtype=np.int64)

    def find(self, x: int) -> int:
        p = self.parent
        while p[x] != x:
            p[x] = p[p[x]]
            x = int(p[x])
        return x

    def union(self, a: int, b: int) -> None:
        ra, rb = self.find(a), self.find(b)
        if ra != rb:
            lo, hi = min(ra, rb), max(ra, rb)
            self.parent[hi] = lo

    def roots(self) -> np.ndarray:
        return np.array([self.find(x) for x in range(len(self.parent))], dtype=np.int64)


@dataclass
class StitchReport:
    """What stitching did: merges per label field, final object counts, points without a tile."""

    merges: dict[str, int] = field(default_factory=dict)
    objects: dict[str, int] = field(default_factory=dict)
    unassigned: int = 0


def stitch(
    tiles: Sequence[TilePos],
    load_unit: Callable[[int], dict[str, np.ndarray]],
    n_points: int,
    out: MutableMapping[str, np.ndarray],
    min_overlap: float = 0.5,
    min_points: int = 3,
    on_owned: Callable[[int, dict[str, np.ndarray], np.ndarray], None] | None = None,
    chunk: int = 4_000_000,
) -> StitchReport:
    """Resolve overlaps and stitch instances of per-tile predictions into per-point outputs.

    ``load_unit(k)`` returns tile k's predictions: ``point_index`` (int64), ``border_distance``
    (float32), ``semantic`` (int32), ``confidence`` (float32), ``instance`` and ``tree`` (int32,
    local ids compacted to 1..k). ``out`` holds arrays of ``n_points`` — ``semantic``,
    ``confidence``, ``instance``, ``tree``, ``owner`` (int32) and ``best`` (float32) — ndarrays or
    memmaps; they are filled in place. ``on_owned(k, unit, mask)`` is called once per tile with the
    points it owns (to copy coordinates, colours…). Points in no tile keep semantic 0."""
    rep = StitchReport()
    best, owner = out["best"], out["owner"]
    best[:] = -np.inf
    owner[:] = -1
    # pass 1: who owns each point; and the size of each tile's local label spaces
    sizes = {f: np.zeros(len(tiles), dtype=np.int64) for f in LABEL_FIELDS}
    for k in range(len(tiles)):
        u = load_unit(k)
        claim(best, owner, u["point_index"], u["border_distance"], k)
        for f in LABEL_FIELDS:
            sizes[f][k] = int(u[f].max(initial=0))
    base = {f: np.concatenate([[0], np.cumsum(sizes[f])]) for f in LABEL_FIELDS}  # node = base[k] + label - 1
    # pass 2: match local labels across every pair of neighbouring tiles
    ufs = {f: UnionFind(int(base[f][-1])) for f in LABEL_FIELDS}
    rep.merges = dict.fromkeys(LABEL_FIELDS, 0)
    cache: dict[int, dict[str, np.ndarray]] = {}
    for a, b in neighbour_pairs(tiles):
        if a not in cache:
            cache.clear()  # pairs are sorted by a: keep only tile a loaded while its neighbours pass by
            cache[a] = load_unit(a)
        ua, ub = cache[a], load_unit(b)
        for f in LABEL_FIELDS:
            for la, lb in match_labels(
                ua["point_index"], ua[f], ub["point_index"], ub[f], min_overlap, min_points
            ):
                na, nb = base[f][a] + la - 1, base[f][b] + lb - 1
                if ufs[f].find(na) != ufs[f].find(nb):
                    rep.merges[f] += 1
                ufs[f].union(na, nb)
    cache.clear()
    roots = {f: ufs[f].roots() for f in LABEL_FIELDS}
    # pass 3: every point takes its owner tile's prediction; labels as root node + 1 for now
    first = {f: np.full(int(base[f][-1]), np.iinfo(np.int64).max, dtype=np.int64) for f in LABEL_FIELDS}
    out["semantic"][:] = 0
    out["confidence"][:] = 0
    for f in LABEL_FIELDS:
        out[f][:] = 0
    for k in range(len(tiles)):
        u = load_unit(k)
        pi = u["point_index"]
        mine = owner[pi] == k
        idx = pi[mine]
        out["semantic"][idx] = u["semantic"][mine]
        out["confidence"][idx] = u["confidence"][mine]
        for f in LABEL_FIELDS:
            lab = u[f][mine].astype(np.int64)
            has = lab > 0
            node = roots[f][base[f][k] + lab[has] - 1]
            out[f][idx[has]] = (node + 1).astype(np.int32)
            np.minimum.at(first[f], node, idx[has])
        if on_owned is not None:
            on_owned(k, u, mine)
    # pass 4: global ids 1..K ordered by each object's first point in input order
    for f in LABEL_FIELDS:
        used = np.flatnonzero(first[f] != np.iinfo(np.int64).max)
        lut = np.zeros(len(first[f]) + 1, dtype=np.int32)
        lut[used[np.argsort(first[f][used], kind="stable")] + 1] = np.arange(1, len(used) + 1, dtype=np.int32)
        rep.objects[f] = int(len(used))
        arr = out[f]
        for s in range(0, n_points, chunk):
            arr[s : s + chunk] = lut[arr[s : s + chunk]]
    rep.unassigned = int(sum(int((owner[s : s + chunk] < 0).sum()) for s in range(0, n_points, chunk)))
    return rep


def stitch_in_memory(
    tiles: Sequence[TilePos], units: Sequence[dict[str, np.ndarray]], n_points: int,
    min_overlap: float = 0.5, min_points: int = 3,
) -> tuple[dict[str, np.ndarray], StitchReport]:  # fmt: skip
    """:func:`stitch` with plain arrays, for small clouds and for callers holding units in memory."""
    out = {
        "semantic": np.zeros(n_points, np.int32), "confidence": np.zeros(n_points, np.float32),
        "instance": np.zeros(n_points, np.int32), "tree": np.zeros(n_points, np.int32),
        "owner": np.zeros(n_points, np.int32), "best": np.zeros(n_points, np.float32),
    }  # fmt: skip
    rep = stitch(tiles, lambda k: units[k], n_points, out, min_overlap, min_points)
    return out, rep
