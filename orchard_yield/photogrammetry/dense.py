"""Dense cloud from the sparse model: CUDA patch-match when pycolmap has CUDA, else a CPU densifier.

pycolmap's patch-match stereo refuses to run without CUDA ("requires CUDA or HIP"), so on the CPU:
undistort the images (pycolmap), run OpenCV StereoSGBM on the best neighbour pairs of each image
(many shared points, a useful baseline angle), back-project the disparities into that image's
frame, keep the pixels where the pairs agree on the depth, then voxel-merge and drop outliers with
Open3D. Each image's points are a resumable unit."""

from __future__ import annotations

import json
import math
import time
import warnings
from pathlib import Path

import numpy as np

from orchard_yield.cloud import PointCloud
from orchard_yield.photogrammetry import sfm
from orchard_yield.runtime.files import load_npz, save_npz


def _pose(img) -> tuple[np.ndarray, np.ndarray]:
    m = np.asarray(img.cam_from_world().matrix())
    return m[:, :3], m[:, 3]


def _K(cam) -> np.ndarray:
    fx, fy, cx, cy = cam.params[:4] if len(cam.params) >= 4 else (cam.params[0], cam.params[0], *cam.params[1:3])
    return np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1.0]])


def neighbours(rec, k: int = 2, min_angle: float = 4.0, max_angle: float = 25.0) -> dict[int, list[int]]:
    """For each registered image, the ``k`` others sharing most 3D points at a useful triangulation angle."""
    obs: dict[int, set[int]] = {}
    for pid, p in rec.points3D.items():
        for el in p.track.elements:
            obs.setdefault(el.image_id, set()).add(pid)
    centres = {i: np.asarray(rec.images[i].projection_center()) for i in rec.reg_image_ids()}
    out = {}
    for i in rec.reg_image_ids():
        pts_i = obs.get(i, set())
        if not pts_i:
            out[i] = []
            continue
        med = np.median(np.array([rec.points3D[p].xyz for p in list(pts_i)[:500]]), axis=0)
        scores = []
        for j in rec.reg_image_ids():
            if j == i:
                continue
            shared = len(pts_i & obs.get(j, set()))
            if shared < 20:
                continue
            a, b = centres[i] - med, centres[j] - med
            ang = math.degrees(math.acos(np.clip(a @ b / (np.linalg.norm(a) * np.linalg.norm(b) + 1e-12), -1, 1)))
            if ang < 1.0 or ang > 2 * max_angle:
                continue
            w = min(1.0, ang / min_angle) * (1.0 if ang <= max_angle else 0.3)
            scores.append((shared * w, j))
        out[i] = [j for _, j in sorted(scores, reverse=True)[:k]]
    return out


