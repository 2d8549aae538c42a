"""pycolmap Structure-from-Motion steps, each with explicit input/output paths, skipping finished work.

Every pycolmap call runs in a child process (:func:`run_step`): some pycolmap failures abort
the interpreter, which would otherwise kill the CLI without a message. The child's stdout/stderr
(glog) go to a log file whose last lines become the error message.

Resume (Hierarchical-Localization style): the feature database is kept between runs; images
already extracted are skipped (pycolmap skips them by name, and :func:`sync_database` first drops
images whose content hash changed, since pycolmap would never re-extract them), the existing
shared camera is reused (otherwise a resumed extraction creates a second camera), and matching
skips pairs already in the database (pycolmap does this itself)."""

from __future__ import annotations

import json
import os
import shutil
import sqlite3
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from orchard_yield.errors import ProcessingError

MAX_IMAGE_ID = 2147483647  # COLMAP pair_id = id1 * MAX_IMAGE_ID + id2


# ============================================================================ child process
def _last_lines(log: Path, n: int = 3) -> str:
    try:
        lines = [ln.strip() for ln in log.read_text(errors="replace").splitlines() if ln.strip()]
    except OSError:
        return ""
    useful = [ln for ln in lines if not ln.startswith(("I2", "====", "W2"))] or lines
    return " | ".join(useful[-n:])[-400:]


def run_step(step: str, log_path: Path, timeout: float | None = None, **kwargs: Any) -> dict[str, Any]:
    """Run ``STEPS[step](**kwargs)`` in a child Python; any failure becomes a one-line ProcessingError.

    A subprocess (not multiprocessing's spawn, which re-runs an unguarded ``__main__`` script) running
    ``python -m orchard_yield.photogrammetry.worker STEP ARGS.json RESULT.json``."""
    log_path = Path(log_path)
    log_path.parent.mkdir(parents=True, exist_ok=True)
    tmp = log_path.parent / ".steps"
    tmp.mkdir(exist_ok=True)
    args, result = tmp / f"{step}.args.json", tmp / f"{step}.result.json"
    args.write_text(json.dumps(kwargs))
    result.unlink(missing_ok=True)
    with open(log_path, "a") as fh:
        fh.write(f"==== {step} {time.strftime('%Y-%m-%d %H:%M:%S')}\n")
        fh.flush()
        try:
            proc = subprocess.run([sys.executable, "-m", "orchard_yield.photogrammetry.worker", step, str(args), str(result)],
                                  stdin=subprocess.DEVNULL, stdout=fh, stderr=fh, timeout=timeout)  # fmt: skip
        except subprocess.TimeoutExpired:
            raise ProcessingError(f"pycolmap {step} did not finish within {timeout:.0f} s", f"see {log_path}") from None
    if proc.returncode != 0 or not result.exists():
        rc = proc.returncode
        how = f"was killed by signal {-rc}" if rc < 0 else ("aborted" if rc == 134 else "failed")
        raise ProcessingError(f"pycolmap {step} {how}: {_last_lines(log_path) or 'no message'}", f"full log: {log_path}")
    return json.loads(result.read_text())


# ============================================================================ database bookkeeping
def _pair_id(a: int, b: int) -> int:
    a, b = min(a, b), max(a, b)
    return a * MAX_IMAGE_ID + b


def db_images(db_path: Path) -> dict[str, tuple[int, int]]:
    """name → (image_id, camera_id) of images with keypoints in the database."""
    if not Path(db_path).exists():
        return {}
    con = sqlite3.connect(db_path)
    try:
        rows = con.execute(
            "SELECT images.name, images.image_id, images.camera_id FROM images "
            "JOIN keypoints ON keypoints.image_id = images.image_id"
        ).fetchall()
    except sqlite3.DatabaseError:
        return {}
    finally:
        con.close()
    return {n: (int(i), int(c)) for n, i, c in rows}


