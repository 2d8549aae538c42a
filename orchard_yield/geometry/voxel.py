"""Voxelization: every point maps to exactly one voxel of a regular grid."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from orchard_yield.errors import InputError

_BITS = 21  # per axis in a packed int64 key: 2 097 152 voxels per axis
_MASK = (1 << _BITS) - 1


@dataclass
class Voxels:
    """``coords`` (M, 3) int32 integer voxel coordinates (sorted by packed key), ``inverse`` (N,)
    int32 point → voxel row, ``counts`` (M,) int32 points per voxel."""

    coords: np.ndarray
    inverse: np.ndarray
    counts: np.ndarray

    def __len__(self) -> int:
        return len(self.coords)

    def mean(self, values: np.ndarray) -> np.ndarray:
        """Per-voxel mean of per-point values (N,) or (N, C)."""
        v = np.asarray(values, dtype=np.float64)
        flat = v.reshape(len(v), -1)
        out = np.zeros((len(self), flat.shape[1]))
        for c in range(flat.shape[1]):
            out[:, c] = np.bincount(self.inverse, weights=flat[:, c], minlength=len(self))
        out /= self.counts[:, None]
        return out.reshape((len(self),) + v.shape[1:])


def voxel_coords(xyz: np.ndarray, voxel_size: float, origin: np.ndarray | None = None) -> np.ndarray:
    """Integer voxel coordinates floor((xyz - origin) / voxel_size) as int64."""
    if not voxel_size > 0:
        raise InputError(f"voxel size must be > 0 (got {voxel_size})")
    o = np.zeros(3) if origin is None else np.asarray(origin, dtype=np.float64)
    return np.floor((np.asarray(xyz, dtype=np.float64) - o) / voxel_size).astype(np.int64)


def voxelize_coords(ijk: np.ndarray) -> Voxels:
    """Group integer coordinates (N, 3) into unique voxels (deterministic, sorted by key)."""
    ijk = np.asarray(ijk, dtype=np.int64)
    if len(ijk) == 0:
        return Voxels(np.zeros((0, 3), np.int32), np.zeros(0, np.int32), np.zeros(0, np.int32))
    lo = ijk.min(axis=0)
    rel = ijk - lo
    if rel.max() > _MASK:  # too wide for a packed key: slower row-wise unique, same ordering (x, y, z)
        uniq_rows, inverse, counts = np.unique(ijk, axis=0, return_inverse=True, return_counts=True)
        if np.abs(uniq_rows).max() >= 2**31:
            raise InputError("voxel coordinates overflow int32", "tile the cloud into smaller tiles (--tile-size)")
        return Voxels(uniq_rows.astype(np.int32), inverse.astype(np.int32).reshape(-1), counts.astype(np.int32))
    keys = (rel[:, 0] << (2 * _BITS)) | (rel[:, 1] << _BITS) | rel[:, 2]
    # np.unique sorts (O(N log N)) but gives a deterministic voxel order, needed for identical bytes.
    uniq, inverse, counts = np.unique(keys, return_inverse=True, return_counts=True)
    coords = np.stack([(uniq >> (2 * _BITS)) & _MASK, (uniq >> _BITS) & _MASK, uniq & _MASK], axis=1) + lo
    return Voxels(coords.astype(np.int32), inverse.astype(np.int32).reshape(-1), counts.astype(np.int32))


def voxelize(xyz: np.ndarray, voxel_size: float, origin: np.ndarray | None = None) -> Voxels:
    """Voxelize points at ``voxel_size`` metres relative to ``origin``."""
    return voxelize_coords(voxel_coords(xyz, voxel_size, origin))
