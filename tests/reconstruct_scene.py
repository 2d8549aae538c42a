"""A tiny ray-cast textured scene with exact cameras: test and benchmark data for `reconstruct`.

Ground plane, boxes and spheres ("apples") with a blocky multi-scale procedural texture that SIFT
can match, seen by UAV-like (overhead grid, slightly oblique) or UGV-like (side view along a row)
pinhole cameras. Rendering is Open3D's CPU ``RaycastingScene``; the truth is written as COLMAP
text (``truth/cameras.txt``, ``truth/images.txt``) and ``truth/centres.json``."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np


def _texture(p: np.ndarray, seed: int) -> np.ndarray:
    """RGB in 0..1 from hashed 3D cells at three scales (a blocky, corner-rich pattern)."""
    out = np.zeros((len(p), 3))
    for k, (scale, w) in enumerate(((0.35, 0.5), (0.12, 0.3), (0.09, 0.2))):
        c = np.floor(p / scale).astype(np.int64)
        h = (c[:, 0] * 73856093) ^ (c[:, 1] * 19349663) ^ (c[:, 2] * 83492791) ^ (seed * 2654435761 + k)
        h = (h ^ (h >> 13)) * 1274126177
        rgb = np.stack([(h >> s) & 255 for s in (0, 8, 16)], axis=1) / 255.0
        out += w * rgb
    return np.clip(out, 0, 1)


def _look_at(centre: np.ndarray, target: np.ndarray, up=(0.0, 0.0, 1.0)) -> np.ndarray:
    """World-to-camera rotation (COLMAP: x right, y down, z forward): synth's camera helper."""
    from orchard_yield.synth.images import look_at

    return look_at(centre, target, "", up).R


def _scene(rng: np.random.Generator, length: float = 16.0):
    """The scene; ``length`` > 16 m lengthens the ground and the row of posts along x (a long UGV drive)."""
    import open3d as o3d

    meshes = [o3d.geometry.TriangleMesh.create_box(length, 16, 0.1).translate((-length / 2, -8, -0.1))]
    apples = []
    for _ in range(10):
        s = rng.uniform(0.4, 1.2, 3)
        b = o3d.geometry.TriangleMesh.create_box(*s).translate((rng.uniform(-4, 3.5), rng.uniform(-3, 2.5), 0))
        meshes.append(b)
    for _ in range(12):
        c = np.array([rng.uniform(-4, 4), rng.uniform(-3, 3), rng.uniform(0.2, 1.5)])
        r = rng.uniform(0.15, 0.3)
        meshes.append(o3d.geometry.TriangleMesh.create_sphere(r, 12).translate(c))
        apples.append([*c, r])
    half = max(5.0, length / 2 - 3.0)
    for x in np.arange(-half, half + 0.5, 1.25):  # a "tree row" of posts along x (what a UGV drives past)
        meshes.append(o3d.geometry.TriangleMesh.create_box(0.45, 0.45, 1.8).translate((x, -0.2, 0)))
    if length > 16:  # more boxes and apples along the longer row, drawn apart (the 16 m scene stays as it was)
        r2 = np.random.default_rng(int(rng.integers(2**31)))
        for _ in range(int(length)):
            x = r2.uniform(-half, half)
            s = r2.uniform(0.3, 0.9, 3)
            meshes.append(o3d.geometry.TriangleMesh.create_box(*s).translate((x, r2.uniform(0.5, 3.0), 0)))
            c = np.array([r2.uniform(-half, half), r2.uniform(-0.6, 0.4), r2.uniform(0.3, 1.6)])
            r = r2.uniform(0.15, 0.3)
            meshes.append(o3d.geometry.TriangleMesh.create_sphere(r, 12).translate(c))
            apples.append([*c, r])
    rc = o3d.t.geometry.RaycastingScene(nthreads=1)
    for m in meshes:
        rc.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(m))
    return rc, np.array(apples)


