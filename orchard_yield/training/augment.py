"""Training augmentations of HAPT3D, in the reference order (see docs: hapt3d-facts.md).

1. random subsample to a fraction U(0.6, 1.0) of the points;
2. ground centering (mean of the ground points; a low z percentile when there is no ground);
3. ``T = Shear · Rx · Ry · Rz · S``: per-axis scale U(0.8, 1.2), z rotation U(-180°, 180°),
   x/y tilt U(-15°, 15°), six shear terms U(-0.2, 0.2);
4. colour ``c' = a·c + b`` (a U(0.8, 1.2), b U(-0.2, 0.2)), then hue and saturation shifts U(-0.15, 0.15);
5. elastic distortion: granularity U(0.01, 0.1) m, magnitude 2 × granularity (a Gaussian noise grid
   smoothed by box filters and interpolated trilinearly);
6. LiDAR ``intensity`` (when the tile has it; not in the reference): a per-point log-normal factor
   ``exp(N(0, 0.1))``. A global gain needs none: nn.preprocess divides by the tile's 99th percentile.
   Drawn last of the reference steps, so the points and colours of a tile are the same with or without an
   intensity field (step 7 follows it: with step 7 on, they are not).
7. wider-orchard options (not in the reference; all off by default, so the recipes that predate them
   draw exactly the same numbers): a per-channel colour gain U(1 - g, 1 + g) (white balance, tinted
   light), grey colours with probability ``grayscale_p`` (luminance in every channel), and Gaussian
   point noise of a per-tile sigma U(0, ``point_noise_m``) (range noise of sparser, noisier sensors).
   They are drawn after everything above.

Normalisation (z-range scaling) and voxelization follow in :func:`orchard_yield.nn.preprocess.prepare_tile`.
Every random draw comes from the ``numpy.random.Generator`` passed in, so a seed fixes the result."""

from __future__ import annotations

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from orchard_yield.cloud import PointCloud
from orchard_yield.labels import GROUND


class AugmentConfig(BaseModel):
    """Ranges of the augmentations; ``enabled: false`` turns them all off."""

    model_config = ConfigDict(extra="forbid")

    enabled: bool = True
    subsample: tuple[float, float] = (0.6, 1.0)
    scale: tuple[float, float] = (0.8, 1.2)
    rotate_z_deg: float = Field(180.0, ge=0, le=180)
    tilt_deg: float = Field(15.0, ge=0, le=90)
    shear: float = Field(0.2, ge=0)
    color_scale: tuple[float, float] = (0.8, 1.2)
    color_shift: float = Field(0.2, ge=0)
    hue_shift: float = Field(0.15, ge=0, le=0.5)
    saturation_shift: float = Field(0.15, ge=0, le=1)
    elastic_granularity_m: tuple[float, float] = (0.01, 0.1)
    elastic_magnitude: float = Field(2.0, ge=0, description="magnitude = this x granularity")
    elastic_max_cells: int = Field(
        4_000_000, ge=1000, description="noise-grid cap; a coarser granularity is used above it"
    )
    intensity_noise: float = Field(0.1, ge=0, le=1, description="sigma of the per-point log-normal intensity factor")
    channel_gain: float = Field(0.0, ge=0, le=0.5, description="per-channel colour gain U(1 - g, 1 + g); 0: off")
    grayscale_p: float = Field(0.0, ge=0, le=1, description="probability of replacing the colours by their luminance")
    point_noise_m: float = Field(0.0, ge=0, le=0.05, description="Gaussian point noise, sigma U(0, this) per tile")


def ground_center(xyz: np.ndarray, semantic: np.ndarray | None) -> np.ndarray:
    """Mean xyz of the ground points; without ground labels, the xy mean and the 2nd percentile of z."""
    if semantic is not None:
        g = semantic == GROUND
        if np.any(g):
            return xyz[g].mean(axis=0)
    c = xyz.mean(axis=0)
    c[2] = np.percentile(xyz[:, 2], 2.0)
    return c


