"""Tile -> network input: ground-centred, z-range-scaled positions, voxel mean features (colours, or
LiDAR intensity for a colourless model: ``ModelConfig.input_features``), voxel labels."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import torch

from orchard_yield.errors import InputError
from orchard_yield.geometry.voxel import voxelize
from orchard_yield.labels import APPLE, GROUND, TRUNK
from orchard_yield.nn.config import ModelConfig

GROUND_BAND_M = 0.25  # points within this height above the robust ground z stand in for ground points


@dataclass
class TileBatch:
    """One tile voxelized for HAPT3D (batch size 1). Per voxel: ``coords`` (V, 3) int32 (sorted by key),
    ``feats`` (V, 3) float32 mean input features (:func:`point_features`), ``positions`` (V, 3) float32 mean normalised position;
    ``inverse`` (N,) int64 point -> voxel; labels (V,) int64 by majority vote when given, else None.
    ``centre`` (3,) and ``scale`` map local metres to normalised units: p = (xyz - centre) / scale."""

    coords: torch.Tensor
    feats: torch.Tensor
    positions: torch.Tensor
    inverse: torch.Tensor
    centre: np.ndarray
    scale: float
    ground_z: float
    semantic: torch.Tensor | None = None
    instance: torch.Tensor | None = None
    tree: torch.Tensor | None = None
    kernel_maps: object = field(default=None, repr=False)  # KernelMapCache, filled by the model

    @property
    def n_voxels(self) -> int:
        return int(self.coords.shape[0])

    @property
    def n_points(self) -> int:
        return int(self.inverse.shape[0])

    def to(self, device: str | torch.device) -> TileBatch:
        def mv(t: torch.Tensor | None) -> torch.Tensor | None:
            return None if t is None else t.to(device)

        return TileBatch(
            mv(self.coords), mv(self.feats), mv(self.positions), mv(self.inverse), self.centre, self.scale,
            self.ground_z, mv(self.semantic), mv(self.instance), mv(self.tree),
        )  # fmt: skip


def robust_ground_z(z: np.ndarray, percentile: float = 2.0) -> float:
    """Ground height where labels are unknown: a low percentile of z (ignores a few outliers below)."""
    return float(np.percentile(z, percentile))


def normalisation(
    xyz: np.ndarray, cfg: ModelConfig, ground_z: float | None = None, semantic: np.ndarray | None = None
) -> tuple[np.ndarray, float, float]:
    """(centre, scale, ground_z): centre = mean of the ground points (GT ground when labels are given,
    else the points within GROUND_BAND_M above the robust ground z), scale = the tile's z range."""
    z = xyz[:, 2]
    gmask = None
    if semantic is not None and ground_z is None:
        gmask = np.asarray(semantic) == GROUND
        if not gmask.any():
            gmask = None
    if gmask is not None:
        centre = xyz[gmask].mean(axis=0)
        gz = float(centre[2])
    else:
        gz = robust_ground_z(z, cfg.ground_percentile) if ground_z is None else float(ground_z)
        band = z <= gz + GROUND_BAND_M
        centre = (
            np.array([*xyz[band, :2].mean(axis=0), gz]) if band.any() else np.array([*xyz[:, :2].mean(0), gz])
        )
    scale = float(z.max() - z.min())
    if not scale > 1e-6:
        scale = 1.0
    return centre.astype(np.float64), scale, gz


def majority_vote(inverse: np.ndarray, values: np.ndarray, n_groups: int) -> np.ndarray:
    """Most frequent value per group (ties -> the smallest value); deterministic."""
    values = np.asarray(values).astype(np.int64)
    order = np.lexsort((values, inverse))
    g, v = inverse[order], values[order]
    start = np.ones(len(g), bool)
    start[1:] = (g[1:] != g[:-1]) | (v[1:] != v[:-1])
    idx = np.flatnonzero(start)
    counts = np.diff(np.append(idx, len(g)))
    rg, rv = g[idx], v[idx]
    best = np.lexsort((rv, -counts, rg))  # per group: highest count first, then smallest value
    first = np.ones(len(best), bool)
    first[1:] = rg[best][1:] != rg[best][:-1]
    out = np.zeros(n_groups, np.int64)
    out[rg[best][first]] = rv[best][first]
    return out


INTENSITY_PERCENTILE = 99.0  # per tile, intensity / its 99th percentile (clipped to 1): sensor units drop out


