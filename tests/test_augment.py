"""Training augmentations: seeded, label-preserving, each step within its documented range."""

from __future__ import annotations

import numpy as np
import pytest

from orchard_yield.cloud import PointCloud
from orchard_yield.labels import CANOPY, GROUND
from orchard_yield.training.augment import (
    AugmentConfig,
    affine_matrix,
    augment_tile,
    elastic_distortion,
    ground_center,
    jitter_colors,
)


def _cloud(n=3000, seed=0):
    rng = np.random.default_rng(seed)
    xyz = rng.uniform([0, 0, 0], [4, 2, 3], (n, 3)) + [500.0, 200.0, 30.0]
    sem = np.where(xyz[:, 2] < 30.2, GROUND, CANOPY)
    rgb = rng.integers(0, 256, (n, 3), dtype=np.uint8)
    return PointCloud(xyz, np.zeros(3), rgb, {"semantic": sem, "index": np.arange(n)})


IDENTITY = dict(subsample=(1.0, 1.0), scale=(1.0, 1.0), rotate_z_deg=0, tilt_deg=0, shear=0,
                color_scale=(1.0, 1.0), color_shift=0, hue_shift=0, saturation_shift=0, elastic_magnitude=0)


def test_same_seed_same_result_and_labels_follow_points():
    c = _cloud()
    a = augment_tile(c, np.random.default_rng(5))
    b = augment_tile(c, np.random.default_rng(5))
    d = augment_tile(c, np.random.default_rng(6))
    assert np.array_equal(a.xyz, b.xyz) and np.array_equal(a.rgb, b.rgb)
    assert not np.array_equal(a.xyz[:10], d.xyz[:10]) or len(a) != len(d)
    assert 0.6 * len(c) - 1 <= len(a) <= len(c)
    idx = a.fields["index"]
    assert np.all(np.diff(idx) > 0)  # subsample keeps point order, no duplicates
    assert np.array_equal(a.fields["semantic"], c.fields["semantic"][idx])
    assert np.all(np.isfinite(a.xyz)) and a.rgb.dtype == np.uint8


def test_identity_settings_only_center_on_ground():
    c = _cloud()
    a = augment_tile(c, np.random.default_rng(0), AugmentConfig(**IDENTITY))
    g = c.fields["semantic"] == GROUND
    assert np.allclose(a.xyz, c.xyz - c.xyz[g].mean(0))
    assert np.allclose(a.xyz[g].mean(0), 0, atol=1e-9)
    assert np.array_equal(a.rgb, c.rgb)
    off = augment_tile(c, np.random.default_rng(0), AugmentConfig(enabled=False))
    assert np.allclose(off.xyz, a.xyz) and len(off) == len(c)


def test_ground_center_without_ground_uses_low_percentile():
    xyz = np.random.default_rng(1).uniform(0, 1, (1000, 3))
    c = ground_center(xyz, np.full(1000, CANOPY))
    assert np.isclose(c[2], np.percentile(xyz[:, 2], 2)) and np.allclose(c[:2], xyz[:, :2].mean(0))


def test_affine_matrix_ranges():
    cfg = AugmentConfig()
    for s in range(50):
        t = affine_matrix(np.random.default_rng(s), cfg)
        sv = np.linalg.svd(t, compute_uv=False)
        # scales 0.8..1.2 and shear <= 0.2 per term bound the stretch
        assert 0.8 * 0.4 < sv.min() and sv.max() < 1.2 * 1.6
    # Rotation only: an orthonormal matrix with det 1 and at most 15° tilt of the z axis.
    rot = AugmentConfig(**{**IDENTITY, "rotate_z_deg": 180, "tilt_deg": 15})
    for s in range(20):
        r = affine_matrix(np.random.default_rng(s), rot)
        assert np.allclose(r @ r.T, np.eye(3)) and np.isclose(np.linalg.det(r), 1)
        assert np.degrees(np.arccos(r[2, 2])) <= 15 * np.sqrt(2) + 1e-9


