"""RGB images of a synthetic scene from a UAV flight or a UGV drive, rendered by ray casting, with
their exact cameras in COLMAP text format (``truth/{cameras,images,points3D}.txt``).

Pixel colour = interpolated vertex colour x procedural texture x sun shading with cast shadows
(the same as the simulated point clouds), sky for misses. COLMAP conventions: PINHOLE camera,
world-to-camera pose ``x_cam = R x_world + t`` (quaternion w, x, y, z), camera x right, y down,
z forward, the centre of the top-left pixel at (0.5, 0.5). ``truth/`` also holds per-image label
PNGs (semantic training ids, uint8; instance ids, uint16), ``points3D_labels.csv``, ``trees.csv``
(the imaged row's trees; apples_visible = apples with >= 5 pixels in some image) and, for the
UAV, ``gps.csv`` (lat/lon/alt per image; no EXIF, piexif is not a dependency)."""

from __future__ import annotations

import io
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from orchard_yield.errors import InputError
from orchard_yield.runtime.files import atomic_path, atomic_write_text
from orchard_yield.synth.scene import Scene
from orchard_yield.synth.sensors import Hits, cast, surface_color

GPS_ORIGIN = (50.6190, 6.9920, 160.0)  # lat, lon, alt (m) of local (0, 0, 0); an arbitrary orchard site


@dataclass
class View:
    name: str
    R: np.ndarray  # (3, 3) world -> camera
    center: np.ndarray  # (3,) camera centre in world coordinates

    @property
    def t(self) -> np.ndarray:
        return -self.R @ self.center


@dataclass
class Intrinsics:
    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float

    def colmap(self) -> str:
        return f"1 PINHOLE {self.width} {self.height} {self.fx:.6f} {self.fy:.6f} {self.cx:.6f} {self.cy:.6f}"


def look_at(center: np.ndarray, target: np.ndarray, name: str, up: tuple = (0.0, 0.0, 1.0)) -> View:
    """Camera at ``center`` looking at ``target``; image up towards ``up`` (use +y for nadir views)."""
    f = np.asarray(target, float) - center
    f /= np.linalg.norm(f)
    r = np.cross(f, up)
    if np.linalg.norm(r) < 1e-6:  # looking along `up`: any right vector will do
        r = np.cross(f, [0.0, 1.0, 0.0])
    r /= np.linalg.norm(r)
    d = np.cross(f, r)
    return View(name, np.stack([r, d, f]), np.asarray(center, float))


