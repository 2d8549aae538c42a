"""HDBSCAN post-processing of HAPT3D embeddings into fruit/trunk instances and trees.

Fruits and trunks are clustered separately among the voxels predicted as each class (semantic
consistency); trees are clustered over all voxels predicted fruit or trunk. Noise -> 0. Minimum cluster
sizes default from the tile's voxel density (see ``density_min_size``) rather than fixed counts.

Backend: ``hdbscan`` by default. ``fast_hdbscan`` gives the same clusters (ARI >= 0.99 on our embeddings)
but was not faster on these 2 cores and costs ~2 minutes of numba compilation on a fresh machine
(benchmarks/bench_sparse.py --hdbscan measures both)."""

from __future__ import annotations

import time
from typing import Literal

import numpy as np

from .errors import ProcessingError
from .labels import APPLE, TRUNK
from .nn.config import PostprocessConfig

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