def test_color_jitter_stays_in_range_and_identity_is_identity():
    rgb = np.random.default_rng(2).uniform(0, 1, (500, 3))
    out = jitter_colors(rgb, np.random.default_rng(3), AugmentConfig())
    assert out.min() >= 0 and out.max() <= 1 and not np.allclose(out, rgb)
    same = jitter_colors(rgb, np.random.default_rng(3), AugmentConfig(**IDENTITY))
    assert np.allclose(same, rgb, atol=1e-9)


def test_elastic_distortion_is_smooth_and_bounded():
    rng = np.random.default_rng(4)
    xyz = rng.uniform(0, 1, (4000, 3))
    gran = 0.05
    out = elastic_distortion(xyz, gran, 2 * gran, np.random.default_rng(7))
    d = out - xyz
    assert np.abs(d).max() < 2 * gran * 2  # smoothed unit noise times the magnitude
    assert np.abs(d).max() > 1e-4
    # Smooth: points 2 mm apart (sampled in the same field) move almost alike; far points do not.
    pair = np.concatenate([xyz, xyz + 0.002])
    dp = elastic_distortion(pair, gran, 2 * gran, np.random.default_rng(7)) - pair
    near = np.abs(dp[:4000] - dp[4000:]).mean()
    far = np.abs(dp[:2000] - dp[2000:4000]).mean()
    assert near < 0.2 * far
    assert np.array_equal(elastic_distortion(xyz, gran, 0.0, np.random.default_rng(7)), xyz)


def test_elastic_grid_is_capped():
    xyz = np.random.default_rng(0).uniform(0, 50, (200, 3))  # 50 m at 1 cm would be 1.25e11 cells
    out = elastic_distortion(xyz, 0.01, 0.02, np.random.default_rng(0), max_cells=20_000)
    assert np.all(np.isfinite(out))


def test_bad_config_key_is_rejected():
    with pytest.raises(Exception, match="extra"):
        AugmentConfig(rotation=3)


def test_wider_orchard_options_come_after_the_reference_steps_and_do_what_they_say():
    c = _cloud()
    base = augment_tile(c, np.random.default_rng(3), AugmentConfig(**IDENTITY))
    # gain only: the same points (drawn after every reference step), each channel scaled within bounds
    g = augment_tile(c, np.random.default_rng(3), AugmentConfig(**IDENTITY, channel_gain=0.3))
    assert np.array_equal(g.xyz, base.xyz)
    keep = base.rgb.astype(float) > 40
    ratio = np.where(keep, g.rgb / np.maximum(base.rgb.astype(float), 1), np.nan)
    per_channel = np.nanmedian(ratio, axis=0)
    assert np.all((per_channel > 0.69) & (per_channel < 1.31)) and np.ptp(per_channel) > 0.01
    # grey: every channel equal to the luminance
    grey = augment_tile(c, np.random.default_rng(3), AugmentConfig(**IDENTITY, grayscale_p=1.0))
    assert np.array_equal(grey.rgb[:, 0], grey.rgb[:, 1]) and np.array_equal(grey.rgb[:, 1], grey.rgb[:, 2])
    luma = base.rgb.astype(float) @ [0.299, 0.587, 0.114]
    assert np.abs(grey.rgb[:, 0] - luma).max() <= 0.5 + 1e-9
    # point noise: small displacements, labels and colours unchanged
    n = augment_tile(c, np.random.default_rng(3), AugmentConfig(**IDENTITY, point_noise_m=0.02))
    d = np.linalg.norm(n.xyz - base.xyz, axis=1)
    assert 0 < np.std(n.xyz - base.xyz) <= 0.02 and d.max() < 0.2
    assert np.array_equal(n.rgb, base.rgb) and np.array_equal(n.fields["semantic"], base.fields["semantic"])
    # with every reference step on, the gain changes no point: a reference recipe's draws stay the same
    assert np.array_equal(augment_tile(c, np.random.default_rng(9)).xyz,
                          augment_tile(c, np.random.default_rng(9), AugmentConfig(channel_gain=0.3)).xyz)
