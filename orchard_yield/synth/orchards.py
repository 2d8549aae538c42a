"""Randomised orchard scenes (``synth --random``): every parameter drawn from a ranges file
(ranges.py), recorded in ``scene.params["draws"]``.

Tree forms: tall spindle (central leader, laterals shortening upwards), fruiting wall (laterals
along the row, canopy pruned to a thin hedge), V-trellis (one leader per tree leaning across the
row, alternating sides), open vase (short trunk, 3-5 scaffold limbs); ages young / mature / old
scale height, trunk diameter, leaves and fruit load. Ground grass / bare soil / mulch on a slope;
poles, wires and hail nets; sun direction, ambient light, shadow depth and colour tint. The
default generator (scene.build_scene) is untouched: its bytes stay the same for a seed."""

from __future__ import annotations

import numpy as np

from orchard_yield.labels import APPLE, CANOPY, POLE, TRUNK
from orchard_yield.synth.ranges import Drawer
from orchard_yield.synth.scene import (
    _SPHERE_T,
    _SPHERE_V,
    MAT_APPLE,
    MAT_BARK,
    Scene,
    Tree,
    _grass_tufts,
    _ground,
    _leaves,
    _MeshBuilder,
    _trellis,
    ground_height,
    lateral,
    tube,
)  # fmt: skip

MAT_NET = 6  # hail net (no texture entry: plain colour)


