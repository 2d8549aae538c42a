"""Procedural orchard-row scene: one triangle mesh with per-triangle labels and per-vertex colours.

A row of high-density apple trees along x (local metres, ground near z = 0): sloped, bumpy ground
with a soil strip under the trees and grass in the alleys, leaning tapering trunks that continue as
the central leader, short drooping laterals, foliage as leaf clusters (neighbouring canopies
overlap), apples as spheres hanging in and on the canopy (some touching in clusters), trellis poles
and wires (class pole). Every parameter is drawn from the generator passed in, so a seed fixes the
scene exactly."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from orchard_yield.labels import APPLE, CANOPY, GROUND, POLE, TRUNK
from orchard_yield.synth.texture import fbm

ROW_SPACING = 3.2  # m between rows
ROW_HALF_WIDTH = ROW_SPACING / 2  # tile extent across the row (m)


@dataclass
class Tree:
    tree_id: int
    trunk_instance: int
    base: np.ndarray  # (3,) trunk base on the ground
    height: float
    apples: list[int] = field(default_factory=list)  # apple instance ids


@dataclass
class Scene:
    """Triangle mesh with labels. ``tri_*`` are per triangle, ``vcolor`` per vertex (RGB 0..1);
    ``apples`` rows are (instance, tree, cx, cy, cz, radius); ``box`` the tile's (xmin, xmax, ymin,
    ymax, zmin, zmax) in which points are kept."""

    vertices: np.ndarray
    triangles: np.ndarray
    vcolor: np.ndarray
    tri_sem: np.ndarray
    tri_inst: np.ndarray
    tri_tree: np.ndarray
    tri_material: np.ndarray  # texture class per triangle (see MATERIALS)
    apples: np.ndarray
    trees: list[Tree]
    box: np.ndarray
    texture_seed: int
    params: dict
    _raycaster: object = None

    def raycaster(self):
        """The Open3D ``RaycastingScene`` of the mesh (built once, single-threaded for reproducibility)."""
        if self._raycaster is None:
            import open3d as o3d

            rc = o3d.t.geometry.RaycastingScene(nthreads=1)
            rc.add_triangles(self.vertices.astype(np.float32), self.triangles.astype(np.uint32))
            self._raycaster = rc
        return self._raycaster

    def ground_z(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        return ground_height(self.params["ground"], x, y)


# texture classes: (noise amplitude, spatial scale in m) applied per point/pixel
MATERIALS = {0: (0.45, 0.08), 1: (0.30, 0.012), 2: (0.10, 0.015), 3: (0.35, 0.01), 4: (0.15, 0.05), 5: (0.35, 0.02)}
MAT_GROUND, MAT_LEAF, MAT_APPLE, MAT_BARK, MAT_POLE, MAT_GRASS = 0, 1, 2, 3, 4, 5


class _MeshBuilder:
    def __init__(self) -> None:
        self.v: list[np.ndarray] = []
        self.t: list[np.ndarray] = []
        self.c: list[np.ndarray] = []
        self.lab: list[np.ndarray] = []
        self.nv = 0

    def add(self, verts, tris, colors, sem, inst=0, tree=0, material=0) -> None:
        verts = np.asarray(verts, dtype=np.float64)
        tris = np.asarray(tris, dtype=np.int64)
        colors = np.broadcast_to(np.asarray(colors, dtype=np.float64), verts.shape)
        self.v.append(verts)
        self.t.append(tris + self.nv)
        self.c.append(np.clip(colors, 0, 1))
        lab = np.empty((len(tris), 4), dtype=np.int32)
        lab[:] = (sem, inst, tree, material)
        self.lab.append(lab)
        self.nv += len(verts)

    def add_labeled(self, verts, tris, colors, lab) -> None:
        self.v.append(np.asarray(verts, dtype=np.float64))
        self.t.append(np.asarray(tris, dtype=np.int64) + self.nv)
        self.c.append(np.asarray(colors, dtype=np.float64))
        self.lab.append(np.asarray(lab, dtype=np.int32))
        self.nv += len(verts)

    def arrays(self):
        lab = np.concatenate(self.lab)
        return (np.concatenate(self.v), np.concatenate(self.t), np.concatenate(self.c), lab)


# ----------------------------------------------------------------------------- primitives
def _frame(axis: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Two unit vectors orthogonal to each row of ``axis`` (K, 3)."""
    ref = np.where(np.abs(axis[:, 2:3]) < 0.9, [[0.0, 0.0, 1.0]], [[1.0, 0.0, 0.0]])
    u = np.cross(axis, ref)
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    w = np.cross(axis, u)
    return u, w


