"""Place and scale a reconstruction: EXIF GPS → similarity to local metric ENU/UTM, or level + `--scale-from`.

All functions change the ``pycolmap.Reconstruction`` in place and return what they did (for
report.json). Local coordinates stay small; the absolute position is the recorded offset."""

from __future__ import annotations

import math
import re
from typing import Any

import numpy as np

from orchard_yield.errors import InputError, ProcessingError


def _centres(rec) -> dict[str, np.ndarray]:
    return {rec.images[i].name: np.asarray(rec.images[i].projection_center()) for i in rec.reg_image_ids()}


def _sim(rec, scale: float, R: np.ndarray, t: np.ndarray) -> None:
    import pycolmap

    rec.transform(pycolmap.Sim3d(float(scale), pycolmap.Rotation3d(np.asarray(R, float)), np.asarray(t, float)))


def up_hint(rec, sensor: str, nadir: set[str] | None = None) -> np.ndarray:
    """Rough world 'up' from the cameras: UAV cameras look down; UGV cameras are upright (image y = down).

    ``nadir``: names of UAV views known to look straight down (DJI gimbal pitch); when at least 2 are
    registered only they are used, since oblique views tilt the mean viewing direction."""
    ids = list(rec.reg_image_ids())
    if sensor == "uav" and nadir:
        only = [i for i in ids if rec.images[i].name in nadir]
        ids = only if len(only) >= 2 else ids
    axes = []
    for i in ids:
        R = np.asarray(rec.images[i].cam_from_world().rotation.matrix())
        axes.append(-R[2] if sensor == "uav" else -R[1])  # rows of R: camera axes in world coordinates
    u = np.mean(axes, axis=0)
    return u / (np.linalg.norm(u) + 1e-12)


def ground_plane(rec, seed: int = 0, up: np.ndarray | None = None) -> tuple[np.ndarray, float] | None:
    """(unit normal pointing to the cameras, d) of the ground plane n·x + d = 0 in the sparse points.

    With ``up``, the largest of the first few RANSAC planes whose normal is within 35° of it (a row of
    trunks or a canopy wall can be a larger plane than the ground seen by a UGV)."""
    xyz = np.array([p.xyz for p in rec.points3D.values()])
    if len(xyz) < 50:
        return None
    import open3d as o3d

    ext = float(np.linalg.norm(np.percentile(xyz, 95, axis=0) - np.percentile(xyz, 5, axis=0)))
    o3d.utility.random.seed(seed)
    cams = np.array(list(_centres(rec).values()))
    rest = xyz
    for _ in range(4 if up is not None else 1):
        if len(rest) < max(30, 0.05 * len(xyz)):
            break
        pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(rest))
        (a, b, c, d), inl = pc.segment_plane(max(ext * 0.01, 1e-6), 3, 500)
        if len(inl) < 0.05 * len(xyz):
            break
        n = np.array([a, b, c])
        s = np.linalg.norm(n)
        n, d = n / s, d / s
        if np.median(cams @ n + d) < 0:
            n, d = -n, -d
        if up is None or n @ up > math.cos(math.radians(35)):
            return n, float(d)
        rest = np.delete(rest, inl, axis=0)
    return None