def normalised_intensity(intensity: np.ndarray | None, n: int) -> np.ndarray | None:
    """Per-point intensity in [0, 1]: divided by the tile's 99th percentile and clipped (raw LAS counts,
    0..1 floats and any sensor gain read alike); non-finite values count as 0. None when the tile has no
    usable intensity (no field, or all values <= 0, as in a LAS file whose scanner wrote none)."""
    if intensity is None:
        return None
    a = np.asarray(intensity, dtype=np.float64).reshape(-1)
    if len(a) != n:
        raise InputError(f"intensity must have one value per point ({n}), got {len(a)}")
    a = np.where(np.isfinite(a), a, 0.0)
    ref = float(np.percentile(a, INTENSITY_PERCENTILE)) if n else 0.0
    if not ref > 0:
        ref = float(a.max(initial=0.0))
    if not ref > 0:
        return None
    return np.clip(a / ref, 0.0, 1.0)


def point_features(
    cfg: ModelConfig, n: int, rgb: np.ndarray | None, intensity: np.ndarray | None = None
) -> np.ndarray:
    """The (N, 3) float64 per-point input of ``cfg.input_features`` (averaged per voxel by prepare_tile):
    'rgb': colour / 255; 'geometry+intensity': [normalised intensity, 1, 1], or [0, 0, 1] without
    intensity; 'geometry': [0, 0, 1]. The constant channel lets the network see occupancy alone."""
    if cfg.input_features == "rgb":
        if rgb is None:
            raise InputError("this model needs point colours (RGB)",
                             "use a coloured cloud or a colourless model (model.input_features: geometry+intensity)")
        rgb = np.asarray(rgb)
        if rgb.shape != (n, 3):
            raise InputError(f"rgb must be (N, 3) like xyz, got {rgb.shape}")
        return rgb.astype(np.float64) / 255.0
    feats = np.zeros((n, 3), np.float64)
    feats[:, 2] = 1.0
    inten = normalised_intensity(intensity, n) if cfg.input_features == "geometry+intensity" else None
    if inten is not None:
        feats[:, 0] = inten
        feats[:, 1] = 1.0
    return feats


def prepare_tile(
    xyz_local: np.ndarray,
    rgb: np.ndarray | None,
    cfg: ModelConfig,
    ground_z: float | None = None,
    labels: dict | None = None,
    intensity: np.ndarray | None = None,
) -> TileBatch:
    """Voxelize one tile at ``cfg.voxel_size`` metres. ``labels``: optional dict with per-point
    ``semantic`` (0..5), ``instance`` and ``tree`` ids; ground-centring then uses the GT ground points.
    ``rgb`` is used by 'rgb' models only (may be None otherwise), ``intensity`` (N,) by
    'geometry+intensity' models only."""
    xyz = np.asarray(xyz_local, dtype=np.float64)
    if xyz.ndim != 2 or xyz.shape[1] != 3 or len(xyz) == 0:
        raise InputError(f"a tile needs (N, 3) coordinates with N > 0, got shape {xyz.shape}")
    if not np.isfinite(xyz).all():
        raise InputError("the tile has non-finite coordinates", "drop NaN/inf points before prediction")
    point_feats = point_features(cfg, len(xyz), rgb, intensity)
    sem = None if labels is None else np.asarray(labels["semantic"])
    centre, scale, gz = normalisation(xyz, cfg, ground_z, sem)
    vox = voxelize(xyz, cfg.voxel_size, origin=centre)
    inv = vox.inverse.astype(np.int64)
    n_vox = len(vox)
    p = (xyz - centre) / scale
    feats = vox.mean(point_feats).astype(np.float32)
    pos = vox.mean(p).astype(np.float32)
    batch = TileBatch(
        coords=torch.from_numpy(vox.coords.astype(np.int32)),
        feats=torch.from_numpy(feats),
        positions=torch.from_numpy(pos),
        inverse=torch.from_numpy(inv),
        centre=centre,
        scale=scale,
        ground_z=gz,
    )
    if labels is not None:
        vsem = majority_vote(inv, sem, n_vox)
        thing = (vsem == APPLE) | (vsem == TRUNK)
        vinst = np.where(thing, majority_vote(inv, labels["instance"], n_vox), 0)
        vtree = np.where(thing, majority_vote(inv, labels["tree"], n_vox), 0)
        batch.semantic = torch.from_numpy(vsem)
        batch.instance = torch.from_numpy(vinst)
        batch.tree = torch.from_numpy(vtree)
    return batch