def _pair_depth(rec, i: int, j: int, imgs: dict[int, np.ndarray], sparse_depth: tuple[float, float]):
    """Depth map (h, w) in image i's frame from StereoSGBM on the rectified pair (i, j); NaN where unknown."""
    import cv2

    ii, jj = rec.images[i], rec.images[j]
    K1, K2 = _K(ii.camera), _K(jj.camera)
    R1w, t1w = _pose(ii)
    R2w, t2w = _pose(jj)
    R = R2w @ R1w.T
    T = t2w - R @ t1w
    h, w = imgs[i].shape[:2]
    size = (w, h)
    Rr1, Rr2, P1, P2, _Q, _, _ = cv2.stereoRectify(K1, np.zeros(5), K2, np.zeros(5), size, R, T.reshape(3, 1),
                                                   flags=cv2.CALIB_ZERO_DISPARITY, alpha=1)
    m1 = cv2.initUndistortRectifyMap(K1, np.zeros(5), Rr1, P1, size, cv2.CV_32FC1)
    m2 = cv2.initUndistortRectifyMap(K2, np.zeros(5), Rr2, P2, size, cv2.CV_32FC1)
    g1 = cv2.remap(cv2.cvtColor(imgs[i], cv2.COLOR_RGB2GRAY), m1[0], m1[1], cv2.INTER_LINEAR)
    g2 = cv2.remap(cv2.cvtColor(imgs[j], cv2.COLOR_RGB2GRAY), m2[0], m2[1], cv2.INTER_LINEAR)
    vertical = abs(P2[1, 3]) > abs(P2[0, 3])
    f = P1[0, 0]
    B = abs(P2[1, 3] if vertical else P2[0, 3]) / P2[0, 0]
    if vertical:  # epipolar lines are columns: transpose so SGBM sees rows
        g1, g2 = g1.T.copy(), g2.T.copy()
    sign = -np.sign(P2[1, 3] if vertical else P2[0, 3])  # +1: the point moves left in the second image
    if sign < 0:  # mirror so disparities are positive, as SGBM expects
        g1, g2 = g1[:, ::-1].copy(), g2[:, ::-1].copy()
    zmin, zmax = sparse_depth
    dmin, dmax = f * B / zmax, f * B / zmin
    min_disp = max(0, int(math.floor(dmin)))
    num = int(math.ceil((dmax - min_disp + 1) / 16.0)) * 16
    num = int(np.clip(num, 16, 256))
    if min_disp + num > g1.shape[1] // 2:
        return None  # the pair overlaps too little after rectification
    bs = 5
    sgbm = cv2.StereoSGBM_create(minDisparity=min_disp, numDisparities=num, blockSize=bs, P1=8 * bs * bs,
                                 P2=32 * bs * bs, disp12MaxDiff=1, uniquenessRatio=10, speckleWindowSize=100,
                                 speckleRange=2, mode=cv2.STEREO_SGBM_MODE_SGBM_3WAY)  # fmt: skip
    disp = sgbm.compute(g1, g2).astype(np.float32) / 16.0
    if sign < 0:
        disp = disp[:, ::-1]
    if vertical:
        disp = disp.T
    ok = disp > max(min_disp, 0.5)
    ys, xs = np.nonzero(ok)
    d = disp[ys, xs]
    Z = f * B / d
    cx, cy = P1[0, 2], P1[1, 2]
    Xr = np.stack([(xs + 0.0 - cx) * Z / f, (ys + 0.0 - cy) * Z / P1[1, 1], Z], axis=1)
    Xc = Xr @ Rr1  # rectified → camera i (Rr1 rotates camera i into the rectified frame)
    uvz = Xc @ K1.T
    z = uvz[:, 2]
    good = z > 0
    u = np.round(uvz[good, 0] / z[good]).astype(np.int64)
    v = np.round(uvz[good, 1] / z[good]).astype(np.int64)
    z = z[good]
    inb = (u >= 0) & (u < w) & (v >= 0) & (v < h) & (z >= zmin * 0.7) & (z <= zmax * 1.4)
    u, v, z, X = u[inb], v[inb], z[inb], Xc[good][inb]
    order = np.argsort(-z, kind="stable")  # nearest last: it wins the pixel
    depth = np.full((h, w), np.nan, np.float32)
    xyz = np.full((h, w, 3), np.nan, np.float64)
    depth[v[order], u[order]] = z[order]
    xyz[v[order], u[order]] = X[order]  # exact back-projected points, not pixel centres
    return depth, xyz


def _image_points(rec, i: int, nbrs: list[int], imgs: dict[int, np.ndarray], tol: float) -> dict[str, np.ndarray]:
    img = rec.images[i]
    R, t = _pose(img)
    pts = np.array([rec.points3D[p.point3D_id].xyz for p in img.points2D if p.has_point3D()])
    if len(pts) < 10 or not nbrs:
        return {"xyz": np.zeros((0, 3)), "rgb": np.zeros((0, 3), np.uint8)}
    zs = (pts @ R.T + t)[:, 2]
    zs = zs[zs > 0]
    rng = (float(np.percentile(zs, 2)), float(np.percentile(zs, 98)))
    depths = [d for j in nbrs if (d := _pair_depth(rec, i, j, imgs, rng)) is not None]
    if not depths:
        return {"xyz": np.zeros((0, 3)), "rgb": np.zeros((0, 3), np.uint8)}
    if len(depths) == 1:
        D, P = depths[0]
    else:
        stack = np.stack([d for d, _ in depths])
        pts3 = np.stack([p for _, p in depths])
        n_ok = np.sum(np.isfinite(stack), axis=0)
        with np.errstate(all="ignore"), warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)  # all-NaN pixels are expected
            med = np.nanmedian(np.where(n_ok >= 2, stack, np.nan), axis=0)
            ok = np.abs(stack - med) <= tol * med
        agree = ok.sum(axis=0)
        D = np.where(agree >= 2, med, np.nan)
        P = np.nansum(np.where(ok[..., None], pts3, 0.0), axis=0) / np.maximum(agree, 1)[..., None]
    v, u = np.nonzero(np.isfinite(D))
    Xw = (P[v, u] - t) @ R
    return {"xyz": Xw, "rgb": imgs[i][v, u].astype(np.uint8)}


