"""HDBSCAN post-processing of HAPT3D embeddings into fruit/trunk instances and trees.

Fruits and trunks are clustered separately among the voxels predicted as each class (semantic
consistency); trees are clustered over all voxels predicted fruit or trunk. Noise -> 0. Minimum cluster
sizes default from the tile's voxel density (see ``density_min_size``) rather than fixed counts. Fruit
instances are then refined at point level from sphere-centre votes (``refine_fruit_instances``).

Backend: ``hdbscan`` by default. ``fast_hdbscan`` gives the same clusters (ARI >= 0.99 on our embeddings)
but was not faster on these 2 cores and costs ~2 minutes of numba compilation on a fresh machine
(benchmarks/bench_sparse.py --hdbscan measures both)."""

from __future__ import annotations

import time
from typing import Literal

import numpy as np

from orchard_yield.errors import ProcessingError
from orchard_yield.labels import APPLE, TRUNK
from orchard_yield.nn.config import PostprocessConfig

Backend = Literal["auto", "hdbscan", "fast_hdbscan"]
_DENSITY_SAMPLE = 2000


def density_min_size(xyz: np.ndarray, radius: float, fraction: float, floor: int, seed: int = 0) -> int:
    """``fraction`` x the median number of points within ``radius`` (metres) of a point of ``xyz``:
    about the part of one object (apple, trunk, tree) that this sensor's density puts into a cluster."""
    n = len(xyz)
    if n == 0:
        return floor
    from scipy.spatial import cKDTree

    rng = np.random.default_rng(seed)
    sample = xyz if n <= _DENSITY_SAMPLE else xyz[rng.choice(n, _DENSITY_SAMPLE, replace=False)]
    counts = cKDTree(xyz).query_ball_point(sample, r=radius, return_length=True)
    return max(floor, int(round(fraction * float(np.median(counts)))))


def hdbscan_labels(x: np.ndarray, min_cluster_size: int, backend: Backend = "auto") -> np.ndarray:
    """HDBSCAN (Euclidean, other settings at defaults) -> int32 labels 1..K, noise 0."""
    n = len(x)
    if n < max(2, min_cluster_size):
        return np.zeros(n, np.int32)
    x = np.ascontiguousarray(x, dtype=np.float64)
    if backend == "fast_hdbscan":
        import fast_hdbscan

        lab = fast_hdbscan.HDBSCAN(min_cluster_size=int(min_cluster_size)).fit_predict(x)
    else:
        try:
            import hdbscan
        except ImportError as e:  # pragma: no cover - hdbscan is a hard dependency
            raise ProcessingError("the 'hdbscan' package is missing", "pip install hdbscan") from e
        # core_dist_n_jobs=1: its default (4) starts joblib worker processes on every call, which
        # oversubscribes the cores when tiles already run in parallel (measured: 5x slower segment)
        lab = hdbscan.HDBSCAN(min_cluster_size=int(min_cluster_size), core_dist_n_jobs=1).fit_predict(x)
    return (np.asarray(lab, dtype=np.int64) + 1).astype(np.int32)


def min_cluster_sizes(semantic: np.ndarray, xyz: np.ndarray, cfg: PostprocessConfig) -> dict[str, int]:
    """Minimum cluster sizes for fruit, trunk and tree: the config's values, else density-derived."""
    fruit, trunk = semantic == APPLE, semantic == TRUNK
    sizes = {}
    for name, mask, radius, fixed in (
        ("fruit", fruit, cfg.fruit_radius_m, cfg.min_fruit),
        ("trunk", trunk, cfg.trunk_radius_m, cfg.min_trunk),
        ("tree", fruit | trunk, cfg.tree_radius_m, cfg.min_tree),
    ):
        sizes[name] = (
            fixed
            if fixed is not None
            else density_min_size(xyz[mask], radius, cfg.density_fraction, cfg.min_size_floor)
        )
    return sizes


def cluster_things(semantic: np.ndarray, inst_embed: np.ndarray, sizes: dict[str, int],
                   backend: Backend) -> np.ndarray:  # fmt: skip
    """Fruit ids 1..F then trunk ids F+1.. (0 none): each class clustered on its own voxels."""
    instance = np.zeros(len(semantic), np.int32)
    next_id = 0
    for cls, key in ((APPLE, "fruit"), (TRUNK, "trunk")):
        idx = np.flatnonzero(semantic == cls)
        lab = hdbscan_labels(inst_embed[idx], sizes[key], backend)
        instance[idx] = np.where(lab > 0, lab + next_id, 0)
        next_id += int(lab.max()) if len(lab) else 0
    return instance


def cluster_trees(semantic: np.ndarray, tree_embed: np.ndarray, sizes: dict[str, int], backend: Backend) -> np.ndarray:
    """Tree ids 1..T (0 none): one clustering over all voxels of fruit or trunk."""
    tree = np.zeros(len(semantic), np.int32)
    idx = np.flatnonzero((semantic == APPLE) | (semantic == TRUNK))
    tree[idx] = hdbscan_labels(tree_embed[idx], sizes["tree"], backend)
    return tree