def tube(points: np.ndarray, radii: np.ndarray, sides: int, cap: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """A tapered tube along a polyline (K, 3) with radii (K,): vertices and triangles."""
    points = np.asarray(points, dtype=np.float64)
    k = len(points)
    axis = np.gradient(points, axis=0)
    axis /= np.linalg.norm(axis, axis=1, keepdims=True)
    u, w = _frame(axis)
    ang = np.linspace(0, 2 * np.pi, sides, endpoint=False)
    ring = np.cos(ang)[None, :, None] * u[:, None, :] + np.sin(ang)[None, :, None] * w[:, None, :]
    verts = (points[:, None, :] + radii[:, None, None] * ring).reshape(-1, 3)
    i = np.arange(k - 1)[:, None]
    j = np.arange(sides)[None, :]
    a = i * sides + j
    b = i * sides + (j + 1) % sides
    c = a + sides
    d = b + sides
    tris = np.concatenate([np.stack([a, b, d], -1).reshape(-1, 3), np.stack([a, d, c], -1).reshape(-1, 3)])
    if cap:
        top = len(verts)
        verts = np.vstack([verts, points[-1:]])
        last = (k - 1) * sides + np.arange(sides)
        tris = np.vstack([tris, np.stack([last, np.roll(last, -1), np.full(sides, top)], -1)])
    return verts, tris


def _unit_sphere() -> tuple[np.ndarray, np.ndarray]:
    """UV sphere (12 x 8 facets); apple hits are snapped onto the true sphere afterwards."""
    n_lon, n_lat = 12, 8
    th = np.linspace(0, np.pi, n_lat + 1)[1:-1]
    ph = np.linspace(0, 2 * np.pi, n_lon, endpoint=False)
    ring = np.stack(
        [np.sin(th)[:, None] * np.cos(ph)[None], np.sin(th)[:, None] * np.sin(ph)[None],
         np.cos(th)[:, None] * np.ones_like(ph)[None]], -1
    ).reshape(-1, 3)  # fmt: skip
    verts = np.vstack([[0, 0, 1.0], ring, [0, 0, -1.0]])
    tris = []
    for j in range(n_lon):
        tris.append((0, 1 + j, 1 + (j + 1) % n_lon))
    for i in range(n_lat - 2):
        for j in range(n_lon):
            a = 1 + i * n_lon + j
            b = 1 + i * n_lon + (j + 1) % n_lon
            tris += [(a, a + n_lon, b), (b, a + n_lon, b + n_lon)]
    bottom = len(verts) - 1
    base = 1 + (n_lat - 2) * n_lon
    for j in range(n_lon):
        tris.append((base + j, bottom, base + (j + 1) % n_lon))
    return verts, np.array(tris)


_SPHERE_V, _SPHERE_T = _unit_sphere()


# ----------------------------------------------------------------------------- ground
def ground_height(g: dict, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    z = g["slope_x"] * x + g["slope_y"] * y
    for amp, kx, ky, ph in g["modes"]:
        z = z + amp * np.sin(kx * x + ky * y + ph)
    # the tree strip is slightly raised (a ridge), as in many planted rows
    return z + g["ridge"] * np.exp(-((row_distance(y, g.get("row_spacing", ROW_SPACING)) / 0.5) ** 2))


def row_distance(y: np.ndarray, spacing: float = ROW_SPACING) -> np.ndarray:
    """Distance across to the nearest tree row (rows at y = 0, +-``spacing``, ...)."""
    return np.abs(np.mod(np.asarray(y) + spacing / 2, spacing) - spacing / 2)


def _ground(mb: _MeshBuilder, rng: np.random.Generator, g: dict, x0, x1, y0, y1, tex_seed: int) -> None:
    step = 0.08 if max(x1 - x0, y1 - y0) < 20 else 0.16
    xs = np.arange(x0, x1 + step / 2, step)
    ys = np.arange(y0, y1 + step / 2, step)
    gx, gy = np.meshgrid(xs, ys, indexing="xy")
    gz = ground_height(g, gx, gy) + rng.normal(0, 0.004, gx.shape)
    verts = np.stack([gx, gy, gz], -1).reshape(-1, 3)
    nx_ = len(xs)
    i, j = np.meshgrid(np.arange(len(ys) - 1), np.arange(nx_ - 1), indexing="ij")
    a = (i * nx_ + j).ravel()
    tris = np.concatenate([np.stack([a, a + 1, a + nx_ + 1], -1), np.stack([a, a + nx_ + 1, a + nx_], -1)])
    # soil strip under the trees, grass in the alley, mixed by a noise field
    n = fbm(verts * np.array([1.0, 1.0, 0.0]), 0.6, tex_seed + 11, octaves=3)
    grassiness = np.clip((row_distance(verts[:, 1], g.get("row_spacing", ROW_SPACING)) - g["strip"]) / 0.35 + (n - 0.5) * 1.6 + g["grass_bias"], 0, 1)
    col = (1 - grassiness)[:, None] * g["soil"] + grassiness[:, None] * g["grass"]
    mb.add(verts, tris, col, GROUND, material=MAT_GROUND)


def _grass_tufts(mb: _MeshBuilder, rng: np.random.Generator, g: dict, x0, x1, y0, y1) -> None:
    n = int(g["tuft_density"] * (x1 - x0) * (y1 - y0))
    if n == 0:
        return
    x = rng.uniform(x0, x1, n)
    y = rng.uniform(y0, y1, n)
    keep = row_distance(y, g.get("row_spacing", ROW_SPACING)) > g["strip"] + rng.uniform(-0.2, 0.2, n)
    x, y = x[keep], y[keep]
    n = len(x)
    base = np.stack([x, y, ground_height(g, x, y)], -1)
    h = rng.uniform(0.04, 0.16, n) * g["grass_height"]
    az = rng.uniform(0, np.pi, n)
    w = rng.uniform(0.02, 0.05, n)
    side = np.stack([np.cos(az), np.sin(az), np.zeros(n)], -1) * w[:, None]
    lean = rng.normal(0, 0.4, (n, 2)) * h[:, None]
    tip = base + np.column_stack([lean, h])
    verts = np.stack([base - side, base + side, tip], 1).reshape(-1, 3)
    tris = np.arange(3 * n).reshape(-1, 3)
    shade = rng.uniform(0.7, 1.15, n)
    col = np.repeat(g["grass"][None] * shade[:, None], 3, axis=0).reshape(n, 3, 3).reshape(-1, 3)
    mb.add(verts, tris, col, GROUND, material=MAT_GRASS)


# ----------------------------------------------------------------------------- trees
def _cultivar(rng: np.random.Generator) -> dict:
    """Orchard-wide cultivar: apple ground colour (green-yellow) and blush (red) amount."""
    redness = rng.uniform(0, 1)
    base = np.array([0.62, 0.75, 0.20]) + rng.normal(0, 0.04, 3)  # green-yellow ground colour
    blush = np.array([0.62, 0.06, 0.07]) * rng.uniform(0.75, 1.15) + [0.0, rng.uniform(0, 0.08), 0.0]
    return {
        "redness": redness,
        "base": np.clip(base, 0, 1),
        "blush": np.clip(blush, 0, 1),
        "radius": rng.uniform(0.031, 0.040),  # mean radius; per apple +- spread, 6-9 cm diameters
        "leaf": np.clip(np.array([0.24, 0.50, 0.14]) * rng.uniform(0.8, 1.2) + rng.normal(0, 0.02, 3), 0, 1),
    }


def _tree(mb: _MeshBuilder, rng: np.random.Generator, tree: Tree, cult: dict, inst_next: int, apples_out: list,
          spacing: float, g: dict) -> int:
    """Trunk+leader, laterals, leaf clusters and apples of one tree; returns the next free instance id."""
    # One recipe read top to bottom: every step draws from the same seeded rng stream in this order, so
    # splitting it would only hand the stream around, and any reordering changes every synthetic tile.
    base = tree.base
    h = tree.height
    r0 = rng.uniform(0.02, 0.05)  # 4-10 cm base diameter
    lean_az = rng.uniform(0, 2 * np.pi)
    lean = np.tan(np.radians(rng.uniform(0, 7)))
    k = 12
    s = np.linspace(0, 1, k)
    bend = rng.normal(0, 0.03, (2,)) * np.sin(np.pi * s)[:, None] + rng.normal(0, 0.01, (k, 2)) * s[:, None]
    pts = np.empty((k, 3))
    pts[:, 0] = base[0] + lean * np.cos(lean_az) * h * s + bend[:, 0]
    pts[:, 1] = base[1] + lean * np.sin(lean_az) * h * s + bend[:, 1]
    pts[:, 2] = base[2] - 0.05 + (h + 0.05) * s
    radii = r0 * (1 - 0.78 * s**0.9)
    bark = np.clip(np.array([0.36, 0.30, 0.24]) * rng.uniform(0.7, 1.2) + rng.normal(0, 0.02, 3), 0, 1)
    v, t = tube(pts, radii, sides=10)
    mb.add(v, t, bark, TRUNK, tree.trunk_instance, tree.tree_id, MAT_BARK)

    def leader_at(zrel: np.ndarray) -> np.ndarray:
        idx = np.clip(zrel, 0, 1) * (k - 1)
        lo = np.floor(idx).astype(int).clip(0, k - 2)
        f = (idx - lo)[:, None]
        return pts[lo] * (1 - f) + pts[lo + 1] * f

    # laterals: short, drooping, biased along the row (trained to the trellis)
    h0 = rng.uniform(0.45, 0.85)
    lat_step = rng.uniform(0.08, 0.16)
    zs = np.arange(h0, h - 0.1, lat_step) + rng.uniform(-0.03, 0.03)
    nlat = len(zs)
    lmax = rng.uniform(0.35, 0.55) * spacing / 0.9 + rng.uniform(0.0, 0.15)
    row_bias = rng.uniform(0.3, 0.8)
    az = np.where(rng.uniform(size=nlat) < row_bias, rng.choice([0.0, np.pi], nlat), rng.uniform(0, 2 * np.pi, nlat))
    az = az + rng.normal(0, 0.45, nlat)
    zrel = (zs) / h
    length = lmax * (1 - 0.75 * np.clip((zs - h0) / max(h - h0, 1e-3), 0, 1) ** 1.1) * rng.uniform(0.6, 1.2, nlat)
    length = np.clip(length, 0.12, None)
    droop = rng.uniform(0.0, 0.25, nlat) * length
    rise = rng.uniform(0.0, 0.3, nlat) * length
    wood = bark * 0.95 + 0.03
    leaf_centres = []
    lateral_samples = []
    m = 6
    tt = np.linspace(0, 1, m)
    for i in range(nlat):
        lateral(mb, rng, leader_at(zrel[i : i + 1])[0], az[i], length[i], rise[i], droop[i], tt, wood,
                lateral_samples, leaf_centres)  # fmt: skip
    # leaf clusters around the leader top as well
    top = leader_at(np.linspace(0.75, 1.0, 5))
    leaf_centres.append(top + rng.normal(0, 0.05, top.shape))
    spurs = leader_at(np.linspace(h0 / h, 1.0, int((h - h0) / 0.1)))
    leaf_centres.append(spurs + rng.normal(0, 0.06, spurs.shape))
    centres = np.concatenate(leaf_centres)
    _leaves(mb, rng, centres, cult, rng.uniform(0.7, 1.4))

    # apples: hang below laterals, some in touching clusters
    n_apples = int(rng.integers(10, 121))
    lat_pts = np.concatenate(lateral_samples) if lateral_samples else top
    placed: list[tuple[np.ndarray, float]] = []
    tries = 0
    cluster_p = rng.uniform(0.15, 0.45)
    while len(placed) < n_apples and tries < n_apples * 30:
        tries += 1
        r = float(np.clip(cult["radius"] * rng.normal(1.0, 0.07), 0.03, 0.045))
        if placed and rng.uniform() < cluster_p:
            c0, r1 = placed[int(rng.integers(len(placed)))]
            dvec = rng.normal(0, 1, 3) * [1, 1, 0.5]
            dvec /= np.linalg.norm(dvec)
            c = c0 + dvec * (r1 + r + 0.0005)  # touching neighbour
        else:
            p = lat_pts[int(rng.integers(len(lat_pts)))]
            c = p + rng.normal(0, 0.05, 3) - [0, 0, r + rng.uniform(0.005, 0.05)]
        zrel_c = (c[2] - base[2]) / h
        if c[2] - ground_height(g, c[0:1], c[1:2])[0] < 0.3 or zrel_c > 1.02:
            continue
        axis_pt = leader_at(np.array([zrel_c]))[0]
        if np.hypot(*(c[:2] - axis_pt[:2])) < r + r0 + 0.005:
            continue
        if any(np.linalg.norm(c - c2) < r + r2 for c2, r2 in placed):
            continue
        placed.append((c, r))
    blush_amt = cult["redness"]
    for c, r in placed:
        inst = inst_next
        inst_next += 1
        v = c + r * _SPHERE_V
        bdir = rng.normal(0, 1, 3) + [0, 0, 0.8]
        bdir /= np.linalg.norm(bdir)
        a = np.clip(blush_amt + rng.normal(0, 0.15), 0, 1)
        f = np.clip((_SPHERE_V @ bdir + 1.2 * a - 0.4) * 1.5, 0, 1) * np.clip(a * 1.6, 0, 1)
        base_col = cult["base"] * rng.uniform(0.9, 1.1)
        col = (1 - f)[:, None] * base_col + f[:, None] * cult["blush"] * rng.uniform(0.85, 1.15)
        mb.add(v, _SPHERE_T, col, APPLE, inst, tree.tree_id, MAT_APPLE)
        apples_out.append((inst, tree.tree_id, c[0], c[1], c[2], r))
        tree.apples.append(inst)
    return inst_next


def lateral(mb: _MeshBuilder, rng: np.random.Generator, origin: np.ndarray, az: float, length: float, rise: float,
            droop: float, tt: np.ndarray, wood, samples: list, leaf_centres: list, clip=None) -> None:  # fmt: skip
    """One lateral branch: a thin drooping tube from ``origin`` at azimuth ``az``, its axis appended to
    ``samples`` and leaf-cluster centres along it to ``leaf_centres`` (``clip(lp)`` may bound the axis)."""
    d = np.array([np.cos(az), np.sin(az), 0.0])
    lp = origin[None] + tt[:, None] * length * d[None]
    lp[:, 2] += rise * np.sin(np.pi * tt * 0.6) - droop * tt**2
    if clip is not None:
        clip(lp)
    lr = np.maximum(0.003, 0.012 * (1 - 0.8 * tt)) * rng.uniform(0.7, 1.3)
    v, t = tube(lp, lr, sides=5, cap=False)
    mb.add(v, t, wood, CANOPY, 0, 0, MAT_BARK)
    samples.append(lp)
    nc = max(2, int(length / 0.06))
    leaf_centres.append(lp[np.linspace(1, len(tt) - 1, nc).astype(int)] + rng.normal(0, 0.03, (nc, 3)))


def _leaves(mb: _MeshBuilder, rng: np.random.Generator, centres: np.ndarray, cult: dict, density: float) -> None:
    per = np.maximum(3, rng.poisson(60 * density, len(centres)))
    c = np.repeat(centres, per, axis=0)
    n = len(c)
    pos = c + rng.normal(0, 0.085, (n, 3)) * [1, 1, 0.8]
    length = rng.uniform(0.05, 0.10, n)
    width = length * rng.uniform(0.35, 0.55, n)
    d = rng.normal(0, 1, (n, 3))
    d[:, 2] -= 0.5
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    u, w = _frame(d)
    roll = rng.uniform(0, np.pi, n)[:, None]
    side = np.cos(roll) * u + np.sin(roll) * w
    base = pos - 0.5 * length[:, None] * d
    tip = pos + 0.5 * length[:, None] * d
    mid = pos + 0.1 * length[:, None] * d
    verts = np.stack([base, mid + 0.5 * width[:, None] * side, tip, mid - 0.5 * width[:, None] * side], 1)
    idx = np.arange(n)[:, None] * 4
    tris = np.concatenate([idx + [0, 1, 2], idx + [0, 2, 3]])
    shade = rng.uniform(0.65, 1.25, n)[:, None] * (1 + rng.normal(0, 0.06, (n, 3)))
    col = np.clip(cult["leaf"][None] * shade, 0, 1)
    col = np.repeat(col, 4, axis=0)
    mb.add(verts.reshape(-1, 3), tris, col, CANOPY, 0, 0, MAT_LEAF)


# ----------------------------------------------------------------------------- trellis
def _trellis(mb: _MeshBuilder, rng: np.random.Generator, g: dict, pole_xs, x0: float, x1: float,
             wire_zs: np.ndarray, top_h: float | None = None, r: float | None = None) -> None:
    """Poles (height ``top_h``, radius ``r``: drawn here when not given) and wires along the row."""
    concrete = rng.uniform() < 0.5
    col = np.array([0.62, 0.62, 0.60]) if concrete else np.array([0.45, 0.33, 0.22])
    col = col * rng.uniform(0.85, 1.1)
    if r is None:  # drawn in this order: the default scenes keep their bytes
        r = rng.uniform(0.04, 0.06)
    if top_h is None:
        top_h = rng.uniform(3.0, 3.6)
    for px in pole_xs:
        py = rng.normal(0, 0.03)
        gz = float(ground_height(g, np.array([px]), np.array([py]))[0])
        lean = rng.normal(0, 0.03, 2)
        s = np.linspace(0, 1, 4)
        pts = np.column_stack([px + lean[0] * s, py + lean[1] * s, gz - 0.1 + (top_h + 0.1) * s])
        v, t = tube(pts, np.full(4, r), sides=8 if not concrete else 4)
        mb.add(v, t, col, POLE, 0, 0, MAT_POLE)
    wire_col = np.array([0.55, 0.56, 0.58])
    xs = np.linspace(x0, x1, 24)
    for wz in wire_zs:
        gz = ground_height(g, xs, np.zeros_like(xs))
        sag = 0.03 * np.sin(np.pi * (xs - x0) / max(x1 - x0, 1e-3))
        pts = np.column_stack([xs, np.full_like(xs, 0.02 + rng.normal(0, 0.01)), gz + wz - sag])
        v, t = tube(pts, np.full(len(xs), 0.0025), sides=4, cap=False)
        mb.add(v, t, wire_col, POLE, 0, 0, MAT_POLE)


# ----------------------------------------------------------------------------- scene
def build_scene(seed: int | np.random.SeedSequence, n_trees: int | None = None, context_rows: int = 0,
                ground_margin: float = 1.0, tree_spacing: float | None = None) -> Scene:
    """A randomised orchard row segment of ``n_trees`` trees (3-5 when None) along x.

    ``tree_spacing`` (m) replaces the drawn in-row spacing (0.7–1.2 m); ``context_rows`` adds that many neighbouring rows on each side (for rendered images; the
    tile's labels and trees stay those of the central row); ``ground_margin`` extends the ground
    beyond the tile (m)."""
    # One recipe read top to bottom: every step draws from the same seeded rng stream in this order, so
    # splitting it would only hand the stream around, and any reordering changes every synthetic tile.
    ss = seed if isinstance(seed, np.random.SeedSequence) else np.random.SeedSequence(seed)
    s_main, s_ctx, s_tex = ss.spawn(3)
    rng = np.random.default_rng(s_main)
    tex_seed = int(np.random.default_rng(s_tex).integers(0, 2**31 - 1))
    if n_trees is None:
        n_trees = int(rng.integers(3, 6))
    spacing = rng.uniform(0.7, 1.2)
    if tree_spacing is not None:  # drawn anyway: the rest of the scene stays the same for a seed
        spacing = float(tree_spacing)
    g = {
        "slope_x": rng.normal(0, 0.04),
        "slope_y": rng.normal(0, 0.03),
        "modes": [
            (rng.uniform(0.005, 0.04) / (1 + i), rng.normal(0, 2.0 + 2 * i), rng.normal(0, 2.0 + 2 * i),
             rng.uniform(0, 2 * np.pi))
            for i in range(4)
        ],
        "ridge": rng.uniform(0.0, 0.08),
        "strip": rng.uniform(0.35, 0.8),
        "grass_bias": rng.uniform(-0.4, 0.4),
        "soil": np.clip(np.array([0.42, 0.32, 0.22]) * rng.uniform(0.7, 1.25) + rng.normal(0, 0.02, 3), 0, 1),
        "grass": np.clip(np.array([0.30, 0.48, 0.16]) * rng.uniform(0.75, 1.2) + rng.normal(0, 0.03, 3), 0, 1),
        "tuft_density": rng.uniform(40, 160),
        "grass_height": rng.uniform(0.5, 1.5),
    }  # fmt: skip
    cult = _cultivar(rng)
    length = n_trees * spacing
    x0, x1 = 0.0, length
    mb = _MeshBuilder()
    trees: list[Tree] = []
    apples: list = []
    inst_next = n_trees + 1
    for i in range(n_trees):
        bx = x0 + spacing * (i + 0.5) + rng.normal(0, 0.05 * spacing)
        by = rng.normal(0, 0.03)
        bz = float(ground_height(g, np.array([bx]), np.array([by]))[0])
        tr = Tree(i + 1, i + 1, np.array([bx, by, bz]), float(rng.uniform(1.8, 3.2)))
        trees.append(tr)
    for tr in trees:
        inst_next = _tree(mb, rng, tr, cult, inst_next, apples, spacing, g)
    # poles every few trees (3-5 tree spacings), at least one per tile
    every = int(rng.integers(3, 6))
    start = rng.uniform(0, every) * spacing
    pole_xs = [float(x) for x in np.arange(start, length, every * spacing)] or [float(rng.uniform(0, length))]
    n_wires = int(rng.integers(2, 5))
    wire_zs = np.sort(rng.uniform(0.6, 3.0, n_wires))
    wx0, wx1 = x0 - ground_margin, x1 + ground_margin
    _trellis(mb, rng, g, pole_xs, wx0, wx1, wire_zs)
    ymax = ROW_HALF_WIDTH + ground_margin + (3.2 * context_rows if context_rows else 0.0)
    _ground(mb, rng, g, wx0, wx1, -ymax, ymax, tex_seed)
    reach = min(ground_margin, 8.0)  # context trees and grass tufts only this far beyond the tile
    ty = ROW_HALF_WIDTH + 1.0 + ROW_SPACING * context_rows
    _grass_tufts(mb, rng, g, x0 - reach, x1 + reach, -ty, ty)

    if context_rows:
        crng = np.random.default_rng(s_ctx)
        for k in range(0, context_rows + 1):
            for sgn in (-1, 1) if k else (0,):
                yo = sgn * ROW_SPACING * k
                for i in range(int(np.ceil((x1 - x0 + 2 * reach) / spacing))):
                    bx = x0 - reach + spacing * (i + 0.5) + crng.normal(0, 0.05)
                    if k == 0 and x0 - 1.2 < bx < x1 + 1.2:
                        continue  # the row itself continues beyond the tile, clear of its box
                    bz = float(ground_height(g, np.array([bx]), np.array([yo]))[0])
                    tr = Tree(0, 0, np.array([bx, yo, bz]), float(crng.uniform(1.8, 3.2)))
                    sub = _MeshBuilder()
                    _tree(sub, crng, tr, cult, 1, [], spacing, g)
                    v, t, c, lab = sub.arrays()
                    lab[:, 1:3] = 0  # context trees are outside the tile: no instances, no tree id
                    mb.add_labeled(v, t, c, lab)
    v, t, c, lab = mb.arrays()
    ztop = max(tr.base[2] + tr.height for tr in trees) + 0.6
    zbot = float(v[:, 2].min()) - 0.2
    box = np.array([x0 - 0.25, x1 + 0.25, -ROW_HALF_WIDTH, ROW_HALF_WIDTH, zbot, ztop])
    params = {"ground": g, "spacing": spacing, "cultivar": cult, "n_trees": n_trees}
    return Scene(
        vertices=v.astype(np.float32),
        triangles=t.astype(np.uint32),
        vcolor=c.astype(np.float32),
        tri_sem=lab[:, 0].copy(),
        tri_inst=lab[:, 1].copy(),
        tri_tree=lab[:, 2].copy(),
        tri_material=lab[:, 3].copy(),
        apples=np.array(apples, dtype=np.float64).reshape(-1, 6),
        trees=trees,
        box=box,
        texture_seed=tex_seed,
        params=params,
    )