def _rot_a_to_b(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    a, b = a / np.linalg.norm(a), b / np.linalg.norm(b)
    axis = np.cross(a, b)
    s, c = np.linalg.norm(axis), float(a @ b)
    if s < 1e-12:
        return np.eye(3) if c > 0 else Rotation.from_rotvec(np.pi * _any_perp(a)).as_matrix()
    return Rotation.from_rotvec(axis / s * math.atan2(s, c)).as_matrix()


def _any_perp(a: np.ndarray) -> np.ndarray:
    v = np.cross(a, [1.0, 0, 0])
    if np.linalg.norm(v) < 1e-6:
        v = np.cross(a, [0, 1.0, 0])
    return v / np.linalg.norm(v)


def level_with_ground(rec, seed: int = 0, sensor: str = "uav", nadir: set[str] | None = None) -> dict[str, Any]:
    """Without GPS: rotate so the ground plane is z = 0 with +Z up and the camera path runs along +X."""
    up = up_hint(rec, sensor, nadir)
    gp = ground_plane(rec, seed, up)
    how = "ground plane"
    if gp is None:  # no clear ground: the cameras' up axis, the floor at the lowest 5 % of the points
        xyz = np.array([p.xyz for p in rec.points3D.values()]).reshape(-1, 3)
        if len(xyz) < 10:
            raise ProcessingError("too few sparse points to level the model", "use images with GPS")
        gp = (up, -float(np.percentile(xyz @ up, 5)))
        how = "camera up axis (no clear ground plane)"
    n, d = gp
    R = _rot_a_to_b(n, np.array([0, 0, 1.0]))
    p0 = -d * n  # a point on the plane
    _sim(rec, 1.0, R, -R @ p0)
    cams = np.array(list(_centres(rec).values()))
    xy = cams[:, :2] - cams[:, :2].mean(axis=0)
    if len(xy) >= 2 and np.linalg.norm(xy) > 0:
        _, _, vt = np.linalg.svd(xy, full_matrices=False)
        ang = -math.atan2(vt[0, 1], vt[0, 0])
        Rz = np.array([[math.cos(ang), -math.sin(ang), 0], [math.sin(ang), math.cos(ang), 0], [0, 0, 1]])
        c = np.r_[cams[:, :2].mean(axis=0), 0.0]
        _sim(rec, 1.0, Rz, -Rz @ c)
    return {"method": f"levelled by the {how}", "metric": False}


def parse_scale_from(spec: str | None) -> tuple[str, Any] | None:
    """``height:H`` (median camera height above ground, m) or ``distance:A.jpg,B.jpg,D`` (camera centres, m)."""
    if not spec:
        return None
    m = re.fullmatch(r"\s*height\s*[:=]\s*([0-9.eE+-]+)\s*", spec)
    if m:
        h = float(m.group(1))
        if not (math.isfinite(h) and h > 0):
            raise InputError(f"--scale-from height must be positive metres (got {spec!r})")
        return ("height", h)
    m = re.fullmatch(r"\s*distance\s*[:=]\s*([^,]+),([^,]+),\s*([0-9.eE+-]+)\s*", spec)
    if m:
        d = float(m.group(3))
        if not (math.isfinite(d) and d > 0):
            raise InputError(f"--scale-from distance must be positive metres (got {spec!r})")
        return ("distance", (m.group(1).strip(), m.group(2).strip(), d))
    raise InputError(f"--scale-from {spec!r} is not understood",
                     "use height:1.5 (camera height above ground, m) or distance:A.jpg,B.jpg,2.0 (m between cameras)")  # fmt: skip


def apply_scale(rec, spec: tuple[str, Any]) -> dict[str, Any]:
    """Scale a levelled model (ground at z = 0) to metres from a known height or distance."""
    cams = _centres(rec)
    kind, val = spec
    if kind == "height":
        h = float(np.median([c[2] for c in cams.values()]))
        if h <= 0:
            raise ProcessingError("cameras are not above the fitted ground plane; cannot scale from height")
        s = val / h
    else:
        a, b, d = val
        for n in (a, b):
            if n not in cams:
                raise InputError(f"--scale-from image {n} is not registered in the reconstruction",
                                 f"pick two registered images, e.g. {', '.join(sorted(cams)[:2])}")  # fmt: skip
        dist = float(np.linalg.norm(cams[a] - cams[b]))
        if dist <= 0:
            raise ProcessingError(f"images {a} and {b} have the same camera centre; cannot scale from them")
        s = d / dist
    _sim(rec, s, np.eye(3), np.zeros(3))
    return {"method": f"scale-from {kind}", "scale": s, "metric": True}


def gps_local(photos, crs: str) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    """Local metric positions of the photos with GPS and the recorded origin/offset."""
    import pycolmap

    named = [(p.name, p.gps) for p in photos if p.gps is not None]
    lla = np.array([g for _, g in named], float)
    g = pycolmap.GPSTransform()
    if crs == "utm":
        xyz, zone = g.ellipsoid_to_utm(lla)
        offset = np.floor(xyz.min(axis=0))
        local = xyz - offset
        origin = {"crs": "utm", "zone": int(zone), "hemisphere": "N" if lla[0, 0] >= 0 else "S",
                  "offset": offset.tolist()}  # fmt: skip
    else:
        lat, lon, alt = lla[0]
        local = g.ellipsoid_to_enu(lla, lat, lon, alt)
        origin = {"crs": "enu", "lat": lat, "lon": lon, "alt": alt, "offset": [0.0, 0.0, 0.0]}
    return {n: local[i] for i, (n, _) in enumerate(named)}, origin


def crs_of(georef: dict[str, Any]) -> dict[str, Any] | None:
    """The CRS record (io.crs) of a georeferenced model: WGS 84 / UTM zone, or the local ENU frame at the
    origin; None for a model levelled without GPS (local coordinates)."""
    from orchard_yield.io import crs

    o = georef.get("origin")
    if not o:
        return None
    if o["crs"] == "utm":
        return crs.utm(o["zone"], o["hemisphere"])
    return crs.enu(o["lat"], o["lon"], o["alt"])


def gps_trust(photos, names: list[str], centres: np.ndarray, residuals: np.ndarray,
              max_scale_error: float) -> dict[str, Any]:
    """Can these GPS positions fix the model's scale? The relative scale error of a similarity fit to n
    positions with error σ spread over S (RMS distance of the aligned camera centres from their mean) is
    about σ / (S √n); σ is the larger of the residual RMS and the receivers' stated error: the residual
    alone can look small when the noise exceeds the camera path, because the fit then shrinks the model
    (issue #17: 2.5 m residual, scale 0.41 for phones stating 6-16 m). Trusted when ≤ ``max_scale_error``."""
    spread = float(np.sqrt(np.mean(np.sum((centres - centres.mean(axis=0)) ** 2, axis=1))))
    rms = float(np.sqrt(np.mean(residuals**2)))
    used = set(names)
    stated = [(p.gps_error, p.gps_error_source) for p in photos if p.name in used and p.gps_error is not None]
    stated_m = float(np.median([e for e, _ in stated])) if stated else None
    sigma = max(rms, stated_m or 0.0)
    u = sigma / (spread * math.sqrt(len(names))) if spread > 0 else math.inf
    out: dict[str, Any] = {"camera_spread_m": spread, "gps_residual_rms_m": rms, "gps_stated_error_m": stated_m,
                           "gps_stated_error_source": sorted({s for _, s in stated}) or None,
                           "gps_stated_error_images": len(stated), "scale_uncertainty": u,
                           "max_scale_error": max_scale_error, "scale_trusted": bool(u <= max_scale_error)}  # fmt: skip
    if not out["scale_trusted"]:
        why = (f"stated error {stated_m:.1f} m, " if stated_m is not None else "") + f"residual {rms:.2f} m"
        out["reason"] = (f"the GPS cannot fix the scale ({why} against cameras spread over {spread:.2f} m: scale "
                         f"uncertain by ~{100 * min(u, 99):.0f} %)")  # fmt: skip
    return out


def align_to_gps(
    rec, photos, crs: str = "enu", max_error: float = 5.0, seed: int = 0, sensor: str = "ugv",
    max_scale_error: float = 0.05, nadir: set[str] | None = None,
) -> dict[str, Any]:
    """Similarity alignment of the model to GPS positions (RANSAC); fixes roll with the ground on a line.

    ``trust`` in the result says whether the GPS fixed the scale (``gps_trust``); when it did not,
    ``metric`` is False and the caller levels/scales the model another way."""
    import pycolmap

    local, origin = gps_local(photos, crs)
    reg = _centres(rec)
    names = [n for n in local if n in reg]
    if len(names) < 3:
        raise ProcessingError(f"only {len(names)} registered images carry GPS; 3 are needed to georeference")
    tgt = np.array([local[n] for n in names])
    ro = pycolmap.RANSACOptions()
    ro.max_error = max_error
    ro.random_seed = seed
    sim = pycolmap.align_reconstruction_to_locations(rec, names, tgt, 3, ro)
    if sim is None:
        raise ProcessingError("GPS alignment failed: camera positions do not agree with the EXIF GPS",
                              "check the GPS tags, or rerun without them via --no-gps")  # fmt: skip
    rec.transform(sim)
    after = _centres(rec)
    res = np.array([np.linalg.norm(after[n] - local[n]) for n in names])
    trust = gps_trust(photos, names, np.array([after[n] for n in names]), res, max_scale_error)
    out: dict[str, Any] = {"method": "gps", "metric": trust["scale_trusted"], "scale": float(sim.scale),
                           "origin": origin, "gps_images": len(names), "gps_residual_median_m": float(np.median(res)),
                           "trust": trust}  # fmt: skip
    # collinear positions (a straight UGV row, one flight line) leave the roll about the line free;
    # (near-)collinear: the RMS distance from the best line is under 1 m (GPS noise) or 5 % of its length
    c = tgt - tgt.mean(axis=0)
    sv = np.linalg.svd(c, compute_uv=False) / math.sqrt(len(c))
    if sv[1] < max(1.0, 0.05 * sv[0]):
        axis = np.linalg.svd(c, full_matrices=False)[2][0]
        up = up_hint(rec, sensor, nadir)
        gp = ground_plane(rec, seed, up)
        # without a clear ground plane: the cameras' up axis (UGV upright; UAV near-nadir, gimbal-levelled)
        z = np.array([0, 0, 1.0])
        if gp is not None or sensor == "ugv" or up @ z > math.cos(math.radians(25)):
            n = gp[0] if gp is not None else up
            npp, zp = n - (n @ axis) * axis, z - (z @ axis) * axis
            ang = math.atan2(np.cross(npp, zp) @ axis, npp @ zp)
            from scipy.spatial.transform import Rotation

            R = Rotation.from_rotvec(axis * ang).as_matrix()
            ctr = tgt.mean(axis=0)
            _sim(rec, 1.0, R, ctr - R @ ctr)
            how = ("ground plane" if gp is not None else "camera up axis (assumes a level-mounted camera)"
                   if sensor == "ugv" else "mean viewing direction (assumes near-nadir views)")  # fmt: skip
            out["roll_fixed"] = how
            out["warning"] = ("GPS positions lie on a line: the roll about the driving direction was set from "
                              f"the {how}, not measured (no IMU gravity or markers)")  # fmt: skip
        else:
            out["roll_fixed"] = False
            out["warning"] = "GPS positions lie on a line: the roll about the driving direction is NOT fixed"
    else:
        out["roll_fixed"] = True
    return out