def cluster_instances(
    semantic: np.ndarray,
    inst_embed: np.ndarray,
    tree_embed: np.ndarray,
    xyz: np.ndarray,
    cfg: PostprocessConfig | None = None,
) -> tuple[np.ndarray, np.ndarray, dict]:
    """Per element (voxel or point): ``instance`` int32 (fruits 1..F, then trunks F+1..; 0 none) and
    ``tree`` int32 (1..T; 0 none), plus info {"min_sizes", "seconds", "backend"}. ``xyz`` in metres
    (for the density-derived minimum sizes); embeddings in normalised units."""
    cfg = cfg or PostprocessConfig()
    t0 = time.perf_counter()
    semantic = np.asarray(semantic)
    backend: Backend = "hdbscan" if cfg.backend == "auto" else cfg.backend
    sizes = min_cluster_sizes(semantic, np.asarray(xyz, dtype=np.float64), cfg)
    instance = cluster_things(semantic, inst_embed, sizes, backend)
    tree = cluster_trees(semantic, tree_embed, sizes, backend)
    info = {"min_sizes": sizes, "seconds": time.perf_counter() - t0, "backend": backend}
    return instance, tree, info


# ============================================================================ fruit instances from points
# Touching apples merge when their points are clustered on position (or on the network's offsets,
# which a CPU-trained model learns only roughly). Each point of a sphere instead votes for its centre:
# one radius along the inward surface normal. Votes of one apple gather within ~1 cm of its centre,
# votes of two touching apples lie a diameter apart, so clustering the votes separates them. This is
# the Hough transform for spheres; hand-written because the libraries at hand (Open3D, scikit-image)
# offer circle/plane but not sphere voting on a point cloud, and it is a few lines of numpy.

FRUIT_RADIUS_M = 0.035  # apple radius the votes assume (apples 5-10 cm; a +-1 cm error spreads votes by 1 cm)
NORMAL_NEIGHBOURS = 16


def inward_normals(xyz: np.ndarray, radius: float = FRUIT_RADIUS_M, k: int = NORMAL_NEIGHBOURS) -> np.ndarray:
    """Unit surface normals (PCA of the ``k`` nearest points) turned towards the centre of the sphere
    the point lies on. Both candidates, ``p + radius * n`` and ``p - radius * n``, are cast and each point
    keeps the one in the denser crowd of all candidates (within radius / 3): every point of an apple
    sends one candidate to its centre, while the others spread over a shell twice as wide. (A local
    convexity test fails where two apples touch: the surface is concave there.)"""
    from scipy.spatial import cKDTree

    xyz = np.asarray(xyz, dtype=np.float64)
    n = len(xyz)
    if n < 3:
        return np.zeros((n, 3))
    _, nb = cKDTree(xyz).query(xyz, k=min(k, n))
    q = xyz[nb] - xyz[nb].mean(axis=1, keepdims=True)
    _, vec = np.linalg.eigh(np.einsum("nki,nkj->nij", q, q))
    normal = vec[:, :, 0]
    cand = np.concatenate([xyz + radius * normal, xyz - radius * normal])
    crowd = cKDTree(cand).query_ball_point(cand, radius / 3, return_length=True)
    side = np.where(crowd[:n] >= crowd[n:], 1.0, -1.0)
    return normal * side[:, None]


def sphere_votes(xyz: np.ndarray, radius: float = FRUIT_RADIUS_M, k: int = NORMAL_NEIGHBOURS) -> np.ndarray:
    """Each point's vote for the centre of the sphere it lies on: ``radius`` along its inward normal."""
    xyz = np.asarray(xyz, dtype=np.float64)
    return xyz + radius * inward_normals(xyz, radius, k)


def cluster_fruit_points(
    xyz: np.ndarray,
    radius: float = FRUIT_RADIUS_M,
    min_size: int | None = None,
    density_fraction: float = 0.5,
    floor: int = 5,
    backend: Backend = "hdbscan",
    join_distance: float | None = None,
) -> np.ndarray:
    """Fruit instance ids 1..K (0 noise) of points that are all apple: HDBSCAN over the sphere-centre
    votes (:func:`sphere_votes`), minimum cluster size from the density (``density_min_size``) unless
    given. Points whose vote fell in no cluster join the cluster of their nearest clustered point within
    ``radius``; clusters whose vote centres lie within ``join_distance`` (default radius / 2) are one
    fruit seen in fragments and are joined. Ids are numbered by first point (deterministic)."""
    from scipy.spatial import cKDTree

    from orchard_yield.geometry.stitch import compact_labels

    xyz = np.asarray(xyz, dtype=np.float64)
    n = len(xyz)
    if n < max(floor, 3):
        return np.zeros(n, np.int32)
    if min_size is None:
        min_size = density_min_size(xyz, radius, density_fraction, floor)
    votes = sphere_votes(xyz, radius)
    lab = hdbscan_labels(votes, min_size, backend).astype(np.int64)
    if lab.max() == 0:
        return np.zeros(n, np.int32)
    # join fragments: vote centres closer than join_distance (union-find over the close pairs)
    k = int(lab.max())
    cnt = np.bincount(lab, minlength=k + 1)[1:].astype(np.float64)
    cen = np.stack([np.bincount(lab, weights=votes[:, a], minlength=k + 1)[1:] for a in range(3)], axis=1)
    cen /= np.maximum(cnt, 1)[:, None]
    parent = np.arange(k + 1)

    def root(a: int) -> int:
        while parent[a] != a:
            parent[a] = parent[parent[a]]
            a = parent[a]
        return a

    for a, b in cKDTree(cen).query_pairs(radius / 2 if join_distance is None else join_distance):
        ra, rb = root(a + 1), root(b + 1)
        parent[max(ra, rb)] = min(ra, rb)
    lab = np.array([root(v) if v else 0 for v in range(k + 1)])[lab]
    # noise points: the cluster of the nearest clustered point within radius
    noise = lab == 0
    if noise.any():
        d, j = cKDTree(xyz[~noise]).query(xyz[noise], distance_upper_bound=radius)
        ok = np.isfinite(d)
        fill = np.zeros(int(noise.sum()), np.int64)
        fill[ok] = lab[~noise][j[ok]]
        lab[noise] = fill
    return compact_labels(lab).astype(np.int32)