def _drop_images(con: sqlite3.Connection, ids: list[int]) -> None:
    # pycolmap.Database has no delete_image; the rows are removed directly (as hloc does).
    for i in ids:
        con.execute("DELETE FROM keypoints WHERE image_id=?", (i,))
        con.execute("DELETE FROM descriptors WHERE image_id=?", (i,))
        con.execute("DELETE FROM pose_priors WHERE corr_data_id=?", (i,))
        frames = [r[0] for r in con.execute("SELECT frame_id FROM frame_data WHERE data_id=? AND sensor_type=1", (i,))]
        con.execute("DELETE FROM frame_data WHERE data_id=? AND sensor_type=1", (i,))
        for f in frames:
            if not con.execute("SELECT 1 FROM frame_data WHERE frame_id=?", (f,)).fetchone():
                con.execute("DELETE FROM frames WHERE frame_id=?", (f,))
        con.execute("DELETE FROM images WHERE image_id=?", (i,))
        lo, hi = i * MAX_IMAGE_ID, (i + 1) * MAX_IMAGE_ID
        for table in ("matches", "two_view_geometries"):
            con.execute(f"DELETE FROM {table} WHERE pair_id >= ? AND pair_id < ?", (lo, hi))  # i is the first
            con.execute(f"DELETE FROM {table} WHERE pair_id % ? = ?", (MAX_IMAGE_ID, i))  # i is the second


def sync_database(db_path: Path, hashes: dict[str, str], state_path: Path) -> dict[str, Any]:
    """Drop images from the database whose file changed (hash) or that are no longer part of the set.

    Returns {"keep": names already extracted, "todo": names to extract, "dropped": names removed}."""
    state = json.loads(state_path.read_text()) if state_path.exists() else {}
    known = state.get("hashes", {})
    have = db_images(db_path)
    stale = [n for n in have if n not in hashes or known.get(n) != hashes[n]]
    # an image row without keypoints (an interrupted extraction) is dropped as well
    if Path(db_path).exists():
        con = sqlite3.connect(db_path)
        try:
            rows = con.execute("SELECT name, image_id FROM images").fetchall()
            ids = {n: i for n, i in rows}
            half = [n for n in ids if n not in have]
            drop = sorted(set(stale) | set(half))
            if drop:
                _drop_images(con, [ids[n] for n in drop])
                con.commit()
        finally:
            con.close()
    else:
        drop = []
    keep = sorted(n for n in have if n not in stale)
    todo = sorted(n for n in hashes if n not in keep)
    return {"keep": keep, "todo": todo, "dropped": [n for n in drop if n in have]}


def record_hashes(state_path: Path, db_path: Path, hashes: dict[str, str]) -> None:
    from orchard_yield.runtime.files import atomic_write_json

    have = db_images(db_path)
    atomic_write_json(state_path, {"hashes": {n: h for n, h in sorted(hashes.items()) if n in have}})


def db_stats(db_path: Path) -> dict[str, int]:
    con = sqlite3.connect(db_path)
    try:
        q = lambda s: int(con.execute(s).fetchone()[0])  # noqa: E731
        return {
            "images": q("SELECT COUNT(*) FROM images"),
            "cameras": q("SELECT COUNT(*) FROM cameras"),
            "matched_pairs": q("SELECT COUNT(*) FROM matches WHERE rows > 0"),
            "verified_pairs": q("SELECT COUNT(*) FROM two_view_geometries WHERE rows > 0"),
        }
    finally:
        con.close()


