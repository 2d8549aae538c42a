"""Overlap resolution and instance stitching (orchard_yield.geometry.stitch), with an oracle predictor.

The oracle returns ground-truth labels renumbered per tile (as a network numbers its clusters),
so these tests check the stitching, not the network."""

from __future__ import annotations

import numpy as np
import pytest

from orchard_yield.cloud import PointCloud
from orchard_yield.geometry.stitch import (
    TilePos,
    UnionFind,
    claim,
    compact_labels,
    match_labels,
    neighbour_pairs,
    stitch_in_memory,
)
from orchard_yield.labels import APPLE, CANOPY, GROUND, TRUNK
from orchard_yield.stages.segment import segment_tile


# ----------------------------------------------------------------------------- scene and oracle
def encode_labels(sem: np.ndarray, inst: np.ndarray, tree: np.ndarray) -> np.ndarray:
    """Labels packed into rgb (3 bits semantic, 11 bits instance, 10 bits tree) for the oracle."""
    v = (sem.astype(np.int64) << 21) | (inst.astype(np.int64) << 10) | tree.astype(np.int64)
    return np.stack([(v >> 16) & 255, (v >> 8) & 255, v & 255], axis=1).astype(np.uint8)


def decode_labels(rgb: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    v = (rgb[:, 0].astype(np.int64) << 16) | (rgb[:, 1].astype(np.int64) << 8) | rgb[:, 2]
    return (v >> 21).astype(np.int32), ((v >> 10) & 2047).astype(np.int32), (v & 1023).astype(np.int32)


class OraclePredictor:
    """Ground truth read from the colours; instance and tree ids shuffled per tile."""

    key = "oracle"

    def __call__(self, xyz_local, rgb, ground_z=None):
        sem, inst, tree = decode_labels(np.asarray(rgb))
        rng = np.random.default_rng(len(xyz_local))
        out = {"semantic": sem, "confidence": np.where(sem > 0, 0.9, 0.1).astype(np.float32), "timings": {}}
        for name, lab in (("instance", inst), ("tree", tree)):
            u = np.unique(lab[lab > 0])
            perm = dict(zip(u.tolist(), (rng.permutation(len(u)) + 7).tolist()))
            out[name] = np.array([perm.get(int(v), 0) for v in lab], dtype=np.int32)
        out["tree_embed"] = out["inst_embed"] = np.zeros((len(sem), 3), np.float32)
        return out


def make_scene(seed: int = 0) -> PointCloud:
    """A small orchard: two rows of trees centred ON tile borders (2 m tiles), apples cut by borders.

    Fields: ground-truth semantic, instance (one per apple and trunk), tree (trunk + its apples)."""
    rng = np.random.default_rng(seed)
    parts = []
    gx, gy = np.meshgrid(np.arange(0.0, 6.0, 0.05), np.arange(-1.0, 3.0, 0.05), indexing="ij")
    g = np.stack([gx.ravel(), gy.ravel(), 0.02 * np.sin(gx.ravel())], axis=1)
    parts.append((g, GROUND, 0, 0))
    inst = tree_id = 0
    for ty in (0.0, 2.0):
        for tx in (1.0, 2.0, 3.0, 4.0, 5.0):
            tree_id += 1
            inst += 1
            a = rng.uniform(0, 2 * np.pi, 200)
            z = rng.uniform(0.05, 1.4, 200)
            parts.append(
                (np.stack([tx + 0.05 * np.cos(a), ty + 0.05 * np.sin(a), z], axis=1), TRUNK, inst, tree_id)
            )
            c = rng.normal(size=(300, 3))
            c = c / np.linalg.norm(c, axis=1, keepdims=True) * rng.uniform(0.2, 0.5, (300, 1))
            parts.append((c + [tx, ty, 1.8], CANOPY, 0, 0))
            for k in range(10):
                centre = np.array(
                    [tx + rng.uniform(-0.4, 0.4), ty + rng.uniform(-0.4, 0.4), rng.uniform(1.4, 2.2)]
                )
                if k == 0:
                    centre[0] = tx + 0.01  # on the x border for trees at x = 2, 4
                if k == 1:
                    centre[1] = ty - 0.01  # on the y border for both rows
                if k == 2:
                    centre[:2] = [tx, ty]  # on a tile corner for trees at (2|4, 0|2)
                    centre[2] = 1.3
                inst += 1
                d = rng.normal(size=(60, 3))
                d = d / np.linalg.norm(d, axis=1, keepdims=True) * 0.04
                parts.append((centre + d, APPLE, inst, tree_id))
    xyz = np.concatenate([p[0] for p in parts])
    sem = np.concatenate([np.full(len(p[0]), p[1]) for p in parts]).astype(np.int32)
    ins = np.concatenate([np.full(len(p[0]), p[2]) for p in parts]).astype(np.int32)
    tre = np.concatenate([np.full(len(p[0]), p[3]) for p in parts]).astype(np.int32)
    order = rng.permutation(len(xyz))  # input order unrelated to objects
    xyz, sem, ins, tre = xyz[order], sem[order], ins[order], tre[order]
    return PointCloud(
        xyz, np.zeros(3), encode_labels(sem, ins, tre), {"semantic": sem, "instance": ins, "tree": tre}
    )


def canonical(labels: np.ndarray) -> np.ndarray:
    """Ids renumbered 1..k by first point in input order (how the stage numbers objects)."""
    return compact_labels(labels)


def tiles_in_memory(cloud: PointCloud, size: float, overlap: float) -> tuple[list[TilePos], list[dict]]:
    """Tiles as the `tile` stage cuts them (core boxes ± overlap/2, border distance)."""
    xy = cloud.absolute[:, :2]
    origin = np.floor(xy.min(axis=0) / size) * size
    nx, ny = (np.floor((xy.max(axis=0) - origin) / size).astype(int) + 1).tolist()
    tiles, arrays = [], []
    for i in range(nx):
        for j in range(ny):
            lo = origin + np.array([i, j]) * size
            hi = lo + size
            m = np.all((xy >= lo - overlap / 2) & (xy < hi + overlap / 2), axis=1)
            if not m.any():
                continue
            p = xy[m]
            bd = np.minimum(
                np.minimum(p[:, 0] - lo[0], hi[0] - p[:, 0]), np.minimum(p[:, 1] - lo[1], hi[1] - p[:, 1])
            )
            tiles.append(TilePos(f"t{j:03d}_{i:03d}", i, j))
            arrays.append({"point_index": np.flatnonzero(m), "xyz": cloud.xyz[m], "rgb": cloud.rgb[m],
                           "border_distance": bd.astype(np.float32)})  # fmt: skip
    return tiles, arrays


# ----------------------------------------------------------------------------- unit tests
def test_claim_takes_the_tile_farthest_from_its_border() -> None:
    best = np.full(4, -np.inf, np.float32)
    owner = np.full(4, -1, np.int32)
    claim(best, owner, np.array([0, 1, 2]), np.array([0.5, -0.1, 0.0], np.float32), 0)
    claim(best, owner, np.array([1, 2, 3]), np.array([0.3, 0.0, 1.0], np.float32), 1)
    assert owner.tolist() == [0, 1, 0, 1]  # tie at 0.0 keeps the first tile


def test_match_labels_uses_overlap_in_the_shared_region_only() -> None:
    pi_a = np.arange(0, 100)
    pi_b = np.arange(50, 150)
    lab_a = np.where(pi_a >= 60, 1, 0)  # object 1 of A covers 60..99 (and more outside B)
    lab_b = np.zeros(100, int)
    lab_b[(pi_b >= 60) & (pi_b < 100)] = 4  # the same points in B
    lab_b[(pi_b >= 120)] = 5  # only outside A
    m = match_labels(pi_a, lab_a, pi_b, lab_b)
    assert m.tolist() == [[1, 4]]
    lab_b2 = np.zeros(100, int)
    lab_b2[(pi_b >= 60) & (pi_b < 61)] = 4  # one shared point only: below min_points
    assert match_labels(pi_a, lab_a, pi_b, lab_b2).shape == (0, 2)


def test_union_find_and_neighbours_are_deterministic() -> None:
    uf = UnionFind(5)
    uf.union(3, 1)
    uf.union(4, 3)
    assert uf.roots().tolist() == [0, 1, 2, 1, 1]
    t = [TilePos("a", 0, 0), TilePos("b", 1, 0), TilePos("c", 0, 1), TilePos("d", 1, 1), TilePos("e", 3, 3)]
    assert neighbour_pairs(t) == [(0, 1), (0, 2), (0, 3), (1, 2), (1, 3), (2, 3)]


def test_compact_labels_by_first_appearance() -> None:
    assert compact_labels(np.array([0, 9, 9, 4, 0, 7, 4])).tolist() == [0, 1, 1, 2, 0, 3, 2]


@pytest.mark.parametrize("size", [2.0, 1.5])
def test_stitched_equals_untiled_on_objects_cut_by_borders(size: float) -> None:
    cloud = make_scene()
    n = len(cloud)
    oracle = OraclePredictor()
    tiles, arrays = tiles_in_memory(cloud, size, 0.5)
    assert len(tiles) >= 6
    units = [segment_tile(a, oracle) for a in arrays]
    out, rep = stitch_in_memory(tiles, units, n)
    whole = {"point_index": np.arange(n), "xyz": cloud.xyz, "rgb": cloud.rgb,
             "border_distance": np.full(n, 100.0, np.float32)}  # fmt: skip
    out1, _ = stitch_in_memory([TilePos("all", 0, 0)], [segment_tile(whole, oracle)], n)
    gt = cloud.fields
    # borders really cut objects: several were merged across tiles
    assert rep.merges["instance"] >= 10 and rep.merges["tree"] >= 8
    for f in ("semantic", "instance", "tree"):
        assert np.array_equal(out[f], out1[f]), f
    assert np.array_equal(out["semantic"], gt["semantic"])
    assert np.array_equal(out["instance"], canonical(gt["instance"]))
    assert np.array_equal(out["tree"], canonical(gt["tree"]))
    assert rep.objects["instance"] == len(np.unique(gt["instance"][gt["instance"] > 0]))
    assert rep.objects["tree"] == 10 and rep.unassigned == 0


def test_overlap_points_take_the_innermost_tile() -> None:
    cloud = make_scene()
    tiles, arrays = tiles_in_memory(cloud, 2.0, 0.5)
    units = [segment_tile(a, OraclePredictor()) for a in arrays]
    out, _ = stitch_in_memory(tiles, units, len(cloud))
    # every point's owner is a tile where it lies in the core (border distance >= 0)
    for k, a in enumerate(arrays):
        mine = out["owner"][a["point_index"]] == k
        assert np.all(a["border_distance"][mine] >= 0)
    assert np.all(out["best"] >= 0)