def intersect_instances(votes: np.ndarray, embedding: np.ndarray, min_size: int) -> np.ndarray:
    """Instances split wherever either labelling splits them (ids 1..K, 0 where both are 0); then a
    piece smaller than ``min_size`` joins the largest piece of at least ``min_size`` of its embedding
    instance, or, when the embedding left it unclustered, of its vote cluster; a piece with no such
    partner stays on its own (an embedding instance the votes did not split is never merged away).
    Deterministic."""
    from orchard_yield.geometry.stitch import compact_labels

    a = np.asarray(votes, dtype=np.int64)
    b = np.asarray(embedding, dtype=np.int64)
    key = np.where((a > 0) | (b > 0), a * (int(b.max(initial=0)) + 1) + b, -1)
    piece = compact_labels(key + 1).astype(np.int64)  # 1..P, 0 where both are 0
    n_p = int(piece.max(initial=0))
    if n_p == 0:
        return piece.astype(np.int32)
    first = np.full(n_p + 1, -1, np.int64)
    first[piece[::-1]] = np.arange(len(piece))[::-1]  # first point of each piece
    size = np.bincount(piece, minlength=n_p + 1)
    pa, pb = a[first[1:]], b[first[1:]]
    big = size[1:] >= min_size
    target = np.arange(1, n_p + 1)
    for lab_of, which in ((pb, pb > 0), (pa, pb == 0)):
        best: dict[int, int] = {}  # label -> its largest big piece
        for k in np.flatnonzero(big):
            g = int(lab_of[k])
            if g > 0 and (g not in best or size[best[g] + 1] < size[k + 1]):
                best[g] = k
        for k in np.flatnonzero(~big & which):
            g = int(lab_of[k])
            if g > 0 and g in best:
                target[k] = best[g] + 1
    return compact_labels(np.r_[0, target][piece]).astype(np.int32)


def refine_fruit_instances(xyz: np.ndarray, semantic: np.ndarray, instance: np.ndarray,
                           cfg: PostprocessConfig | None = None) -> np.ndarray:  # fmt: skip
    """Per point: fruit ids over the apple points (``xyz`` in metres), trunk ids kept (renumbered after
    the fruits). ``cfg.fruit_clustering``: ``embedding`` keeps ``instance``; ``sphere_votes`` takes
    :func:`cluster_fruit_points`; ``votes_and_embedding`` (default) splits a fruit where either the
    votes or the network's embedding split it, joining the small pieces back (:func:`intersect_instances`):
    on sparse views (UAV) the votes alone merge more, on dense ones the embedding does. The votes need
    the points' own positions: a 2 cm voxel holds a third of an apple's width, too coarse for a normal."""
    cfg = cfg or PostprocessConfig()
    instance = np.asarray(instance, dtype=np.int32)
    if cfg.fruit_clustering == "embedding":
        return instance
    semantic = np.asarray(semantic)
    apple = np.flatnonzero(semantic == APPLE)
    out = np.zeros(len(instance), np.int32)
    backend: Backend = "hdbscan" if cfg.backend == "auto" else cfg.backend
    pa = np.asarray(xyz, dtype=np.float64)[apple]
    min_size = density_min_size(pa, cfg.fruit_vote_radius_m, cfg.fruit_vote_fraction, cfg.min_size_floor)
    lab = cluster_fruit_points(pa, cfg.fruit_vote_radius_m, min_size=min_size, backend=backend)
    if cfg.fruit_clustering == "votes_and_embedding":
        lab = intersect_instances(lab, instance[apple], min_size)
    out[apple] = lab
    k = int(lab.max()) if len(lab) else 0
    trunk = (semantic == TRUNK) & (instance > 0)
    if trunk.any():
        from orchard_yield.geometry.stitch import compact_labels

        out[trunk] = compact_labels(instance[trunk]) + k
    return out