def rotmat_to_qvec(R: np.ndarray) -> np.ndarray:
    """Unit quaternion (w, x, y, z), w >= 0, of a rotation matrix."""
    m = R
    tr = np.trace(m)
    if tr > 0:
        s = np.sqrt(tr + 1.0) * 2
        q = [0.25 * s, (m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s]
    elif m[0, 0] > m[1, 1] and m[0, 0] > m[2, 2]:
        s = np.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2]) * 2
        q = [(m[2, 1] - m[1, 2]) / s, 0.25 * s, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s]
    elif m[1, 1] > m[2, 2]:
        s = np.sqrt(1.0 + m[1, 1] - m[0, 0] - m[2, 2]) * 2
        q = [(m[0, 2] - m[2, 0]) / s, (m[0, 1] + m[1, 0]) / s, 0.25 * s, (m[1, 2] + m[2, 1]) / s]
    else:
        s = np.sqrt(1.0 + m[2, 2] - m[0, 0] - m[1, 1]) * 2
        q = [(m[1, 0] - m[0, 1]) / s, (m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, 0.25 * s]
    q = np.array(q)
    q /= np.linalg.norm(q)
    return q if q[0] >= 0 else -q


def project(K: Intrinsics, v: View, pts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pixel coordinates (COLMAP convention) and depth of world points."""
    pc = pts @ v.R.T + v.t
    z = pc[:, 2]
    uv = np.column_stack([K.fx * pc[:, 0] / z + K.cx, K.fy * pc[:, 1] / z + K.cy])
    return uv, z


def plan_views(scene: Scene, kind: str, n_images: int, rng: np.random.Generator,
               altitude: float = 20.0) -> list[View]:
    """Camera poses: UAV = nadir line over the row plus 45/135 degree oblique lines at ``altitude``;
    UGV = a drive along one side of the row, camera ~1 m high looking across it."""
    b = scene.box
    x0, x1 = b[0], b[1]
    views = []
    if kind == "uav":
        per = max(1, n_images // 3)
        lines = [(0.0, 0.0), (-altitude, 1.0), (altitude, 1.0)]
        k = 0
        for li, (yoff, _) in enumerate(lines):
            n = per if li < 2 else n_images - 2 * per
            for x in np.linspace(x0 - 3, x1 + 3, max(n, 1))[:n]:
                c = np.array([x, yoff, altitude]) + rng.normal(0, 0.3, 3)
                tgt = np.array([x + rng.normal(0, 0.3), 0.0, 1.0])
                up = (0.0, 1.0, 0.0) if yoff == 0 else (0.0, 0.0, 1.0)
                views.append(look_at(c, tgt, f"uav_{k:04d}", up))
                k += 1
    elif kind == "ugv":
        side = -1.0
        for k, x in enumerate(np.linspace(x0 - 0.3, x1 + 0.3, n_images)):
            c = np.array([x, side * 1.3, 0.0])
            c[2] = scene.ground_z(c[0:1], c[1:2])[0] + 1.0 + rng.normal(0, 0.01)
            tgt = c + np.array([rng.normal(0, 0.02), 1.0, np.tan(np.radians(12))])
            views.append(look_at(c, tgt, f"ugv_{k:04d}"))
    else:
        raise InputError(f"unknown image kind '{kind}'", "use uav or ugv")
    return views


def _sky(d: np.ndarray) -> np.ndarray:
    up = np.clip(d[:, 2], 0, 1)[:, None]
    return (1 - up) * np.array([0.80, 0.86, 0.93]) + up * np.array([0.42, 0.60, 0.88])


def render(scene: Scene, K: Intrinsics, v: View) -> tuple[np.ndarray, np.ndarray, np.ndarray, Hits, np.ndarray]:
    """(rgb float HxWx3, semantic HxW, instance HxW, hits, pixel index of each hit)."""
    jj, ii = np.meshgrid(np.arange(K.width), np.arange(K.height))
    dc = np.stack([(jj + 0.5 - K.cx) / K.fx, (ii + 0.5 - K.cy) / K.fy, np.ones_like(jj, float)], -1).reshape(-1, 3)
    dw = dc @ v.R  # camera -> world: R^T d, for row vectors d R
    h = cast(scene, v.center, dw, in_box=False)
    img = _sky(dw / np.linalg.norm(dw, axis=1, keepdims=True))
    img[h.ray] = surface_color(scene, h)
    sem = np.zeros(len(dw), np.uint8)
    inst = np.zeros(len(dw), np.uint16)
    sem[h.ray] = scene.tri_sem[h.tri]
    inst[h.ray] = scene.tri_inst[h.tri]
    shape = (K.height, K.width)
    return img.reshape(*shape, 3), sem.reshape(shape), inst.reshape(shape), h, h.ray


def _write_png(path: Path, arr: np.ndarray) -> None:
    import cv2

    with atomic_path(path) as tmp:
        if not cv2.imwrite(str(tmp), arr):
            raise OSError(f"could not write {path}")


def render_views(scene: Scene, kind: str = "uav", n_images: int = 24, width: int = 1024, height: int = 768,
                 seed: int = 0, out: str | os.PathLike | None = None, altitude: float = 20.0,
                 points_per_image: int = 300) -> tuple[Intrinsics, list[View]]:
    """Render ``n_images`` views to ``out/<name>.jpg`` and the truth model to ``out/truth/``."""
    import cv2

    if n_images < 2 or width < 16 or height < 16:
        raise InputError("need at least 2 images of at least 16x16 pixels")
    kind = kind.lower()
    rng = np.random.default_rng(np.random.SeedSequence([seed, 7919, 1 if kind == "uav" else 2]))
    hfov = np.radians(50.0 if kind == "uav" else 69.0)
    f = width / 2 / np.tan(hfov / 2)
    K = Intrinsics(width, height, f, f, width / 2, height / 2)
    views = plan_views(scene, kind, n_images, rng, altitude)
    out = Path(out) if out is not None else None
    truth = out / "truth" if out else None
    samples = []  # (xyz, rgb, sem, inst, tree) per image, 3D points for points3D.txt
    n_inst = int(scene.tri_inst.max(initial=0)) + 1
    max_pixels = np.zeros(n_inst, np.int64)  # per instance, its largest pixel area in any image
    for v in views:
        img, sem, inst, h, pix = render(scene, K, v)
        max_pixels = np.maximum(max_pixels, np.bincount(inst.ravel(), minlength=n_inst)[:n_inst])
        img = np.clip(img + rng.normal(0, 0.006, img.shape), 0, 1)
        bgr = np.rint(img[..., ::-1] * 255).astype(np.uint8)
        if out:
            with atomic_path(out / f"{v.name}.jpg") as tmp:
                cv2.imwrite(str(tmp), bgr, [cv2.IMWRITE_JPEG_QUALITY, 95])
            _write_png(truth / "labels" / f"{v.name}.semantic.png", sem)
            _write_png(truth / "labels" / f"{v.name}.instance.png", inst)
        if len(h.t):
            pick = np.sort(rng.choice(len(h.t), min(points_per_image, len(h.t)), replace=False))
            rgb = img.reshape(-1, 3)[pix[pick]]
            samples.append((h.xyz[pick], rgb, scene.tri_sem[h.tri[pick]], scene.tri_inst[h.tri[pick]],
                            scene.tri_tree[h.tri[pick]]))
    if out:
        _write_model(scene, K, views, samples, truth)
        _write_trees(scene, max_pixels, truth / "trees.csv")
        if kind == "uav":
            _write_gps(views, out / "gps.csv")
    return K, views


def _visible(scene: Scene, v: View, pts: np.ndarray) -> np.ndarray:
    d = pts - v.center
    dist = np.linalg.norm(d, axis=1)
    h = cast(scene, v.center, d, in_box=False)
    t = np.full(len(pts), np.inf)
    t[h.ray] = h.t
    return np.abs(t - dist) < 0.01


def _write_model(scene: Scene, K: Intrinsics, views: list[View], samples: list, truth: Path) -> None:
    xyz = np.concatenate([s[0] for s in samples]) if samples else np.zeros((0, 3))
    rgb = np.concatenate([s[1] for s in samples]) if samples else np.zeros((0, 3))
    labels = [np.concatenate([s[k] for s in samples]) if samples else np.zeros(0, int) for k in (2, 3, 4)]
    seen = []  # per view: (point indices, their pixels)
    n_views = np.zeros(len(xyz), int)
    for v in views:
        uv, z = project(K, v, xyz)
        ok = (z > 0.05) & (uv[:, 0] >= 0) & (uv[:, 0] < K.width) & (uv[:, 1] >= 0) & (uv[:, 1] < K.height)
        idx = np.flatnonzero(ok)
        idx = idx[_visible(scene, v, xyz[idx])]
        seen.append((idx, uv[idx]))
        n_views[idx] += 1
    keep = n_views >= 2  # a COLMAP point needs a track of at least two images
    obs: list[list[tuple[float, float, int]]] = [[] for _ in views]
    tracks: list[list[tuple[int, int]]] = [[] for _ in range(len(xyz))]
    for vi, (idx, uv) in enumerate(seen):
        for p, (x, y) in zip(idx, uv):
            if keep[p]:
                tracks[p].append((vi + 1, len(obs[vi])))
                obs[vi].append((x, y, int(p) + 1))
    cams = "# Camera list with one line of data per camera:\n#   CAMERA_ID, MODEL, WIDTH, HEIGHT, PARAMS[]\n"
    atomic_write_text(truth / "cameras.txt", cams + "# Number of cameras: 1\n" + K.colmap() + "\n")
    buf = io.StringIO()
    buf.write("# Image list with two lines of data per image:\n"
              "#   IMAGE_ID, QW, QX, QY, QZ, TX, TY, TZ, CAMERA_ID, NAME\n#   POINTS2D[] as (X, Y, POINT3D_ID)\n")
    buf.write(f"# Number of images: {len(views)}\n")
    for vi, v in enumerate(views):
        q = rotmat_to_qvec(v.R)
        t = v.t
        buf.write(f"{vi + 1} {q[0]:.12f} {q[1]:.12f} {q[2]:.12f} {q[3]:.12f} {t[0]:.9f} {t[1]:.9f} {t[2]:.9f} 1 "
                  f"{v.name}.jpg\n")
        buf.write(" ".join(f"{x:.4f} {y:.4f} {pid}" for x, y, pid in obs[vi]) + "\n")
    atomic_write_text(truth / "images.txt", buf.getvalue())
    buf = io.StringIO()
    lab = io.StringIO()
    lab.write("point3D_id,semantic,instance,tree\n")
    buf.write("# 3D point list with one line of data per point:\n"
              "#   POINT3D_ID, X, Y, Z, R, G, B, ERROR, TRACK[] as (IMAGE_ID, POINT2D_IDX)\n")
    for p in range(len(xyz)):
        if not keep[p]:
            continue
        c = np.rint(rgb[p] * 255).astype(int)
        tr = " ".join(f"{i} {j}" for i, j in tracks[p])
        buf.write(f"{p + 1} {xyz[p, 0]:.6f} {xyz[p, 1]:.6f} {xyz[p, 2]:.6f} {c[0]} {c[1]} {c[2]} 0 {tr}\n")
        lab.write(f"{p + 1},{labels[0][p]},{labels[1][p]},{labels[2][p]}\n")
    atomic_write_text(truth / "points3D.txt", buf.getvalue())
    atomic_write_text(truth / "points3D_labels.csv", lab.getvalue())


def _write_trees(scene: Scene, max_pixels: np.ndarray, path: Path) -> None:
    """Per-tree truth of the imaged scene; apples_visible = apples with >= 5 pixels in some image."""
    lines = ["tree_id,trunk_instance,trunk_base_x,trunk_base_y,trunk_base_z,apples_total,apples_visible,"
             "mean_apple_diameter_m"]  # fmt: skip
    for tr in scene.trees:
        ap = scene.apples[scene.apples[:, 1] == tr.tree_id]
        ids = ap[:, 0].astype(int)
        vis = int(np.sum(max_pixels[ids] >= 5))
        d = 2 * ap[:, 5].mean() if len(ap) else 0.0
        lines.append(f"{tr.tree_id},{tr.trunk_instance},{tr.base[0]:.4f},{tr.base[1]:.4f},{tr.base[2]:.4f},"
                     f"{len(ids)},{vis},{d:.4f}")
    atomic_write_text(path, "\n".join(lines) + "\n")


def _write_gps(views: list[View], path: Path) -> None:
    lat0, lon0, alt0 = GPS_ORIGIN
    r_earth = 6378137.0
    lines = ["name,lat,lon,alt"]
    for v in views:
        x, y, z = v.center
        lat = lat0 + np.degrees(y / r_earth)
        lon = lon0 + np.degrees(x / (r_earth * np.cos(np.radians(lat0))))
        lines.append(f"{v.name}.jpg,{lat:.9f},{lon:.9f},{alt0 + z:.3f}")
    atomic_write_text(path, "\n".join(lines) + "\n")