def links(db_path: Path, names: list[str], to: set[str]) -> dict[str, tuple[str | None, int]]:
    """name → (the image of ``to`` it shares most verified inlier matches with, their number)."""
    con = sqlite3.connect(db_path)
    try:
        ids = {int(i): n for i, n in con.execute("SELECT image_id, name FROM images")}
        rows = con.execute("SELECT pair_id, rows FROM two_view_geometries WHERE rows > 0").fetchall()
    finally:
        con.close()
    best: dict[str, tuple[str | None, int]] = {n: (None, 0) for n in names}
    for pid, n in rows:
        a, b = ids.get(int(pid) // MAX_IMAGE_ID), ids.get(int(pid) % MAX_IMAGE_ID)
        for x, y in ((a, b), (b, a)):
            if x in best and y in to and n > best[x][1]:
                best[x] = (y, int(n))
    return best


# ============================================================================ steps (run in the child)
def _threads(n: int | None) -> int:
    return int(n) if n and n > 0 else (os.cpu_count() or 1)


def step_extract(
    database: str, image_dir: str, names: list[str], camera_model: str, camera_params: list[float] | None,
    existing_camera_id: int, max_image_size: int, max_num_features: int, threads: int | None,
) -> dict[str, Any]:  # fmt: skip
    """SIFT features of ``names`` into ``database`` (CPU; one shared camera)."""
    import pycolmap

    ro = pycolmap.ImageReaderOptions()
    ro.camera_model = camera_model
    if camera_params:
        ro.camera_params = ",".join(repr(float(x)) for x in camera_params)
    if existing_camera_id > 0:
        ro.existing_camera_id = existing_camera_id  # reuse the shared camera on resume
    eo = pycolmap.FeatureExtractionOptions()
    eo.num_threads = _threads(threads)
    eo.max_image_size = max_image_size
    eo.sift.max_num_features = max_num_features
    eo.use_gpu = False
    pycolmap.extract_features(database, image_dir, image_names=names, camera_mode=pycolmap.CameraMode.SINGLE,
                              reader_options=ro, extraction_options=eo, device=pycolmap.Device.cpu)  # fmt: skip
    return {"extracted": len(names)}


def step_pose_priors(database: str, priors: dict[str, list[float]]) -> dict[str, Any]:
    """Write WGS84 pose priors (lat, lon, alt) for images that have none (spatial matching uses them)."""
    import numpy as np
    import pycolmap

    db = pycolmap.Database.open(database)
    n = 0
    try:
        have = {p.corr_data_id.id for p in db.read_all_pose_priors()}
        for img in db.read_all_images():
            if img.name in priors and img.image_id not in have:
                prior = pycolmap.PosePrior()
                prior.corr_data_id = img.data_id
                prior.position = np.asarray(priors[img.name], float)
                prior.coordinate_system = pycolmap.PosePriorCoordinateSystem.WGS84
                db.write_pose_prior(prior)
                n += 1
    finally:
        db.close()
    return {"written": n}


def step_match(database: str, method: str, overlap: int, threads: int | None, max_ratio: float) -> dict[str, Any]:
    """Match and verify image pairs; pairs already in the database are skipped by pycolmap."""
    import pycolmap

    mo = pycolmap.FeatureMatchingOptions()
    mo.num_threads = _threads(threads)
    mo.use_gpu = False
    mo.sift.max_ratio = max_ratio
    dev = pycolmap.Device.cpu
    if method == "exhaustive":
        pycolmap.match_exhaustive(database, matching_options=mo, device=dev)
    elif method == "sequential":
        po = pycolmap.SequentialPairingOptions()
        po.overlap = overlap
        po.quadratic_overlap = True
        po.loop_detection = False  # needs a vocabulary tree, which pycolmap would try to download
        pycolmap.match_sequential(database, matching_options=mo, pairing_options=po, device=dev)
    elif method == "spatial":
        po = pycolmap.SpatialPairingOptions()
        po.max_num_neighbors = max(overlap * 2, 20)
        po.ignore_z = True
        pycolmap.match_spatial(database, matching_options=mo, pairing_options=po, device=dev)
    else:
        raise ValueError(f"unknown matcher {method}")
    return {}


def step_map(
    database: str, image_dir: str, output: str, mapper: str, names: list[str], fix_intrinsics: bool,
    threads: int | None, seed: int, join: bool = True,
) -> dict[str, Any]:  # fmt: skip
    """Incremental or global mapping + bundle adjustment of ``names``; models into ``output/<i>/``.

    With ``join`` (incremental only), frames left out of the largest model are registered into it
    afterwards with relaxed thresholds (:func:`_join`)."""
    import pycolmap

    pycolmap.set_random_seed(seed)
    out = Path(output)
    shutil.rmtree(out, ignore_errors=True)  # an interrupted mapping restarts cleanly
    out.mkdir(parents=True)
    nt = _threads(threads)
    if mapper == "global":
        o = pycolmap.GlobalPipelineOptions()
        o.image_names = names
        o.num_threads = nt
        o.random_seed = seed
        o.mapper.num_threads = nt
        o.mapper.random_seed = seed
        o.mapper.global_positioning.use_gpu = False
        o.mapper.bundle_adjustment.ceres.use_gpu = False
        if fix_intrinsics:
            o.mapper.bundle_adjustment.refine_focal_length = False
            o.mapper.bundle_adjustment.refine_extra_params = False
            o.mapper.bundle_adjustment.refine_principal_point = False
        recs = pycolmap.global_mapping(database, image_dir, str(out), o)
    else:
        o = pycolmap.IncrementalPipelineOptions()
        o.image_names = names
        o.num_threads = nt
        o.random_seed = seed
        o.min_model_size = 3
        o.mapper.random_seed = seed
        o.triangulation.random_seed = seed
        if fix_intrinsics:
            o.ba_refine_focal_length = False
            o.ba_refine_extra_params = False
            o.ba_refine_principal_point = False
            o.mapper.abs_pose_refine_focal_length = False
            o.mapper.abs_pose_refine_extra_params = False
        recs = pycolmap.incremental_mapping(database, image_dir, str(out), o)
    joined = None
    if mapper != "global" and join and recs:
        recs, joined = _join(database, image_dir, out, o, recs, len(names))
    models = []
    for idx, rec in sorted(recs.items()):
        d = out / f"model{idx}"
        d.mkdir(exist_ok=True)
        rec.write(str(d))
        models.append({"path": str(d), "registered": rec.num_reg_images(), "points": rec.num_points3D(),
                       "names": sorted(rec.images[i].name for i in rec.reg_image_ids())})  # fmt: skip
    models.sort(key=lambda m: (-m["registered"], -m["points"]))
    return {"models": models, "joined": joined}


# relaxed absolute-pose thresholds for the frames still left out after merging (COLMAP's defaults: 30
# inliers, ratio 0.25, 3 trials): a frame just after a gap sees few of the main model's points. Lower
# (8 inliers) registered frames with wrong poses in the benchmark, so it stops here.
JOIN_RELAXED = {"abs_pose_min_num_inliers": 15, "abs_pose_min_inlier_ratio": 0.1, "max_reg_trials": 10}
MERGE_MIN_INLIERS = 6  # 3D-3D correspondences agreeing on the similarity between two models


def _names(rec) -> set[str]:
    return {rec.images[i].name for i in rec.reg_image_ids()}


def _model_step(rec) -> float:
    """Median distance between neighbouring camera centres (the scale of a model's own units)."""
    from scipy.spatial import cKDTree

    c = np.array([rec.images[i].projection_center() for i in rec.reg_image_ids()])
    return float(np.median(cKDTree(c).query(c, 2)[0][:, 1])) if len(c) > 1 else 1.0


def merge_models(database: str, a, b) -> dict[str, Any] | None:
    """Bring model ``b`` into ``a`` (in place) by a similarity from 3D-3D correspondences, or None.

    pycolmap 4.2 exposes no model merger and the two models share no image (else COLMAP would have
    connected them), so the correspondences come from the verified matches between an image of ``a``
    and one of ``b`` whose keypoints are triangulated in both; LO-RANSAC (pycolmap.estimate_sim3d_robust)
    fits the similarity. ``b``'s images are added with their transformed poses and its points with
    their tracks; the caller re-triangulates and bundle-adjusts the whole."""
    import pycolmap

    src, dst = [], []
    db = pycolmap.Database.open(database)
    try:
        for ib in b.reg_image_ids():
            pb = b.images[ib].points2D
            for ia in a.reg_image_ids():
                if ia == ib or not db.exists_two_view_geometry(ia, ib):
                    continue
                m = np.asarray(db.read_two_view_geometry(ia, ib).inlier_matches).reshape(-1, 2)
                pa = a.images[ia].points2D
                for i, j in m:
                    if pa[i].has_point3D() and pb[j].has_point3D():
                        dst.append(a.points3D[pa[i].point3D_id].xyz)
                        src.append(b.points3D[pb[j].point3D_id].xyz)
    finally:
        db.close()
    if len(src) < MERGE_MIN_INLIERS:
        return None
    ro = pycolmap.RANSACOptions()
    ro.max_error = 0.2 * _model_step(a)  # a fifth of a camera step, in a's units
    est = pycolmap.estimate_sim3d_robust(np.array(src), np.array(dst), ro)
    if not est or est["num_inliers"] < max(MERGE_MIN_INLIERS, 0.5 * len(src)):
        return None
    b.transform(est["tgt_from_src"])
    added = []
    for ib in b.reg_image_ids():
        if a.exists_image(ib) and a.images[ib].has_pose:
            continue
        im = b.images[ib]
        kp = np.array([p.xy for p in im.points2D], float).reshape(-1, 2)
        a.add_image_with_trivial_frame(pycolmap.Image(name=im.name, keypoints=kp, camera_id=im.camera_id,
                                                      image_id=ib), im.cam_from_world())  # fmt: skip
        added.append(im.name)
    for p in b.points3D.values():
        tr = pycolmap.Track()
        for el in p.track.elements:
            if a.exists_image(el.image_id) and not a.images[el.image_id].points2D[el.point2D_idx].has_point3D():
                tr.add_element(el.image_id, el.point2D_idx)
        if tr.length() >= 2:
            a.add_point3D(p.xyz, tr, p.color)
    return {"correspondences": len(src), "inliers": int(est["num_inliers"]), "added": sorted(added)}


def _continue(database: str, image_dir: str, out: Path, o, rec):
    """Re-run the incremental mapper from ``rec`` (re-triangulation, global BA, leftover frames)."""
    import pycolmap

    seed_dir, join_dir = out / "join_input", out / "join"
    for d in (seed_dir, join_dir):
        shutil.rmtree(d, ignore_errors=True)
        d.mkdir()
    rec.write(str(seed_dir))
    res = pycolmap.incremental_mapping(database, image_dir, str(join_dir), o, input_path=str(seed_dir))
    shutil.rmtree(seed_dir, ignore_errors=True)
    shutil.rmtree(join_dir, ignore_errors=True)
    return max(res.values(), key=lambda r: r.num_reg_images()) if res else None


def _join(database: str, image_dir: str, out: Path, o, recs: dict, n_images: int) -> tuple[dict, dict | None]:
    """One model from the largest: the other models merged into it (:func:`merge_models`), then the
    incremental mapper continued from it (``input_path``) to register the frames still left out, first
    with COLMAP's thresholds, then with :data:`JOIN_RELAXED`. Models whose frames are all in the joined
    model are dropped; the others are returned as before."""
    import pycolmap

    order = sorted(recs, key=lambda i: (-recs[i].num_reg_images(), -recs[i].num_points3D()))
    best = recs[order[0]]
    first = _names(best)
    if len(first) >= n_images:
        return recs, None
    info: dict[str, Any] = {"before": len(first), "after": len(first), "added": [], "merged": [], "steps": []}
    err0 = best.compute_mean_reprojection_error()
    o.multiple_models = False
    # the largest model's intrinsics are kept while joining: refined again on a drive along a line they
    # drifted (focal +13 %, camera centres 3.7 % of the drive off in benchmarks/bench_reconstruct.py --ugv-drive)
    o.ba_refine_focal_length = o.ba_refine_extra_params = o.ba_refine_principal_point = False
    o.mapper.abs_pose_refine_focal_length = o.mapper.abs_pose_refine_extra_params = False
    cur = pycolmap.Reconstruction(best)
    for i in order[1:]:
        other = pycolmap.Reconstruction(recs[i])
        m = merge_models(database, cur, other)
        if m is not None:
            info["merged"].append({"model": int(i), **m})
    if info["merged"]:
        new = _continue(database, image_dir, out, o, cur)
        # a wrong similarity shows as a jump of the reprojection error after bundle adjustment
        if new is not None and new.compute_mean_reprojection_error() < max(2 * err0, err0 + 0.5):
            cur = new
            info["steps"].append({"step": "merge + continue", "registered": cur.num_reg_images()})
        else:
            info["merged"], cur = [], pycolmap.Reconstruction(best)
            info["steps"].append({"step": "merge rejected (reprojection error rose)", "registered": len(first)})
    for name, relax in (("continue", {}), ("continue relaxed", JOIN_RELAXED)):
        if cur.num_reg_images() >= n_images:
            break
        for k, v in relax.items():
            setattr(o.mapper, k, v)
        new = _continue(database, image_dir, out, o, cur)
        if new is not None and new.num_reg_images() > cur.num_reg_images():
            cur = new
        info["steps"].append({"step": name, **relax, "registered": cur.num_reg_images()})
    names = _names(cur)
    if len(names) <= len(first):
        return recs, info
    info.update(after=len(names), added=sorted(names - first))
    out_recs = {0: cur}
    for i in order[1:]:
        if len(_names(recs[i]) - names) >= 2:
            out_recs[len(out_recs)] = recs[i]
    return out_recs, info


def step_undistort(model: str, image_dir: str, output: str, max_image_size: int) -> dict[str, Any]:
    import pycolmap

    shutil.rmtree(output, ignore_errors=True)
    uo = pycolmap.UndistortCameraOptions()
    uo.max_image_size = max_image_size
    pycolmap.undistort_images(output, model, image_dir, output_type="COLMAP", undistort_options=uo)
    return {}


def step_patch_match(workspace: str, output_ply: str) -> dict[str, Any]:
    """CUDA patch-match stereo and fusion (only with a CUDA build of pycolmap)."""
    import pycolmap

    pycolmap.patch_match_stereo(workspace)
    rec = pycolmap.stereo_fusion(output_ply, workspace)
    return {"points": len(rec.points) if hasattr(rec, "points") else -1}


STEPS = {
    "extract": step_extract,
    "pose_priors": step_pose_priors,
    "match": step_match,
    "map": step_map,
    "undistort": step_undistort,
    "patch_match": step_patch_match,
}


def main(argv: list[str]) -> int:
    """Run one step from its JSON arguments and write its JSON result (used by the worker module)."""
    step, args, result = argv
    res = STEPS[step](**json.loads(Path(args).read_text()))
    Path(result).write_text(json.dumps(res or {}))
    return 0