def cameras(
    sensor: str, n: int, rng: np.random.Generator, spacing: float = 0.6, gap: tuple[int, float] | None = None
) -> list[tuple[np.ndarray, np.ndarray]]:
    """(R world→camera, centre) per view; a UGV view every ``spacing`` m along the row, and with ``gap``
    = (k, g) ``g`` m more between views k and k + 1 (the robot sped up: little overlap there)."""
    out = []
    if sensor == "uav":
        cols = int(np.ceil(np.sqrt(n * 4 / 3)))
        rows = int(np.ceil(n / cols))
        for k in range(n):
            i, j = k % cols, k // cols
            x = -3.0 + 6.0 * i / max(cols - 1, 1)
            y = -2.2 + 4.4 * j / max(rows - 1, 1)
            c = np.array([x, y, 7.0]) + rng.normal(0, 0.1, 3)
            target = np.array([x * 0.6, y * 0.6, 0.0]) + rng.normal(0, 0.2, 3)
            out.append((_look_at(c, target, up=(0, 1, 0)), c))
    else:
        for k in range(n):
            x = spacing * (k - n / 2)  # a frame every `spacing` m
            if gap is not None:
                x += gap[1] * (0.5 if k > gap[0] else -0.5)
            c = np.array([x, -4.0, 1.1]) + rng.normal(0, 0.03, 3)
            out.append((_look_at(c, np.array([x + 0.3, 0.0, 0.5])), c))
    return out


def scene_length(sensor: str, n: int, spacing: float = 0.6, gap: tuple[int, float] | None = None) -> float:
    """16 m, or for a UGV drive longer than the 16 m scene allows, the drive plus 4 m at each end."""
    drive = spacing * n + (gap[1] if gap else 0.0)
    return 16.0 if sensor != "ugv" or drive + 6 <= 16 else round(drive + 8.0, 3)


def render_views(
    out: str | Path, sensor: str = "uav", n: int = 12, width: int = 480, height: int = 360, seed: int = 0,
    spacing: float = 0.6, gap: tuple[int, float] | None = None,
) -> dict:
    """Render ``n`` JPEG views into ``out/images/<sensor>/`` and the truth into ``out/truth/<sensor>/``
    (a UGV view every ``spacing`` m, ``gap`` as in :func:`cameras`; the row is lengthened when the drive
    would leave it)."""
    import cv2
    import open3d as o3d

    rng = np.random.default_rng(seed)
    length = scene_length(sensor, n, spacing, gap)
    rc, apples = _scene(rng, length)
    out = Path(out)
    img_dir = out / "images" / sensor
    truth = out / "truth" / sensor
    img_dir.mkdir(parents=True, exist_ok=True)
    truth.mkdir(parents=True, exist_ok=True)
    f = 0.9 * width
    cx, cy = width / 2, height / 2
    ss = 2  # supersampling against texture aliasing (it breaks feature matching)
    u, v = np.meshgrid((np.arange(width * ss) + 0.5) / ss, (np.arange(height * ss) + 0.5) / ss)
    dirs_cam = np.stack([(u - cx) / f, (v - cy) / f, np.ones_like(u)], axis=-1).reshape(-1, 3)
    lines, centres = [], {}
    light = np.array([0.3, -0.4, 0.85])
    light /= np.linalg.norm(light)
    for k, (R, c) in enumerate(cameras(sensor, n, rng, spacing, gap)):
        d = dirs_cam @ R  # camera → world: R.T @ d
        rays = np.concatenate([np.broadcast_to(c, d.shape), d], axis=1).astype(np.float32)
        hit = rc.cast_rays(o3d.core.Tensor(rays))
        t = hit["t_hit"].numpy()
        nrm = hit["primitive_normals"].numpy()
        ok = np.isfinite(t)
        p = c + d * np.where(ok, t, 0)[:, None]
        col = _texture(p, seed) * (0.55 + 0.45 * np.abs(nrm @ light))[:, None]
        col[~ok] = (0.55, 0.7, 0.9)
        img = cv2.resize((col.reshape(height * ss, width * ss, 3) * 255).astype(np.float32), (width, height),
                         interpolation=cv2.INTER_AREA)
        img = np.clip(np.round(img), 0, 255).astype(np.uint8)
        name = f"{sensor}_{k:03d}.jpg"
        cv2.imwrite(str(img_dir / name), img[:, :, ::-1], [cv2.IMWRITE_JPEG_QUALITY, 92])
        q = _quat(R)
        tvec = -R @ c
        lines.append(f"{k + 1} {' '.join(f'{x:.10f}' for x in q)} {' '.join(f'{x:.10f}' for x in tvec)} 1 {name}\n\n")
        centres[name] = c.tolist()
    (truth / "cameras.txt").write_text(f"1 PINHOLE {width} {height} {f} {f} {cx} {cy}\n")
    (truth / "images.txt").write_text("".join(lines))
    (truth / "points3D.txt").write_text("")
    info = {"centres": centres, "apples": apples.tolist(), "camera": [f, f, cx, cy], "extent": length,
            "length": length}
    (truth / "centres.json").write_text(json.dumps(info, indent=1))
    return info


