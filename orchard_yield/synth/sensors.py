"""Sensor simulation: points come from rays cast from the sensor's positions into the scene mesh
(Open3D ``RaycastingScene``), so only visible surfaces are sampled, then each sensor's noise.

Profiles (the domain shift of HAPT3D Table I):
- TLS: several static scan positions along the row, angular grid, millimetre range noise.
- UAV: photogrammetry from nadir and 45/135 degree oblique views at ~20 m; a point needs a second
  view that sees it (multi-view), so the lower canopy is sparse; centimetre noise, colour noise.
- UGV: RealSense-like depth frames from a robot on one side of the row: depth noise growing with
  range squared, max range, holes, grazing-angle dropouts.
- SFM: ground-level photogrammetry: clumpy density, floating outliers (labelled void), colour
  bleeding (neighbour colours mixed in, visible at fruit edges)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from orchard_yield.cloud import PointCloud
from orchard_yield.errors import InputError
from orchard_yield.labels import APPLE, GROUND, VOID
from orchard_yield.synth.scene import MATERIALS, Scene
from orchard_yield.synth.texture import fbm, value_noise

SENSOR_NAMES = ("TLS", "UAV", "UGV", "SFM")
SUN = np.array([0.35, -0.45, 0.82]) / np.linalg.norm([0.35, -0.45, 0.82])


@dataclass
class Hits:
    xyz: np.ndarray  # (N, 3) float64
    normal: np.ndarray  # (N, 3) unit, facing the ray origin
    tri: np.ndarray  # (N,) triangle index
    uv: np.ndarray  # (N, 2) barycentric
    t: np.ndarray  # (N,) range (m)
    ray: np.ndarray  # (N,) index of the ray that produced the hit
    dirs: np.ndarray  # (N, 3) unit ray directions
    n_rays: int = 0  # rays cast to get these hits
    group: np.ndarray | None = None  # (N,) scan position / frame / camera of each hit (after _merge)


def cast(scene: Scene, origins: np.ndarray, dirs: np.ndarray, in_box: bool = True) -> Hits:
    """First hits of rays (origins (N,3) or (3,), directions (N,3), normalised here); misses (and,
    with ``in_box``, hits outside the tile box) dropped."""
    import open3d as o3d

    dirs = np.asarray(dirs, dtype=np.float64)
    dirs = dirs / np.linalg.norm(dirs, axis=1, keepdims=True)
    origins = np.broadcast_to(np.asarray(origins, dtype=np.float64), dirs.shape)
    rays = np.concatenate([origins, dirs], axis=1).astype(np.float32)
    ans = scene.raycaster().cast_rays(o3d.core.Tensor(rays), nthreads=1)
    t = ans["t_hit"].numpy()
    ok = np.isfinite(t)
    if in_box:
        p = (origins + np.where(ok, t, 0)[:, None] * dirs).astype(np.float64)
        ok &= _in_box(scene, p)
    idx = np.flatnonzero(ok)
    t = t[ok].astype(np.float64)
    d = dirs[idx]
    xyz = origins[idx] + t[:, None] * d
    n = ans["primitive_normals"].numpy()[ok].astype(np.float64)
    n *= np.where(np.sum(n * d, axis=1) > 0, -1.0, 1.0)[:, None]
    tri = ans["primitive_ids"].numpy()[ok].astype(np.int64)
    uv = ans["primitive_uvs"].numpy()[ok].astype(np.float64)
    hits = Hits(xyz, n, tri, uv, t, idx, d, len(dirs))
    _snap_apples(scene, hits)
    return hits


def _snap_apples(scene: Scene, h: Hits) -> None:
    """Move apple hits onto the true sphere (the mesh is a 12x8 facet approximation)."""
    is_apple = (scene.tri_sem[h.tri] == APPLE) & (scene.tri_inst[h.tri] > 0)  # context-row apples stay facets
    if not is_apple.any() or len(scene.apples) == 0:
        return
    inst = scene.tri_inst[h.tri[is_apple]]
    row = np.searchsorted(scene.apples[:, 0], inst)
    c = scene.apples[row, 2:5]
    r = scene.apples[row, 5]
    v = h.xyz[is_apple] - c
    nv = v / np.linalg.norm(v, axis=1, keepdims=True)
    h.xyz[is_apple] = c + r[:, None] * nv
    h.normal[is_apple] = nv


def occluded(scene: Scene, points: np.ndarray, normals: np.ndarray, targets: np.ndarray | None = None,
             direction: np.ndarray | None = None, tolerance: float = 0.0) -> np.ndarray:
    """True where the segment from each point (lifted 5 mm along its normal, and ``tolerance`` m
    towards the target) to ``targets`` (or along ``direction``, to infinity) hits the scene
    (an any-hit test, cheaper than first hits)."""
    import open3d as o3d

    start = points + 0.005 * normals
    if targets is not None:
        if tolerance > 0:
            u = targets - start
            start = start + tolerance * u / np.linalg.norm(u, axis=1, keepdims=True)
        d = targets - start  # un-normalised: t = 1 at the target
        tfar = 0.995
    else:
        d = np.broadcast_to(direction, start.shape)
        start = start + tolerance * d / np.linalg.norm(direction)
        tfar = np.inf
    rays = np.concatenate([start, d], axis=1).astype(np.float32)
    return scene.raycaster().test_occlusions(o3d.core.Tensor(rays), tfar=tfar, nthreads=1).numpy().astype(bool)


def surface_color(scene: Scene, h: Hits, shadows: bool = True) -> np.ndarray:
    """Colour (0..1) at hits: interpolated vertex colour x procedural texture x sun shading."""
    tri = scene.triangles[h.tri]
    u, v = h.uv[:, 0:1], h.uv[:, 1:2]
    col = (1 - u - v) * scene.vcolor[tri[:, 0]] + u * scene.vcolor[tri[:, 1]] + v * scene.vcolor[tri[:, 2]]
    mat = scene.tri_material[h.tri]
    tex = np.ones(len(col))
    for m, (amp, scale) in MATERIALS.items():
        sel = mat == m
        if sel.any():
            p = h.xyz[sel]
            tex[sel] = 1 + amp * 2 * (fbm(p, scale, scene.texture_seed + 97 * m, octaves=3) - 0.5)
    col = col * tex[:, None]
    lt = scene.params.get("light")
    if lt is not None:  # randomised scenes: their own sun, ambient and direct light, shadow depth, tint
        sun = np.asarray(lt["sun"], dtype=np.float64)
        lam = np.abs(h.normal @ sun)
        light = lt["ambient"] + lt["direct"] * lam
        if shadows and len(h.xyz):
            light = np.where(occluded(scene, h.xyz, h.normal, direction=sun), light - lt["shadow"] * lt["direct"] * lam, light)
        return np.clip(col * light[:, None] * np.asarray(lt["tint"])[None], 0, 1)
    lam = np.abs(h.normal @ SUN)
    light = 0.6 + 0.6 * lam
    if shadows and len(h.xyz):
        light = np.where(occluded(scene, h.xyz, h.normal, direction=SUN), 0.5 + 0.1 * lam, light)
    return np.clip(col * light[:, None], 0, 1)


# ----------------------------------------------------------------------------- ray patterns
def _look_rays(cam: np.ndarray, target: np.ndarray, half_w: float, half_h: float, n: int,
               rng: np.random.Generator) -> np.ndarray:
    """Directions from ``cam`` to points spread uniformly over a plane through ``target`` facing the
    camera (half extents in m): pixel-like sampling of the part of the image that shows the row."""
    f = target - cam
    f /= np.linalg.norm(f)
    right = np.cross(f, [0.0, 0.0, 1.0])
    if np.linalg.norm(right) < 1e-6:
        right = np.array([1.0, 0.0, 0.0])
    right /= np.linalg.norm(right)
    up = np.cross(right, f)
    a = rng.uniform(-half_w, half_w, n)
    b = rng.uniform(-half_h, half_h, n)
    return target[None] + a[:, None] * right[None] + b[:, None] * up[None] - cam[None]


def _in_box(scene: Scene, xyz: np.ndarray) -> np.ndarray:
    b = scene.box
    return ((xyz[:, 0] >= b[0]) & (xyz[:, 0] <= b[1]) & (xyz[:, 1] >= b[2]) & (xyz[:, 1] <= b[3])
            & (xyz[:, 2] >= b[4]) & (xyz[:, 2] <= b[5]))  # fmt: skip


def _alley(scene: Scene) -> float:
    """Sensor distance from the row relative to the default 3.2 m rows (1.0 for default scenes)."""
    rs = scene.params.get("row_spacing")
    return 1.0 if rs is None else float(rs) / 3.2


def _rand(rng: np.random.Generator, randomize: bool, lo: float, hi: float, default: float) -> float:
    return float(np.exp(rng.uniform(np.log(lo), np.log(hi)))) if randomize else default


# ----------------------------------------------------------------------------- profiles
def _tls(scene: Scene, rng: np.random.Generator, n_rays: int, randomize: bool):
    b = scene.box
    n_pos = int(rng.integers(2, 7)) if randomize else int(rng.integers(3, 5))
    xs = np.linspace(b[0] - 0.5, b[1] + 0.5, n_pos) + rng.normal(0, 0.3, n_pos)
    side = np.where(np.arange(n_pos) % 2 == 0, 1.0, -1.0) * rng.choice([-1.0, 1.0])
    ys = side * rng.uniform(1.1, 1.6, n_pos) * _alley(scene)
    zs = scene.ground_z(xs, ys) + rng.uniform(1.3, 1.8, n_pos)
    per = n_rays // n_pos
    # regular angular grid (azimuth x elevation -70..+80 degrees), jittered start per scan
    el_span = np.radians(150)
    step = np.sqrt(2 * np.pi * el_span / per)
    hits, gains = [], []
    for k in range(n_pos):
        az = np.arange(rng.uniform(0, step), 2 * np.pi, step)
        el = np.arange(np.radians(-70), np.radians(80), step)
        A, E = np.meshgrid(az, el)
        d = np.stack([np.cos(E) * np.cos(A), np.cos(E) * np.sin(A), np.sin(E)], -1).reshape(-1, 3)
        h = cast(scene, np.array([xs[k], ys[k], zs[k]]), d)
        hits.append(h)
        gains.append(np.full(len(h.t), rng.uniform(0.9, 1.1)))
    h = _merge(hits)
    noise = _rand(rng, randomize is True, 0.5, 6.0, 1.0)
    return h, {"range_sigma": 0.002 * noise, "xyz_sigma": 0.001 * noise,
               "color_sigma": _rand(rng, randomize, 0.005, 0.06, 0.012), "gain": np.concatenate(gains)}  # fmt: skip


def _merge(hs: list[Hits]) -> Hits:
    off = np.cumsum([0] + [int(h.ray.max()) + 1 if len(h.ray) else 0 for h in hs[:-1]])
    return Hits(
        np.concatenate([h.xyz for h in hs]), np.concatenate([h.normal for h in hs]),
        np.concatenate([h.tri for h in hs]), np.concatenate([h.uv for h in hs]),
        np.concatenate([h.t for h in hs]), np.concatenate([h.ray + o for h, o in zip(hs, off)]),
        np.concatenate([h.dirs for h in hs]), sum(h.n_rays for h in hs),
        np.concatenate([np.full(len(h.t), i) for i, h in enumerate(hs)]),
    )  # fmt: skip


def _multiview(scene: Scene, rng: np.random.Generator, hits: list[Hits], cams: np.ndarray, need: float,
               near: int | None = None, views: int = 2, tolerance: float = 0.0) -> Hits:
    """Keep hits that ``views - 1`` more randomly chosen cameras (within ``near`` places in the flight
    order, when given) also see (photogrammetry needs several views); plant points in shadow or
    under cover survive with probability 0.5 and ``need``. Another view counts when nothing blocks it
    farther than ``tolerance`` from the point (patch matching works at that scale)."""
    h = _merge(hits)
    own = np.concatenate([np.full(len(x.t), i) for i, x in enumerate(hits)])
    vis = np.ones(len(own), bool)
    for _ in range(views - 1):
        if near:
            step = rng.integers(1, near + 1, len(own)) * rng.choice([-1, 1], len(own))
            other = np.clip(own + step, 0, len(cams) - 1)
            other = np.where(other == own, own - step, other)
        else:
            other = (own + rng.integers(1, len(cams), len(own))) % len(cams)
        target = cams[other]
        facing = np.sum((target - h.xyz) * h.normal, axis=1) > 0
        vis &= facing
        vis[vis] &= ~occluded(scene, h.xyz[vis], h.normal[vis], targets=target[vis], tolerance=tolerance)
    # plant parts in sun shadow or under cover (low light and contrast) often fail to match;
    # the ground keeps its texture in shadow
    p_keep = np.ones(len(own))
    sel = vis & (scene.tri_sem[h.tri] != GROUND)
    shadow = occluded(scene, h.xyz[sel], h.normal[sel], direction=SUN)
    covered = occluded(scene, h.xyz[sel], h.normal[sel], direction=np.array([0.0, 0.0, 1.0]), tolerance=0.25)
    p_keep[sel] = np.where(covered, need, np.where(shadow, 0.5, 1.0))
    keep = vis & (rng.uniform(size=len(vis)) < p_keep)
    return _subset(h, keep)


def _subset(h: Hits, sel: np.ndarray) -> Hits:
    return Hits(h.xyz[sel], h.normal[sel], h.tri[sel], h.uv[sel], h.t[sel], h.ray[sel], h.dirs[sel], h.n_rays,
                None if h.group is None else h.group[sel])


def _uav(scene: Scene, rng: np.random.Generator, n_rays: int, randomize: bool):
    b = scene.box
    alt = _rand(rng, randomize, 12.0, 35.0, rng.uniform(18.0, 22.0))
    cx = (b[0] + b[1]) / 2
    half_len = (b[1] - b[0]) / 2 + 0.3
    n_along = 4
    xs = np.linspace(b[0] - 2, b[1] + 2, n_along)
    cams, targets = [], []
    for x in xs:
        cams.append([x, rng.normal(0, 1.0), alt])  # nadir (90 degrees)
        targets.append([cx, 0.0, 1.2])
        for sgn in (-1.0, 1.0):  # obliques at 45 and 135 degrees across the row
            cams.append([x, sgn * alt, alt])
            targets.append([cx, 0.0, 1.2])
    cams = np.array(cams) + rng.normal(0, 0.3, (len(cams), 3))
    targets = np.array(targets)
    per = n_rays // len(cams)
    hits = []
    for c, tg in zip(cams, targets):
        d = _look_rays(c, tg, half_len, 2.5, per, rng)
        hits.append(cast(scene, c, d))
    h = _multiview(scene, rng, hits, cams, need=_rand(rng, randomize, 0.02, 0.3, 0.04), views=2,
                   tolerance=0.05)
    noise = _rand(rng, randomize is True, 0.4, 3.0, 1.0)
    return h, {"range_sigma": 0.02 * noise, "xyz_sigma": 0.008 * noise,
               "color_sigma": _rand(rng, randomize, 0.02, 0.10, 0.05), "gain": rng.uniform(0.85, 1.15, len(h.t))}  # fmt: skip


def _ugv(scene: Scene, rng: np.random.Generator, n_rays: int, randomize: bool):
    b = scene.box
    side = float(rng.choice([-1.0, 1.0]))
    dist = rng.uniform(0.9, 1.4) * _alley(scene)
    height = rng.uniform(0.6, 1.2)
    pitch = np.radians(rng.uniform(-12, 10))
    step = rng.uniform(0.15, 0.35)
    fxs = np.arange(b[0] - 0.6, b[1] + 0.6, step)
    hfov, vfov = np.radians(87) / 2, np.radians(58) / 2
    per = max(1000, n_rays // len(fxs))
    w = int(np.sqrt(per * 1.5))
    hgt = max(2, per // w)
    max_range = _rand(rng, randomize, 2.5, 6.0, 4.0)
    hits = []
    for k, fx in enumerate(fxs):
        cam = np.array([fx, -side * dist, 0.0])
        cam[2] = scene.ground_z(cam[0:1], cam[1:2])[0] + height + rng.normal(0, 0.01)
        fwd = np.array([0.0, side * np.cos(pitch), np.sin(pitch)])
        right = np.cross(fwd, [0.0, 0.0, 1.0])
        right /= np.linalg.norm(right)
        up = np.cross(right, fwd)
        px = np.tan(hfov) * ((np.arange(w) + 0.5) / w * 2 - 1)
        py = np.tan(vfov) * ((np.arange(hgt) + 0.5) / hgt * 2 - 1)
        PX, PY = np.meshgrid(px, py)
        d = fwd[None] + PX.reshape(-1, 1) * right[None] + PY.reshape(-1, 1) * up[None]
        h = cast(scene, cam, d)
        depth = h.t * (h.dirs @ fwd)
        # holes: blobs in image space (IR speckle failures), grazing-angle and random dropouts
        pix = np.column_stack([PX.ravel()[h.ray] * 20, PY.ravel()[h.ray] * 20, np.full(len(h.t), k * 7.0)])
        blob = value_noise(pix, 1.0, scene.texture_seed + 5)
        graze = np.abs(np.sum(h.normal * h.dirs, axis=1))
        keep = (depth < max_range) & (blob > 0.22) & (graze > rng.uniform(0, 0.25, len(graze)))
        keep &= rng.uniform(size=len(keep)) > 0.03
        h = _subset(h, keep)
        hits.append(h)
    h = _merge(hits)
    noise = _rand(rng, randomize is True, 0.4, 3.0, 1.0)
    depth_sigma = (0.002 + 0.006 * h.t**2) * noise
    return h, {"range_sigma": depth_sigma, "xyz_sigma": 0.001 * noise,
               "color_sigma": _rand(rng, randomize, 0.01, 0.08, 0.03), "gain": rng.uniform(0.9, 1.1, len(h.t)),
               "side": side}  # fmt: skip


def _sfm(scene: Scene, rng: np.random.Generator, n_rays: int, randomize: bool):
    b = scene.box
    cx = (b[0] + b[1]) / 2
    cams, targets = [], []
    for sgn in (-1.0, 1.0):
        for z in (0.8, 2.0):
            for x in np.arange(b[0] - 0.5, b[1] + 0.6, 0.5):
                cams.append([x, sgn * rng.uniform(1.2, 1.6) * _alley(scene), z])
                targets.append([x + rng.normal(0, 0.2), 0.0, z * 0.8 + 0.3])
    cams = np.array(cams)
    cams[:, 2] += scene.ground_z(cams[:, 0], cams[:, 1])
    per = n_rays // len(cams)
    hits = [cast(scene, c, _look_rays(c, np.array(tg), 1.4, 1.2, per, rng)) for c, tg in zip(cams, targets)]
    h = _multiview(scene, rng, hits, cams, need=_rand(rng, randomize, 0.2, 0.8, 0.5), near=4,
                   tolerance=0.015)
    # clumpy density: keep with a probability from a smooth noise field
    clump = fbm(h.xyz, _rand(rng, randomize, 0.1, 0.5, 0.25), scene.texture_seed + 71, octaves=2)
    strength = _rand(rng, randomize, 1.5, 8.0, 3.5)
    p = np.exp(strength * (clump - clump.max()))
    h = _subset(h, rng.uniform(size=len(p)) < p / np.quantile(p, 0.8))
    noise = _rand(rng, randomize is True, 0.4, 3.0, 1.0)
    _ = cx
    return h, {"range_sigma": 0.006 * noise, "xyz_sigma": 0.003 * noise,
               "color_sigma": _rand(rng, randomize, 0.01, 0.06, 0.025), "gain": rng.uniform(0.9, 1.1, len(h.t)),
               "outliers": _rand(rng, randomize, 0.003, 0.05, 0.015), "bleed": rng.uniform(0.3, 0.7)}  # fmt: skip


_PROFILES = {"TLS": _tls, "UAV": _uav, "UGV": _ugv, "SFM": _sfm}
_HIT_RATE = {"TLS": 0.3, "UAV": 0.3, "UGV": 0.4, "SFM": 0.15}


def simulate(scene: Scene, sensor: str, n_points: int, rng: np.random.Generator, randomize: bool | str = False,
             effects: dict | None = None, intensity: dict | None = None) -> PointCloud:
    """Point cloud of ``scene`` as ``sensor`` sees it, about ``n_points`` points (exactly, when the
    sensor yields enough), with fields semantic/instance/tree (training ids; void for outliers).

    ``randomize`` True widens the profile's own noise, viewpoints and density (0.1.0 ``--random``);
    ``"ranges"`` widens viewpoints and colour noise only, the range noise then coming from
    ``effects["range_noise"]`` alone. ``effects`` (randomised mode, see ranges.yaml ``sensor``): range_noise, mixed_pixels,
    beam_divergence, drift, sfm_smear, sfm_holes; ``intensity`` (see ``lidar_intensity``) adds a
    float ``intensity`` field in 0..1. Both draw from their own generator (``effects["rng"]``), so
    the rest of the cloud is the one ``rng`` alone gives."""
    sensor = sensor.upper()
    if sensor not in _PROFILES:
        raise InputError(f"unknown sensor '{sensor}'", f"use one of {', '.join(SENSOR_NAMES)}")
    if n_points < 100:
        raise InputError(f"--points {n_points} is too small", "use at least 100 points")
    state = rng.bit_generator.state
    # pilot run at a tenth of the rays to measure the yield (points per ray), then the real run
    rays = max(2000, int(n_points / _HIT_RATE[sensor] * 0.1))
    for _ in range(4):
        rng.bit_generator.state = state
        h, par = _PROFILES[sensor](scene, rng, rays, randomize)
        got = len(h.t)
        if got >= n_points:
            break
        rays = int(max(rays, h.n_rays) * min(n_points * 1.08 / max(got, 1), 50.0))
    inside = _in_box(scene, h.xyz)
    erng = None if effects is None else effects["rng"]
    if effects is not None and sensor in ("SFM", "UAV") and effects["sfm_holes"] > 0 and inside.any():
        # photogrammetric holes: blobs of surface (10-40 cm) where matching fails
        hole = value_noise(h.xyz, erng.uniform(0.1, 0.4), scene.texture_seed + 313)
        inside &= hole >= np.quantile(hole[inside], effects["sfm_holes"])
    h = _subset(h, inside)
    for k in ("gain", "range_sigma"):
        if isinstance(par.get(k), np.ndarray):
            par[k] = par[k][inside]
    if len(h.t) > n_points:
        pick = np.sort(rng.choice(len(h.t), n_points, replace=False))
        h = _subset(h, pick)
        for k in ("gain", "range_sigma"):
            if isinstance(par.get(k), np.ndarray):
                par[k] = par[k][pick]
    if effects is not None and sensor in ("TLS", "UGV") and effects["mixed_pixels"] > 0:
        h = mixed_pixels(scene, h, erng, effects["mixed_pixels"], effects["beam_divergence"] * 1e-3)
    if effects is not None:
        par["range_sigma"] = par["range_sigma"] * effects["range_noise"]
        par["xyz_sigma"] = par["xyz_sigma"] * effects["range_noise"]
    col = surface_color(scene, h)
    sem = scene.tri_sem[h.tri].copy()
    inst = scene.tri_inst[h.tri].copy()
    tree = scene.tri_tree[h.tri].copy()
    n = len(h.t)
    xyz = h.xyz + (rng.normal(0, 1, n) * par["range_sigma"])[:, None] * h.dirs
    xyz += rng.normal(0, par["xyz_sigma"], (n, 3))
    col = col * np.asarray(par["gain"]).reshape(-1, 1)
    if "bleed" in par and n > 10:
        from scipy.spatial import cKDTree

        _, nb = cKDTree(h.xyz).query(h.xyz, k=10)
        col = (1 - par["bleed"]) * col + par["bleed"] * col[nb].mean(axis=1)
    col = col + rng.normal(0, par["color_sigma"], col.shape)
    if "outliers" in par:
        n_out = int(par["outliers"] * n)
        idx = rng.choice(n, n_out, replace=False)
        xyz[idx] -= h.dirs[idx] * rng.uniform(0.05, 0.6, n_out)[:, None]  # floaters in front of surfaces
        xyz[idx] += rng.normal(0, 0.03, (n_out, 3))
        col[idx] = np.clip(col[idx] * 0.6 + rng.uniform(0.3, 0.9, (n_out, 1)) * 0.4, 0, 1)
        sem[idx], inst[idx], tree[idx] = VOID, 0, 0
    if effects is not None:
        xyz = _drift(scene, h, xyz, sensor, effects["drift"], erng)
        if sensor in ("SFM", "UAV") and effects["sfm_smear"] > 0:  # depth smear along the view ray
            xyz += h.dirs * erng.laplace(0, effects["sfm_smear"], n)[:, None]
    rgb = np.clip(np.rint(col * 255), 0, 255).astype(np.uint8)
    fields = {"semantic": sem, "instance": inst, "tree": tree}
    if intensity is not None:
        fields["intensity"] = lidar_intensity(scene, h, intensity, sensor, intensity["rng"])
    return PointCloud(xyz, np.zeros(3), rgb, fields)


# ----------------------------------------------------------------------------- effects
def mixed_pixels(scene: Scene, h: Hits, rng: np.random.Generator, p: float, divergence: float) -> Hits:
    """Mixed pixels: where a beam footprint (``divergence`` rad) straddles two surfaces more than
    3 cm apart in range, a share ``p`` of the returns lands between them, on the ray, at a random
    mix of the two ranges (when that stays inside the tile); the point takes the labels of the
    surface it lies nearer to."""
    from orchard_yield.synth.scene import _frame

    n = len(h.t)
    if n == 0:
        return h
    origin = h.xyz - h.t[:, None] * h.dirs
    u, w = _frame(h.dirs)
    ang = rng.uniform(0, 2 * np.pi, n)
    off = (np.cos(ang)[:, None] * u + np.sin(ang)[:, None] * w) * divergence
    h2 = cast(scene, origin, h.dirs + off, in_box=False)
    t2 = np.full(n, np.inf)
    t2[h2.ray] = h2.t
    j = np.full(n, -1)
    j[h2.ray] = np.arange(len(h2.t))
    mix = np.isfinite(t2) & (np.abs(t2 - h.t) > 0.03) & (rng.uniform(size=n) < p)
    wgt = rng.uniform(size=n)
    tn = np.where(mix, wgt * h.t + (1 - wgt) * np.where(np.isfinite(t2), t2, h.t), h.t)
    mix &= _in_box(scene, origin + tn[:, None] * h.dirs)  # a mix with a surface beyond the tile stays unmixed
    tn = np.where(mix, tn, h.t)
    other = mix & (wgt < 0.5)
    out = _subset(h, np.arange(n))
    out.xyz = origin + tn[:, None] * h.dirs
    out.t = tn
    out.tri[other] = h2.tri[j[other]]
    out.normal[other] = h2.normal[j[other]]
    out.uv[other] = h2.uv[j[other]]
    return out


def _drift(scene: Scene, h: Hits, xyz: np.ndarray, sensor: str, drift: float, rng: np.random.Generator) -> np.ndarray:
    """Registration drift: each TLS scan shifted and turned on its own; UGV frames along a random
    walk; photogrammetry (UAV, SFM) bent by a smooth field (metres ``drift``)."""
    if drift <= 0 or len(xyz) == 0:
        return xyz
    grp = h.group if h.group is not None else np.zeros(len(xyz), int)
    ng = int(grp.max()) + 1
    if sensor == "TLS":
        off = rng.normal(0, drift, (ng, 3))
        yaw = rng.normal(0, drift / 3, ng)  # rad: ~drift at 3 m
        c = xyz.mean(axis=0)
        a = yaw[grp]
        d = xyz - c
        rot = np.column_stack([np.cos(a) * d[:, 0] - np.sin(a) * d[:, 1], np.sin(a) * d[:, 0] + np.cos(a) * d[:, 1], d[:, 2]])
        return c + rot + off[grp]
    if sensor == "UGV":
        walk = np.cumsum(rng.normal(0, drift / np.sqrt(max(ng, 1)), (ng, 3)), axis=0)
        return xyz + (walk - walk.mean(axis=0))[grp]
    seed = scene.texture_seed + 577
    disp = np.column_stack([2 * fbm(xyz, 3.0, seed + 17 * i, octaves=2) - 1 for i in range(3)])
    return xyz + drift * disp


def lidar_intensity(scene: Scene, h: Hits, par: dict, sensor: str, rng: np.random.Generator) -> np.ndarray:
    """LiDAR return intensity (0..1, float32): reflectance of the hit material (``par["reflectance"]``;
    ground blends soil and grass by the surface colour, with the material's texture) x
    cos(incidence)^incidence_exponent x (1 + r / r0)^-range_exponent x (1 + noise N(0, 1)), clipped:
    r0 = 5 m for ground sensors, 30 m for the UAV."""
    from orchard_yield.synth.orchards import MAT_NET
    from orchard_yield.synth.scene import MAT_APPLE, MAT_BARK, MAT_GRASS, MAT_GROUND, MAT_LEAF, MAT_POLE

    ref = par["reflectance"]
    n = len(h.t)
    mat = scene.tri_material[h.tri]
    rho = np.zeros(n)
    for m, key in ((MAT_LEAF, "leaf"), (MAT_APPLE, "apple"), (MAT_BARK, "bark"), (MAT_POLE, "pole"),
                   (MAT_GRASS, "grass"), (MAT_NET, "net")):  # fmt: skip
        rho[mat == m] = ref[key]
    g = mat == MAT_GROUND
    if g.any():
        tri = scene.triangles[h.tri[g]]
        u, v = h.uv[g, 0:1], h.uv[g, 1:2]
        col = (1 - u - v) * scene.vcolor[tri[:, 0]] + u * scene.vcolor[tri[:, 1]] + v * scene.vcolor[tri[:, 2]]
        grass = np.clip((col[:, 1] - col[:, 0]) / 0.15, 0, 1)
        rho[g] = (1 - grass) * ref["soil"] + grass * ref["grass"]
    for m, (amp, scale) in MATERIALS.items():
        sel = mat == m
        if sel.any():
            rho[sel] *= 1 + 0.5 * amp * 2 * (fbm(h.xyz[sel], scale, scene.texture_seed + 211 * m, octaves=2) - 0.5)
    cos_i = np.abs(np.sum(h.normal * h.dirs, axis=1))
    r0 = 30.0 if sensor == "UAV" else 5.0
    val = rho * cos_i ** par["incidence_exponent"] * (1 + h.t / r0) ** (-par["range_exponent"])
    val = val * (1 + rng.normal(0, par["noise"], n))
    return np.clip(val, 0, 1).astype(np.float32)