def _rot(axis: int, a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    i, j = [k for k in range(3) if k != axis]
    r = np.eye(3)
    r[i, i], r[i, j], r[j, i], r[j, j] = c, -s, s, c
    return r


def affine_matrix(rng: np.random.Generator, cfg: AugmentConfig) -> np.ndarray:
    """``Shear · Rx · Ry · Rz · S`` with random parameters (applied as ``x' = T x``)."""
    s = np.diag(rng.uniform(*cfg.scale, size=3))
    rz = _rot(2, np.deg2rad(rng.uniform(-cfg.rotate_z_deg, cfg.rotate_z_deg)))
    ry = _rot(1, np.deg2rad(rng.uniform(-cfg.tilt_deg, cfg.tilt_deg)))
    rx = _rot(0, np.deg2rad(rng.uniform(-cfg.tilt_deg, cfg.tilt_deg)))
    sh = np.eye(3)
    off = ~np.eye(3, dtype=bool)
    sh[off] = rng.uniform(-cfg.shear, cfg.shear, size=6)
    return sh @ rx @ ry @ rz @ s


def jitter_colors(rgb01: np.ndarray, rng: np.random.Generator, cfg: AugmentConfig) -> np.ndarray:
    """``a·c + b`` then hue and saturation shifts in HSV; input and output RGB in [0, 1]."""
    from matplotlib.colors import hsv_to_rgb, rgb_to_hsv  # vectorised, already a dependency

    a = rng.uniform(*cfg.color_scale)
    b = rng.uniform(-cfg.color_shift, cfg.color_shift)
    dh = rng.uniform(-cfg.hue_shift, cfg.hue_shift)
    ds = rng.uniform(-cfg.saturation_shift, cfg.saturation_shift)
    c = np.clip(a * rgb01 + b, 0.0, 1.0)
    hsv = rgb_to_hsv(c)
    hsv[:, 0] = np.mod(hsv[:, 0] + dh, 1.0)
    hsv[:, 1] = np.clip(hsv[:, 1] + ds, 0.0, 1.0)
    return np.clip(hsv_to_rgb(hsv), 0.0, 1.0)


def elastic_distortion(
    xyz: np.ndarray, granularity: float, magnitude: float, rng: np.random.Generator, max_cells: int = 4_000_000
) -> np.ndarray:
    """Displace points by a smooth random field: Gaussian noise on a grid of spacing ``granularity``,
    smoothed twice by 3-wide box filters per axis, interpolated trilinearly, times ``magnitude``.
    When the grid would exceed ``max_cells`` cells the spacing grows to fit (memory bound)."""
    from scipy.ndimage import map_coordinates, uniform_filter1d

    if len(xyz) == 0:
        return xyz.copy()
    lo = xyz.min(axis=0)
    ext = xyz.max(axis=0) - lo
    gran = float(granularity)
    dims = (ext // gran).astype(np.int64) + 3
    if np.prod(dims) > max_cells:
        gran *= (np.prod(dims) / max_cells) ** (1 / 3)
        dims = (ext // gran).astype(np.int64) + 3
    noise = rng.standard_normal((*dims, 3)).astype(np.float32)
    for _ in range(2):
        for ax in range(3):
            noise = uniform_filter1d(noise, 3, axis=ax, mode="constant", cval=0.0)
    # grid node k sits at lo - gran + k * gran (as in the reference implementation)
    u = ((xyz - lo) / gran + 1.0).T
    disp = np.stack([map_coordinates(noise[..., c], u, order=1, mode="constant", cval=0.0) for c in range(3)], 1)
    return xyz + disp * magnitude


def augment_tile(cloud: PointCloud, rng: np.random.Generator, cfg: AugmentConfig | None = None) -> PointCloud:
    """One augmented copy of a labelled tile (float64 xyz centred on the ground, offset 0)."""
    cfg = cfg or AugmentConfig()
    sem = cloud.fields.get("semantic")
    if not cfg.enabled:
        xyz = cloud.xyz - ground_center(cloud.xyz, sem)
        return PointCloud(xyz, np.zeros(3), cloud.rgb, dict(cloud.fields))
    n = len(cloud)
    keep = max(1, int(round(rng.uniform(*cfg.subsample) * n)))
    idx = np.sort(rng.choice(n, size=keep, replace=False)) if keep < n else np.arange(n)
    sub = cloud.subset(idx)
    sem = sub.fields.get("semantic")
    xyz = sub.xyz - ground_center(sub.xyz, sem)
    xyz = xyz @ affine_matrix(rng, cfg).T
    rgb = None
    if sub.rgb is not None:
        rgb01 = jitter_colors(sub.rgb.astype(np.float64) / 255.0, rng, cfg)
        rgb = np.clip(np.rint(rgb01 * 255.0), 0, 255).astype(np.uint8)
    gran = rng.uniform(*cfg.elastic_granularity_m)
    xyz = elastic_distortion(xyz, gran, cfg.elastic_magnitude * gran, rng, cfg.elastic_max_cells)
    fields = dict(sub.fields)
    if "intensity" in fields and cfg.intensity_noise > 0:
        inten = np.asarray(fields["intensity"])
        factor = np.exp(rng.normal(0.0, cfg.intensity_noise, size=len(inten)))
        fields["intensity"] = (inten * factor).astype(inten.dtype if inten.dtype.kind == "f" else np.float32)
    xyz, rgb = _widen(xyz, rgb, rng, cfg)
    return PointCloud(xyz, np.zeros(3), rgb, fields)


def _widen(
    xyz: np.ndarray, rgb: np.ndarray | None, rng: np.random.Generator, cfg: AugmentConfig
) -> tuple[np.ndarray, np.ndarray | None]:
    """Step 7 of the module docstring; draws nothing when its options are all 0."""
    if cfg.channel_gain > 0:
        gain = rng.uniform(1.0 - cfg.channel_gain, 1.0 + cfg.channel_gain, size=3)
        if rgb is not None:
            rgb = np.clip(np.rint(rgb * gain), 0, 255).astype(np.uint8)
    if cfg.grayscale_p > 0 and rng.random() < cfg.grayscale_p and rgb is not None:
        luma = np.rint(rgb.astype(np.float64) @ np.array([0.299, 0.587, 0.114]))
        rgb = np.repeat(np.clip(luma, 0, 255).astype(np.uint8)[:, None], 3, axis=1)
    if cfg.point_noise_m > 0:
        sigma = rng.uniform(0.0, cfg.point_noise_m)
        xyz = xyz + rng.normal(0.0, sigma, size=xyz.shape)
    return xyz, rgb