def _axis_at(pts: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Points at fractions ``t`` (0..1) along a polyline."""
    k = len(pts)
    idx = np.clip(t, 0, 1) * (k - 1)
    lo = np.floor(idx).astype(int).clip(0, k - 2)
    f = (idx - lo)[:, None]
    return pts[lo] * (1 - f) + pts[lo + 1] * f


def _tree(mb: _MeshBuilder, rng: np.random.Generator, d: Drawer, tree: Tree, form: str, spec: dict, cult: dict,
          inst_next: int, apples_out: list, spacing: float, g: dict, n_apples: int, trunk_d: float, gnarl: float,
          leaf_density: float, cluster_p: float, side: float) -> int:
    """One tree of ``form``; returns the next free instance id."""
    # One recipe read top to bottom: every step draws from the same seeded rng stream in this order, so
    # splitting it would only hand the stream around, and any reordering changes every synthetic tile.
    base, h = tree.base, tree.height
    r0 = trunk_d / 2
    k = 12
    s = np.linspace(0, 1, k)
    bark = np.clip(np.array([0.36, 0.30, 0.24]) * rng.uniform(0.7, 1.2) + rng.normal(0, 0.02, 3), 0, 1)
    wood = bark * 0.95 + 0.03
    bend = rng.normal(0, gnarl, (2,)) * np.sin(np.pi * s)[:, None] + rng.normal(0, gnarl / 3, (k, 2)) * s[:, None]
    lean = np.tan(np.radians(rng.uniform(0, 6)))
    lean_az = rng.uniform(0, 2 * np.pi)
    axes: list[np.ndarray] = []  # polylines that carry laterals
    if form in ("spindle", "wall", "v_trellis"):
        top = h
        if form == "v_trellis":
            ang = np.radians(float(d.uniform(f"scene.forms.{form}.v_angle")))
            ang = min(ang, np.arctan(0.3 * g["row_spacing"] / h))  # tops stay clear of the alley's middle
            lean, lean_az = np.tan(ang), (np.pi / 2 if side > 0 else -np.pi / 2)
            top = h  # height reached, the arm is longer
        pts = np.empty((k, 3))
        pts[:, 0] = base[0] + lean * np.cos(lean_az) * top * s + bend[:, 0]
        pts[:, 1] = base[1] + lean * np.sin(lean_az) * top * s + bend[:, 1]
        pts[:, 2] = base[2] - 0.05 + (top + 0.05) * s
        v, t = tube(pts, r0 * (1 - 0.78 * s**0.9), sides=10)
        mb.add(v, t, bark, TRUNK, tree.trunk_instance, tree.tree_id, MAT_BARK)
        axes.append(pts)
        t0 = rng.uniform(0.45, 0.85) / h
    else:  # open vase: short trunk, scaffold limbs
        split = rng.uniform(0.5, 0.9)
        pts = np.column_stack([base[0] + bend[:, 0] * 0.3 * s, base[1] + bend[:, 1] * 0.3 * s,
                               base[2] - 0.05 + (split + 0.05) * s])  # fmt: skip
        v, t = tube(pts, r0 * (1 - 0.25 * s), sides=10)
        mb.add(v, t, bark, TRUNK, tree.trunk_instance, tree.tree_id, MAT_BARK)
        n_sc = int(rng.integers(3, 6))
        ang = np.radians(float(d.uniform(f"scene.forms.{form}.scaffold_angle")))
        az0 = rng.uniform(0, 2 * np.pi)
        hz = h - split - 0.2
        for j in range(n_sc):
            az = az0 + 2 * np.pi * j / n_sc + rng.normal(0, 0.25)
            # limbs leave at ``ang`` from vertical and turn upwards; crowns meet, not overlap
            reach = min(np.tan(ang) * hz / 2, 0.45 * spacing) * rng.uniform(0.8, 1.0)
            rad = reach * (1 - (1 - s) ** 2)
            sp = np.column_stack([pts[-1, 0] + rad * np.cos(az), pts[-1, 1] + rad * np.sin(az), pts[-1, 2] + hz * s])
            sp[:, :2] += rng.normal(0, gnarl, (k, 2)) * s[:, None]
            v, t = tube(sp, r0 * 0.6 * (1 - 0.8 * s), sides=7)
            mb.add(v, t, wood, CANOPY, 0, 0, MAT_BARK)
            axes.append(sp)
        t0 = 0.15
    half_thick = float(d.uniform("scene.forms.wall.thickness")) / 2 if form == "wall" else None

    leaf_centres, lat_samples = [], []
    m = 6
    tt = np.linspace(0, 1, m)
    for ax in axes:
        ax_len = float(np.sum(np.linalg.norm(np.diff(ax, axis=0), axis=1)))
        step = rng.uniform(0.08, 0.16) / max(ax_len, 0.3)
        ts = np.arange(t0, 0.97, step) + rng.uniform(-0.02, 0.02)
        n = len(ts)
        if n == 0:
            continue
        if form == "spindle":
            row_bias = rng.uniform(0.3, 0.8)
            az = np.where(rng.uniform(size=n) < row_bias, rng.choice([0.0, np.pi], n), rng.uniform(0, 2 * np.pi, n))
            lmax = rng.uniform(0.35, 0.55) * min(spacing, 1.6) / 0.9 + rng.uniform(0.0, 0.15)
            length = lmax * (1 - 0.75 * np.clip((ts - t0) / max(1 - t0, 1e-3), 0, 1) ** 1.1) * rng.uniform(0.6, 1.2, n)
            az = az + rng.normal(0, 0.45, n)
        elif form in ("wall", "v_trellis"):
            az = rng.choice([0.0, np.pi], n) + rng.normal(0, 0.3, n)
            length = rng.uniform(0.2, 0.5, n) * max(spacing, 0.6) / 0.8
        else:
            out = np.arctan2(ax[-1, 1] - ax[0, 1], ax[-1, 0] - ax[0, 0])
            az = out + rng.normal(0, 0.9, n)
            length = rng.uniform(0.2, 0.5, n)
        length = np.clip(length, 0.1, None)
        droop = rng.uniform(0.0, 0.25, n) * length
        rise = rng.uniform(0.0, 0.3, n) * length
        origins = _axis_at(ax, ts)
        def prune(lp: np.ndarray) -> None:  # hedge pruning: nothing beyond the wall's depth
            if half_thick is not None:
                lp[:, 1] = np.clip(lp[:, 1], base[1] - half_thick, base[1] + half_thick)

        for i in range(n):
            lateral(mb, rng, origins[i], az[i], length[i], rise[i], droop[i], tt, wood, lat_samples, leaf_centres,
                    prune)  # fmt: skip
        top = _axis_at(ax, np.linspace(0.75, 1.0, 5))
        leaf_centres.append(top + rng.normal(0, 0.05, top.shape))
        spurs = _axis_at(ax, np.linspace(t0, 1.0, max(2, int(ax_len * (1 - t0) / 0.1))))
        leaf_centres.append(spurs + rng.normal(0, 0.06, spurs.shape))
    centres = np.concatenate(leaf_centres)
    if half_thick is not None:
        centres[:, 1] = np.clip(centres[:, 1], base[1] - half_thick + 0.06, base[1] + half_thick - 0.06)
    if leaf_density > 0:
        _leaves(mb, rng, centres, cult, leaf_density)

    lat_pts = np.concatenate(lat_samples) if lat_samples else centres
    placed_c = np.empty((max(n_apples, 1), 3))
    placed_r = np.empty(max(n_apples, 1))
    n_placed, tries = 0, 0
    while n_placed < n_apples and tries < n_apples * 30:
        tries += 1
        r = float(np.clip(cult["radius"] * rng.normal(1.0, cult["spread"]), 0.025, 0.05))
        if n_placed and rng.uniform() < cluster_p:
            j = int(rng.integers(n_placed))
            dvec = rng.normal(0, 1, 3) * [1, 1, 0.5]
            dvec /= np.linalg.norm(dvec)
            c = placed_c[j] + dvec * (placed_r[j] + r + 0.0005)  # touching neighbour
        else:
            p = lat_pts[int(rng.integers(len(lat_pts)))]
            c = p + rng.normal(0, 0.05, 3) - [0, 0, r + rng.uniform(0.005, 0.05)]
        if c[2] - ground_height(g, c[0:1], c[1:2])[0] < 0.3 or c[2] > base[2] + h * 1.02:
            continue
        if half_thick is not None and abs(c[1] - base[1]) > half_thick + 0.05:
            continue
        if any(np.hypot(*(c[:2] - _axis_at(ax, np.array([np.clip((c[2] - ax[0, 2]) / max(ax[-1, 2] - ax[0, 2], 1e-3), 0, 1)]))[0, :2]))
               < r + r0 + 0.005 for ax in axes[:1]):  # fmt: skip
            continue
        if n_placed and np.min(np.linalg.norm(placed_c[:n_placed] - c, axis=1) - placed_r[:n_placed]) < r:
            continue
        placed_c[n_placed], placed_r[n_placed] = c, r
        n_placed += 1
    for c, r in zip(placed_c[:n_placed], placed_r[:n_placed]):
        inst = inst_next
        inst_next += 1
        v = c + r * _SPHERE_V
        bdir = rng.normal(0, 1, 3) + [0, 0, 0.8]
        bdir /= np.linalg.norm(bdir)
        a = np.clip(cult["redness"] + rng.normal(0, 0.1), 0, 1)
        f = np.clip((_SPHERE_V @ bdir + 1.2 * a - 0.4) * 1.5, 0, 1) * np.clip(a * 1.6, 0, 1)
        col = (1 - f)[:, None] * cult["base"] * rng.uniform(0.9, 1.1) + f[:, None] * cult["blush"] * rng.uniform(0.85, 1.15)
        mb.add(v, _SPHERE_T, col, APPLE, inst, tree.tree_id, MAT_APPLE)
        apples_out.append((inst, tree.tree_id, c[0], c[1], c[2], r))
        tree.apples.append(inst)
    return inst_next


def _hail_net(mb: _MeshBuilder, rng: np.random.Generator, g: dict, x0, x1, ymax, ridge_h: float, sag: float,
              cover: float, row_spacing: float) -> None:
    """A draped net over the rows (ridge over each row, lowest mid-alley) as 3 cm cells, of which the
    share ``cover`` stops a ray (the mesh of a real net is finer than any sensor's footprint)."""
    step = 0.03
    xs = np.arange(x0, x1 + step / 2, step)
    ys = np.arange(-ymax, ymax + step / 2, step)
    gx, gy = np.meshgrid(xs, ys, indexing="xy")
    rd = np.abs(np.mod(gy + row_spacing / 2, row_spacing) - row_spacing / 2)
    gz = ground_height(g, gx, np.zeros_like(gy)) + ridge_h - sag * (2 * rd / row_spacing) ** 1.5
    verts = np.stack([gx, gy, gz], -1).reshape(-1, 3)
    nx_ = len(xs)
    i, j = np.meshgrid(np.arange(len(ys) - 1), np.arange(nx_ - 1), indexing="ij")
    a = (i * nx_ + j).ravel()
    a = a[rng.uniform(size=len(a)) < cover]
    tris = np.concatenate([np.stack([a, a + 1, a + nx_ + 1], -1), np.stack([a, a + nx_ + 1, a + nx_], -1)])
    col = np.array([0.12, 0.12, 0.13]) * rng.uniform(0.8, 1.5)
    mb.add(verts, tris, col, POLE, 0, 0, MAT_NET)


def build_random_scene(ss: np.random.SeedSequence, ranges: dict, context_rows: int = 0,
                       ground_margin: float = 1.0) -> Scene:
    """A row segment with every parameter drawn from ``ranges`` (a ``load_ranges`` dict)."""
    # One recipe read top to bottom: every step draws from the same seeded rng stream in this order, so
    # splitting it would only hand the stream around, and any reordering changes every synthetic tile.
    s_main, s_ctx, s_tex = ss.spawn(3)
    rng = np.random.default_rng(s_main)
    tex_seed = int(np.random.default_rng(s_tex).integers(0, 2**31 - 1))
    d = Drawer(rng, ranges)
    rs = float(d.uniform("scene.row_spacing"))
    form = d.choice("scene.forms")
    age = d.choice("scene.ages")
    season = d.choice("scene.seasons")
    F, A, S = f"scene.forms.{form}", f"scene.ages.{age}", f"scene.seasons.{season}"
    spacing = float(d.uniform(F + ".tree_spacing"))
    n_trees = int(np.clip(round(float(d.uniform("scene.tile_length")) / spacing), 1, 12))
    gtype = d.choice("ground.types")
    G = f"ground.types.{gtype}"
    slope = np.radians(float(d.uniform("ground.slope_deg")))
    aspect = rng.uniform(0, 2 * np.pi)
    g = {
        "slope_x": np.tan(slope) * np.cos(aspect),
        "slope_y": np.tan(slope) * np.sin(aspect),
        "modes": [(rng.uniform(0.005, 0.04) / (1 + i), rng.normal(0, 2.0 + 2 * i), rng.normal(0, 2.0 + 2 * i),
                   rng.uniform(0, 2 * np.pi)) for i in range(4)],
        "ridge": rng.uniform(0.0, 0.08),
        "strip": float(d.uniform(G + ".strip")),
        "grass_bias": {"grass": rng.uniform(-0.4, 0.4), "bare": -5.0, "mulch": rng.uniform(0.0, 0.4)}[gtype],
        "soil": d.rgb("ground.mulch_rgb" if gtype == "mulch" else "ground.soil_rgb"),
        "grass": d.rgb(S + ".grass_rgb"),
        "tuft_density": float(d.uniform(G + ".tuft_density")),
        "grass_height": rng.uniform(0.5, 1.5),
        "row_spacing": rs,
        "type": gtype,
    }  # fmt: skip
    variety = d.choice("fruit.varieties")
    V = f"fruit.varieties.{variety}"
    cult = {"redness": float(d.uniform(V + ".blush")), "base": d.rgb(V + ".base_rgb"), "blush": d.rgb(V + ".blush_rgb"),
            "radius": float(d.uniform("fruit.diameter_mm")) / 2000, "spread": float(d.uniform("fruit.diameter_spread")),
            "leaf": d.rgb(S + ".leaf_rgb"), "variety": variety}  # fmt: skip
    leaf_density = float(d.uniform(S + ".leaf_density")) * float(d.uniform(A + ".leaf_density"))
    cluster_p = float(d.uniform("fruit.cluster"))
    fruitless_scene = d.chance("fruit.p_fruitless_scene")
    el, az = np.radians(float(d.uniform("light.sun_elevation"))), np.radians(float(d.uniform("light.sun_azimuth")))
    light = {"sun": [float(np.cos(el) * np.cos(az)), float(np.cos(el) * np.sin(az)), float(np.sin(el))],
             "ambient": float(d.uniform("light.ambient")), "direct": float(d.uniform("light.direct")),
             "shadow": float(d.uniform("light.shadow")), "tint": [float(x) for x in d.uniform("light.tint", 3)]}  # fmt: skip

    length = n_trees * spacing
    x0, x1 = 0.0, length
    mb = _MeshBuilder()
    trees: list[Tree] = []
    apples: list = []
    inst_next = n_trees + 1
    tree_info = []
    for i in range(n_trees):
        bx = x0 + spacing * (i + 0.5) + rng.normal(0, 0.05 * spacing)
        by = rng.normal(0, 0.03)
        bz = float(ground_height(g, np.array([bx]), np.array([by]))[0])
        h = float(d.uniform(F + ".height")) * float(d.uniform(A + ".height_scale"))
        trees.append(Tree(i + 1, i + 1, np.array([bx, by, bz]), h))
    side0 = rng.choice([-1.0, 1.0])
    for i, tr in enumerate(trees):
        bare = d.chance("fruit.p_fruitless_tree")
        want = float(d.uniform("fruit.apples_per_tree")) * float(d.uniform(A + ".fruit_load"))
        n_apples = 0 if (fruitless_scene or bare) else int(round(want))
        trunk_d = float(d.uniform(A + ".trunk_diameter"))
        gnarl = float(d.uniform(A + ".gnarl"))
        inst_next = _tree(mb, rng, d, tr, form, {}, cult, inst_next, apples, spacing, g, n_apples, trunk_d, gnarl,
                          leaf_density, cluster_p, side0 * (-1) ** i)
        tree_info.append({"tree_id": tr.tree_id, "height": round(tr.height, 4), "trunk_diameter": round(trunk_d, 4),
                          "fruitless": bool(fruitless_scene or bare), "apples_wanted": n_apples,
                          "apples_placed": len(tr.apples)})  # fmt: skip
    wx0, wx1 = x0 - ground_margin, x1 + ground_margin
    top = max(tr.base[2] + tr.height for tr in trees)
    ymax = rs / 2 + ground_margin + rs * context_rows
    if d.chance("structure.p_poles"):
        pole_h = float(d.uniform("structure.pole_height"))
        every = float(d.uniform("structure.pole_spacing"))
        pole_xs = np.arange(rng.uniform(0, every), length, every)
        if len(pole_xs) == 0:
            pole_xs = np.array([rng.uniform(0, length)])
        n_wires = int(round(float(d.uniform("structure.wires"))))
        wire_zs = np.sort(rng.uniform(0.6, pole_h - 0.1, n_wires))
        net = d.chance("structure.p_hail_net")
        bz = float(np.mean([tr.base[2] for tr in trees]))
        if net:  # a net stands above the trees: its poles reach over the crowns
            pole_h = max(pole_h, top - bz + 0.1)
        _trellis(mb, rng, g, pole_xs, wx0, wx1, wire_zs, pole_h, float(d.uniform("structure.pole_radius")))  # scene's
        if net:
            ridge = pole_h + float(d.uniform("structure.net_height"))
            sag = min(1.0, max(0.2, ridge - 2.2))  # lowest mid-alley, above the alley's traffic
            _hail_net(mb, rng, g, wx0, wx1, ymax, ridge, sag, float(d.uniform("structure.net_cover")), rs)
            top = max(top, bz + ridge)
    _ground(mb, rng, g, wx0, wx1, -ymax, ymax, tex_seed)
    reach = min(ground_margin, 8.0)
    ty = rs / 2 + 1.0 + rs * context_rows
    _grass_tufts(mb, rng, g, x0 - reach, x1 + reach, -ty, ty)
    if context_rows:  # neighbouring rows: same orchard, no labels of their own
        crng = np.random.default_rng(s_ctx)
        cd = Drawer(crng, ranges)
        for k in range(0, context_rows + 1):
            for sgn in (-1, 1) if k else (0,):
                yo = sgn * rs * k
                for i in range(int(np.ceil((x1 - x0 + 2 * reach) / spacing))):
                    bx = x0 - reach + spacing * (i + 0.5) + crng.normal(0, 0.05)
                    if k == 0 and x0 - 1.2 < bx < x1 + 1.2:
                        continue
                    bz = float(ground_height(g, np.array([bx]), np.array([yo]))[0])
                    h = float(cd.uniform(F + ".height")) * float(cd.uniform(A + ".height_scale"))
                    tr = Tree(0, 0, np.array([bx, yo, bz]), h)
                    sub = _MeshBuilder()
                    n_ap = 0 if fruitless_scene else int(float(cd.uniform("fruit.apples_per_tree")) * 0.5)
                    _tree(sub, crng, cd, tr, form, {}, cult, 1, [], spacing, g, n_ap,
                          float(cd.uniform(A + ".trunk_diameter")), 0.02, leaf_density, cluster_p, (-1.0) ** i)
                    v, t, c, lab = sub.arrays()
                    lab[:, 1:3] = 0
                    mb.add_labeled(v, t, c, lab)
    v, t, c, lab = mb.arrays()
    zbot = float(v[:, 2].min()) - 0.2
    box = np.array([x0 - 0.25, x1 + 0.25, -rs / 2, rs / 2, zbot, top + 0.6])
    params = {"ground": g, "spacing": spacing, "cultivar": cult, "n_trees": n_trees, "row_spacing": rs,
              "light": light, "form": form, "age": age, "season": season, "variety": variety,
              "fruitless_scene": bool(fruitless_scene), "trees": tree_info, "draws": d.record}  # fmt: skip
    return Scene(
        vertices=v.astype(np.float32), triangles=t.astype(np.uint32), vcolor=c.astype(np.float32),
        tri_sem=lab[:, 0].copy(), tri_inst=lab[:, 1].copy(), tri_tree=lab[:, 2].copy(),
        tri_material=lab[:, 3].copy(), apples=np.array(apples, dtype=np.float64).reshape(-1, 6), trees=trees,
        box=box, texture_seed=tex_seed, params=params,
    )  # fmt: skip