def _cpu_dense(run, rec, undist: Path, opts, timings: dict[str, float]) -> tuple[np.ndarray, np.ndarray, dict]:
    import cv2

    cv2.setNumThreads(sfm._threads(opts.threads))
    t0 = time.perf_counter()
    nb = neighbours(rec, opts.dense_neighbours)
    timings["neighbours"] = time.perf_counter() - t0
    cache: dict[int, np.ndarray] = {}

    def load(i: int) -> np.ndarray:
        if i not in cache:
            if len(cache) > 16:
                cache.pop(next(iter(cache)))
            cache[i] = cv2.cvtColor(cv2.imread(str(undist / "images" / rec.images[i].name)), cv2.COLOR_BGR2RGB)
        return cache[i]

    from orchard_yield.runtime.progress import bar

    parts_xyz, parts_rgb = [], []
    t0 = time.perf_counter()
    ids = sorted(rec.reg_image_ids())
    with bar("reconstruct: dense", len(ids)) as b:
        for i in ids:
            unit = run.unit_path("dense_" + rec.images[i].name.replace("/", "_"))
            if unit.exists():
                a = load_npz(unit)
            else:
                imgs = {k: load(k) for k in [i, *nb[i]]}
                a = _image_points(rec, i, nb[i], imgs, tol=0.01)
                save_npz(unit, **a)
            parts_xyz.append(a["xyz"])
            parts_rgb.append(a["rgb"])
            b.advance()
    timings["stereo"] = time.perf_counter() - t0
    xyz = np.concatenate(parts_xyz) if parts_xyz else np.zeros((0, 3))
    rgb = np.concatenate(parts_rgb) if parts_rgb else np.zeros((0, 3), np.uint8)
    return xyz, rgb, {"pairs": int(sum(len(v) for v in nb.values())), "raw_points": int(len(xyz))}


def _filter(xyz: np.ndarray, rgb: np.ndarray, voxel: float, seed: int) -> tuple[np.ndarray, np.ndarray]:
    import open3d as o3d

    if len(xyz) == 0:
        return xyz, rgb
    o3d.utility.random.seed(seed)
    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(xyz))
    pc.colors = o3d.utility.Vector3dVector(rgb.astype(np.float64) / 255.0)
    pc = pc.voxel_down_sample(voxel)
    pc, _ = pc.remove_statistical_outlier(nb_neighbors=16, std_ratio=2.0)
    return np.asarray(pc.points), np.clip(np.round(np.asarray(pc.colors) * 255), 0, 255).astype(np.uint8)


def _auto_voxel(rec) -> float:
    """About 1.5 dense pixels at the median sparse depth."""
    fz = []
    for i in list(rec.reg_image_ids())[:50]:
        img = rec.images[i]
        R, t = _pose(img)
        pts = np.array([rec.points3D[p.point3D_id].xyz for p in img.points2D if p.has_point3D()][:300])
        if len(pts):
            fz.append(np.median((pts @ R.T + t)[:, 2]) / img.camera.params[0])
    return float(1.5 * np.median(fz)) if fz else 0.01


def densify(run, rec, image_dir: Path, sparse_dir: Path, opts, log: Path, offset: np.ndarray):
    """(PointCloud, info) of the dense cloud; ``rec`` is the georeferenced sparse model in ``sparse_dir``."""
    import pycolmap

    from orchard_yield.runtime.progress import info

    timings: dict[str, float] = {}
    undist = run.work / "undistorted"
    marker = run.work / "undistorted.json"
    t0 = time.perf_counter()
    if not marker.exists():
        info(f"reconstruct: undistorting images to {opts.dense_max_image_size} px")
        sfm.run_step("undistort", log, opts.step_timeout_s, model=str(sparse_dir), image_dir=str(image_dir),
                     output=str(undist), max_image_size=opts.dense_max_image_size)  # fmt: skip
        marker.write_text(json.dumps({"done": True}))
    timings["undistort"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    if pycolmap.has_cuda:
        # untested here (no CUDA build of pycolmap on the CPU machines)
        fused = run.work / "fused.ply"
        info("reconstruct: CUDA patch-match stereo and fusion")
        sfm.run_step("patch_match", log, opts.step_timeout_s, workspace=str(undist), output_ply=str(fused))
        from orchard_yield.io import read_cloud

        c = read_cloud(fused)
        xyz, rgb = c.absolute, (c.rgb if c.rgb is not None else np.zeros((len(c), 3), np.uint8))
        method, extra = "pycolmap patch-match (CUDA)", {}
        timings["patch_match"] = time.perf_counter() - t0
    else:
        urec = pycolmap.Reconstruction(str(undist / "sparse"))
        info(f"reconstruct: CPU dense stereo (SGBM, {opts.dense_neighbours} neighbours per image)")
        xyz, rgb, extra = _cpu_dense(run, urec, undist, opts, timings)
        method = "CPU StereoSGBM + depth agreement"
    t0 = time.perf_counter()
    voxel = opts.dense_voxel or _auto_voxel(rec)
    xyz, rgb = _filter(xyz, rgb, voxel, opts.seed)
    timings["filter"] = time.perf_counter() - t0
    if len(xyz) < rec.num_points3D():
        info(f"reconstruct: dense stereo gave only {len(xyz)} points; keeping the sparse cloud")
        return None, {"method": method, "points": int(len(xyz)), "used": False, "timings": timings, **extra}
    cloud = PointCloud.from_absolute(xyz + offset, rgb)
    return cloud, {"method": method, "points": int(len(xyz)), "voxel_m": voxel, "used": True,
                   "timings": {k: round(v, 3) for k, v in timings.items()}, **extra}  # fmt: skip
