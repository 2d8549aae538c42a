"""The one point-cloud type of orchard-yield.

Coordinates are float64 *local* coordinates plus a recorded float64 ``offset``: absolute (e.g. UTM)
coordinates are ``xyz + offset``. UTM eastings near 360 000 m keep only ~3 cm in float32, so
anything float32 (the network, previews) works in local coordinates and the offset is restored
on output.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field

import numpy as np

from orchard_yield.errors import InputError


def _as_field(values: np.ndarray, n: int, name: str) -> np.ndarray:
    arr = np.asarray(values)
    if arr.shape != (n,):
        raise InputError(f"field '{name}' has shape {arr.shape}, expected ({n},)")
    if np.issubdtype(arr.dtype, np.floating):
        if np.all(np.isfinite(arr)) and np.all(arr == np.rint(arr)) and np.all(np.abs(arr) < 2**31):
            return arr.astype(np.int32)
        return arr if arr.dtype == np.float64 else arr.astype(np.float32)  # float64 keeps e.g. GPS time
    if np.issubdtype(arr.dtype, np.integer) or arr.dtype == np.bool_:
        if arr.dtype.itemsize >= 4 and arr.dtype != np.int32 and arr.size:
            if int(arr.max()) >= 2**31 or int(arr.min()) < -(2**31):  # uint32/64-bit ids: no silent wrap
                return arr.astype(np.float64)
        return arr.astype(np.int32)
    raise InputError(f"field '{name}' has unsupported dtype {arr.dtype}")


def choose_offset(xyz_abs: np.ndarray) -> np.ndarray:
    """A round offset (whole metres, 0 for small coordinates) that keeps local coordinates small."""
    finite = xyz_abs[np.all(np.isfinite(xyz_abs), axis=1)] if len(xyz_abs) else xyz_abs
    if len(finite) == 0:
        return np.zeros(3)
    lo = np.min(finite, axis=0)
    off = np.where(np.abs(lo) > 1000.0, np.floor(lo), 0.0)
    return off.astype(np.float64)


@dataclass
class PointCloud:
    """Points with float64 local ``xyz`` (N, 3), ``offset`` (3,), optional ``rgb`` uint8 (N, 3),
    and named per-point ``fields`` (int32 labels such as ``semantic``/``instance``/``tree``, or
    float32 scalars such as ``confidence``)."""

    xyz: np.ndarray
    offset: np.ndarray = field(default_factory=lambda: np.zeros(3))
    rgb: np.ndarray | None = None
    fields: dict[str, np.ndarray] = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.xyz = np.ascontiguousarray(np.asarray(self.xyz, dtype=np.float64).reshape(-1, 3))
        self.offset = np.asarray(self.offset, dtype=np.float64).reshape(3)
        n = len(self.xyz)
        if self.rgb is not None:
            rgb = np.asarray(self.rgb)
            if rgb.shape != (n, 3):
                raise InputError(f"rgb has shape {rgb.shape}, expected ({n}, 3)")
            if rgb.dtype != np.uint8:
                if np.issubdtype(rgb.dtype, np.floating) and rgb.size and float(np.nanmax(rgb)) <= 1.0:
                    rgb = rgb * 255.0
                rgb = np.clip(np.rint(rgb), 0, 255).astype(np.uint8)
            self.rgb = np.ascontiguousarray(rgb)
        self.fields = {k: _as_field(v, n, k) for k, v in dict(self.fields).items()}

    # ------------------------------------------------------------------ constructors
    @classmethod
    def from_absolute(
        cls,
        xyz_abs: np.ndarray,
        rgb: np.ndarray | None = None,
        fields: Mapping[str, np.ndarray] | None = None,
        offset: np.ndarray | None = None,
    ) -> PointCloud:
        xyz_abs = np.asarray(xyz_abs, dtype=np.float64).reshape(-1, 3)
        off = choose_offset(xyz_abs) if offset is None else np.asarray(offset, dtype=np.float64)
        return cls(xyz_abs - off, off, rgb, dict(fields or {}))

    # ------------------------------------------------------------------ accessors
    def __len__(self) -> int:
        return len(self.xyz)

    @property
    def absolute(self) -> np.ndarray:
        """Absolute float64 coordinates (local + offset)."""
        return self.xyz + self.offset

    @property
    def colors(self) -> np.ndarray:
        """RGB uint8; grey (128) where the cloud has no colour."""
        if self.rgb is None:
            return np.full((len(self), 3), 128, dtype=np.uint8)
        return self.rgb

    def subset(self, idx: np.ndarray) -> PointCloud:
        """Points selected by an index or boolean mask, same offset."""
        return PointCloud(
            self.xyz[idx],
            self.offset.copy(),
            None if self.rgb is None else self.rgb[idx],
            {k: v[idx] for k, v in self.fields.items()},
        )

    def with_offset(self, offset: np.ndarray) -> PointCloud:
        """The same points expressed against another offset."""
        offset = np.asarray(offset, dtype=np.float64)
        return PointCloud(self.xyz + (self.offset - offset), offset, self.rgb, dict(self.fields))

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """(min, max) of the absolute coordinates."""
        if len(self) == 0:
            raise InputError("the point cloud is empty")
        return self.xyz.min(axis=0) + self.offset, self.xyz.max(axis=0) + self.offset

    @staticmethod
    def concatenate(clouds: list[PointCloud]) -> PointCloud:
        """Concatenate clouds (offset of the first; fields present in all of them)."""
        if not clouds:
            return PointCloud(np.zeros((0, 3)))
        off = clouds[0].offset
        xyz = np.concatenate([c.xyz + (c.offset - off) for c in clouds])
        rgb = None
        if all(c.rgb is not None for c in clouds):
            rgb = np.concatenate([c.rgb for c in clouds])
        names = set(clouds[0].fields)
        for c in clouds[1:]:
            names &= set(c.fields)
        fields = {k: np.concatenate([c.fields[k] for c in clouds]) for k in sorted(names)}
        return PointCloud(xyz, off.copy(), rgb, fields)

    def drop_non_finite(self) -> tuple[PointCloud, int]:
        """Remove points with NaN/inf coordinates. Returns (cloud, number dropped)."""
        ok = np.all(np.isfinite(self.xyz), axis=1)
        dropped = int(len(ok) - ok.sum())
        if dropped == 0:
            return self, 0
        return self.subset(ok), dropped