def _quat(R: np.ndarray) -> np.ndarray:
    """Rotation matrix → (qw, qx, qy, qz)."""
    from scipy.spatial.transform import Rotation

    x, y, z, w = Rotation.from_matrix(R).as_quat()
    return np.array([w, x, y, z])


def umeyama(src: np.ndarray, dst: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
    """Similarity (s, R, t) minimising |s R src + t - dst|² (Umeyama 1991)."""
    ms, md = src.mean(axis=0), dst.mean(axis=0)
    a, b = src - ms, dst - md
    U, S, Vt = np.linalg.svd(b.T @ a / len(src))
    D = np.eye(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:
        D[2, 2] = -1
    R = U @ D @ Vt
    s = float(np.trace(np.diag(S) @ D) / (a**2).sum(axis=1).mean())
    return s, R, md - s * R @ ms


def evaluate(stage_dir: str | Path, truth_dir: str | Path, seed: int = 0, tol: float = 0.02) -> dict:
    """Registered fraction, camera-centre error / scene extent after a similarity fit to the truth, and
    for the cloud: median distance to the true surfaces (m) and apples with ≥ 3 points within ``tol``."""
    import open3d as o3d
    import pycolmap

    from orchard_yield.io import read_cloud

    truth = json.loads((Path(truth_dir) / "centres.json").read_text())
    rec = pycolmap.Reconstruction(str(Path(stage_dir) / "sparse"))
    est = {rec.images[i].name: np.asarray(rec.images[i].projection_center()) for i in rec.reg_image_ids()}
    names = [n for n in truth["centres"] if n in est]
    src = np.array([est[n] for n in names])
    dst = np.array([truth["centres"][n] for n in names])
    s, R, t = umeyama(src, dst)
    err = np.linalg.norm((s * src @ R.T + t) - dst, axis=1)
    out = {"registered_fraction": len(names) / len(truth["centres"]),
           "centre_error_max_rel": float(err.max() / truth["extent"]),
           "centre_error_median_m": float(np.median(err))}  # fmt: skip
    cloud_path = Path(stage_dir) / "cloud.ply"
    if cloud_path.exists():
        rep = json.loads((Path(stage_dir) / "report.json").read_text())
        xyz = read_cloud(cloud_path).absolute - np.asarray(rep.get("offset", [0, 0, 0]))
        p = s * xyz @ R.T + t
        rc, apples = _scene(np.random.default_rng(seed), truth.get("length", 16.0))
        d = rc.compute_distance(o3d.core.Tensor(p.astype(np.float32))).numpy()
        covered = 0
        for cx, cy, cz, r in apples:
            near = np.abs(np.linalg.norm(p - [cx, cy, cz], axis=1) - r) < tol
            covered += int(near.sum() >= 3)
        sparse = np.array([q.xyz for q in rec.points3D.values()])
        sp = s * sparse @ R.T + t
        sparse_cov = sum(int((np.abs(np.linalg.norm(sp - a[:3], axis=1) - a[3]) < tol).sum() >= 3) for a in apples)
        out.update(cloud_points=len(p), cloud_median_error_m=float(np.median(d)),
                   cloud_p90_error_m=float(np.percentile(d, 90)), apples=len(apples), apples_covered=covered,
                   sparse_points=len(sp), sparse_apples_covered=sparse_cov)  # fmt: skip
    return out
