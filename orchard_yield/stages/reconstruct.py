"""The `reconstruct` stage: a folder of photos → ``WS/reconstruct/`` (sparse model, coloured cloud, report)."""

from __future__ import annotations

import json
import shutil
import time
from pathlib import Path
from typing import Any

import numpy as np

from orchard_yield.config import ReconstructOptions
from orchard_yield.errors import InputError, ProcessingError
from orchard_yield.photogrammetry import sfm
from orchard_yield.photogrammetry.images import GPS_SIDECAR, PhotoSet, scan_photos
from orchard_yield.runtime.files import atomic_write_json, hash_json
from orchard_yield.runtime.workspace import Plan, StageRun, Workspace, run_stage

STAGE = "reconstruct"
CODE_VERSION = "3"  # 2: CRS in report.json, cloud.ply and cloud.laz; GPS trust; video input. 3: models joined
Options = ReconstructOptions
SOURCE = "images"  # what the stage takes from outside the workspace
ONLY_WITH_SOURCE = True

# options that do not change the result, so they stay out of the stage key
_RUNTIME = {"threads", "step_timeout_s"}


def parse_camera_params(text: str | None) -> list[float] | None:
    """``"fx,fy,cx,cy"`` (comma or space separated) → floats."""
    if text is None or not text.strip():
        return None
    try:
        return [float(x) for x in text.replace(",", " ").split()]
    except ValueError:
        raise InputError(f"--camera-params {text!r} is not a list of numbers", "e.g. --camera-params 1000,1000,320,240") from None


def choose_matcher(opts: ReconstructOptions, photos: PhotoSet, video: bool = False) -> tuple[str, str]:
    """(method, why): sequential for UGV sequences and videos, spatial with GPS, exhaustive for small sets."""
    if opts.matcher != "auto":
        return opts.matcher, "chosen with --matcher"
    if video:
        return "sequential", "video frames"
    n = len(photos.photos)
    gps = opts.use_gps and photos.with_gps >= max(3, int(0.8 * n))
    if opts.sensor == "ugv":
        return "sequential", "UGV sequence"
    if n <= opts.exhaustive_max_images:
        return "exhaustive", f"{n} images (≤ {opts.exhaustive_max_images})"
    if gps:
        return "spatial", f"{n} images with GPS"
    return "sequential", f"{n} images without GPS (> {opts.exhaustive_max_images}; no vocabulary tree offline)"


def _feature_key(opts: ReconstructOptions) -> str:
    return hash_json({"model": opts.camera_model, "params": opts.camera_params, "size": opts.max_image_size,
                      "features": opts.max_num_features})[:12]  # fmt: skip


def _extract(run: StageRun, photos: PhotoSet, opts: ReconstructOptions, db: Path, log: Path) -> dict[str, Any]:
    from orchard_yield.runtime.progress import info

    state = db.parent / "images.json"
    hashes = {p.name: p.hash for p in photos.photos}
    sync = sfm.sync_database(db, hashes, state)
    if sync["dropped"]:
        info(f"reconstruct: {len(sync['dropped'])} image(s) changed or removed since the last run; re-extracting")
    have = sfm.db_images(db)
    groups: dict[tuple[int, int], list[str]] = {}
    for p in photos.photos:
        groups.setdefault((p.width, p.height), []).append(p.name)
    todo = set(sync["todo"])
    extracted = 0
    for size, names in sorted(groups.items()):
        need = [n for n in names if n in todo]
        if not need:
            continue
        cams = {have[n][1] for n in names if n in have}
        info(f"reconstruct: extracting SIFT features of {len(need)} image(s) ({size[0]}×{size[1]})")
        sfm.run_step("extract", log, opts.step_timeout_s, database=str(db), image_dir=str(photos.folder),
                     names=need, camera_model=opts.camera_model, camera_params=opts.camera_params,
                     existing_camera_id=min(cams) if cams else -1, max_image_size=opts.max_image_size,
                     max_num_features=opts.max_num_features, threads=opts.threads)  # fmt: skip
        extracted += len(need)
        have = sfm.db_images(db)
    sfm.record_hashes(state, db, hashes)
    missing = [n for n in hashes if n not in have]
    if missing:
        raise ProcessingError(f"pycolmap extracted no features from {len(missing)} image(s): {', '.join(missing[:5])}",
                              f"see {log}")  # fmt: skip
    run.log("unit", unit="extract", extracted=extracted, reused=len(sync["keep"]))
    return {"extracted": extracted, "reused": len(sync["keep"]), "re_extracted": sync["dropped"]}


def _left_out_unregistered(photos: PhotoSet, registered: set[str], models: list[dict],
                           db: Path | None = None) -> list[dict[str, str]]:  # fmt: skip
    other = {n: i for i, m in enumerate(models[1:], 1) for n in m["names"] if n not in registered}
    unreg = [n for n in photos.names if n not in registered]
    link = sfm.links(db, unreg, registered) if db is not None and unreg else {}
    out = []
    for n in unreg:
        partner, k = link.get(n, (None, 0))
        why = (f"its best link to the main model is {k} verified matches with {partner}" if partner
               else "no verified matches with any registered image")  # fmt: skip
        if n in other:
            out.append({"name": n, "reason": f"registered only in a separate model #{other[n]}; {why}"})
        else:
            out.append({"name": n, "reason": f"not registered: {why}"})
    return out


def _dji(photos: PhotoSet) -> tuple[set[str], dict[str, Any]]:
    """(names of nadir views, summary) from the DJI XMP of the photos (gimbal pitch, relative altitude)."""
    from orchard_yield.photogrammetry.images import NADIR_PITCH

    pitched = [p for p in photos.photos if p.gimbal_pitch is not None]
    alts = [p.relative_altitude for p in photos.photos if p.relative_altitude is not None]
    if not pitched and not alts:
        return set(), {}
    nadir = {p.name for p in pitched if p.gimbal_pitch <= NADIR_PITCH}
    return nadir, {"with_gimbal_pitch": len(pitched), "nadir": len(nadir), "oblique": len(pitched) - len(nadir),
                   "nadir_pitch_deg": NADIR_PITCH,
                   "relative_altitude_median_m": float(np.median(alts)) if len(alts) >= 3 else None}  # fmt: skip


def _stats(rec) -> dict[str, Any]:
    return {"registered_images": rec.num_reg_images(), "points": rec.num_points3D(),
            "mean_reprojection_error_px": float(rec.compute_mean_reprojection_error()),
            "mean_track_length": float(rec.compute_mean_track_length()),
            "mean_observations_per_image": float(rec.compute_mean_observations_per_reg_image())}  # fmt: skip


def sparse_cloud(rec, offset: np.ndarray):
    """The sparse points as a coloured PointCloud (absolute = local + offset)."""
    from orchard_yield.cloud import PointCloud

    pts = list(rec.points3D.values())
    xyz = np.array([p.xyz for p in pts], float).reshape(-1, 3)
    rgb = np.array([p.color for p in pts], np.uint8).reshape(-1, 3)
    return PointCloud.from_absolute(xyz + offset, rgb)


def _write_model(rec, dst: Path) -> None:
    tmp = dst.with_name(dst.name + ".tmp")
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    rec.write(str(tmp))
    shutil.rmtree(dst, ignore_errors=True)
    tmp.rename(dst)


def _check_params(opts: ReconstructOptions, photos: PhotoSet) -> None:
    """Catch intrinsics that cannot belong to these photos (mapping would just fail to connect)."""
    p = opts.camera_params
    fixed_pp = opts.camera_model in ("SIMPLE_PINHOLE", "SIMPLE_RADIAL", "RADIAL", "SIMPLE_RADIAL_FISHEYE",
                                     "RADIAL_FISHEYE")  # fmt: skip
    cx, cy = (p[1], p[2]) if fixed_pp else (p[2], p[3])
    for w, h in sorted({(ph.width, ph.height) for ph in photos.photos}):
        if not (0 < cx < w and 0 < cy < h) or not (0.1 * max(w, h) < p[0] < 20 * max(w, h)):
            raise InputError(f"--camera-params {p} do not fit {w}×{h} px photos (focal {p[0]}, centre {cx}, {cy})",
                             "give the calibration in the photos' own pixels, e.g. fx,fy,cx,cy")  # fmt: skip


def run_reconstruct(
    images_dir: str | Path, workspace: str | Path, options: ReconstructOptions | None = None,
    force: bool = False, dry_run: bool = False,
) -> Plan:  # fmt: skip
    """Photos in ``images_dir`` → ``WS/reconstruct/``: ``sparse/``, ``cloud.ply``, ``cloud.laz``, ``report.json``."""
    from orchard_yield.photogrammetry.video import frames_done, is_video
    from orchard_yield.runtime.progress import warn

    opts = options or ReconstructOptions.from_config()
    ws = Workspace(workspace)
    t0 = time.perf_counter()
    video: Path | None = Path(images_dir) if is_video(Path(images_dir)) else None
    video_info: dict[str, Any] | None = None
    if video is not None:  # frames once per (video, fps, sharpness) in WS/reconstruct/frames/, then as photos
        vhash, frames_root = ws.file_hash(video), ws.root / STAGE / "frames"
        if dry_run and not frames_done(frames_root, vhash, opts.video_fps, opts.video_min_sharpness, opts.video_motion):
            return run_stage(ws, STAGE, {"video": video}, opts.model_dump(exclude=_RUNTIME), lambda run: {}, CODE_VERSION,
                             force=force, dry_run=True)  # fmt: skip
        images_dir, video_info = _frames(video, frames_root, vhash, opts)
    photos = scan_photos(images_dir, opts.min_images, hasher=ws.file_hash)
    t_scan = time.perf_counter() - t0
    for r in photos.left_out:
        warn(f"left out {r['name']}: {r['reason']}")
    if opts.camera_params is not None:
        _check_params(opts, photos)
    if opts.sensor == "ugv" and opts.camera_params is None:
        warn("UGV without --camera-params: the focal length is estimated and can converge far off with a "
             "perfect-looking error; pass calibrated intrinsics (they are then kept fixed)")  # fmt: skip

    def body(run: StageRun) -> dict[str, Path]:
        run.timings["scan"] = t_scan
        db_dir = run.dir / "db" / _feature_key(opts)
        db_dir.mkdir(parents=True, exist_ok=True)
        db, log = db_dir / "database.db", run.dir / "pycolmap.log"
        report: dict[str, Any] = {"images": len(photos.photos) + len(photos.left_out), "usable": len(photos.photos),
                                  "left_out": list(photos.left_out), "warnings": []}  # fmt: skip
        if video_info is not None:
            report["video"] = {k: v for k, v in video_info.items() if k != "frames"}
            report["left_out"] += [{"name": r["name"], "reason": r["reason"]} for r in video_info["dropped"]]
        with run.timed("extract"):
            report["extraction"] = _extract(run, photos, opts, db, log)
        gps_ok = opts.use_gps and photos.with_gps >= 3
        method = _match(run, photos, opts, db, log, video is not None, gps_ok, report)
        fix = opts.refine_intrinsics is False or (opts.refine_intrinsics is None and opts.camera_params is not None)
        with run.timed("map"):
            res = _map(photos, opts, db_dir, db, log, method, fix, report)
        rec, registered = _main_model(res, photos, opts, db, report)
        with run.timed("georef"):
            gr, offset = _georeference(rec, photos, opts, gps_ok, report)
        report["georef"] = gr
        _warn_cameras_on_a_line(rec, fix, report)
        report["sparse"] = _stats(rec)
        report["cameras"] = [{"id": int(cid), "model": c.model.name, "width": c.width, "height": c.height,
                              "params": [float(x) for x in c.params]} for cid, c in rec.cameras.items()]  # fmt: skip
        report["intrinsics_fixed"] = bool(fix)
        sparse_dir = run.dir / "sparse"
        _write_model(rec, sparse_dir)
        cloud = _cloud(run, rec, photos, sparse_dir, opts, log, offset, report)
        scale = _write_clouds(run, cloud, gr, report)
        report["cloud_points"] = len(cloud)
        report["offset"] = offset.tolist()
        report["timings_s"] = {k: round(v, 3) for k, v in run.timings.items()}
        atomic_write_json(run.dir / "report.json", report)
        _summarise(run, photos, registered, rec, cloud, gr, scale, method, opts, offset, report)
        outs = {"cloud_ply": run.dir / "cloud.ply", "cloud_laz": run.dir / "cloud.laz", "report": run.dir / "report.json"}
        for f in sorted(sparse_dir.iterdir()):
            outs[f"sparse:{f.stem}"] = f
        return outs

    inputs: dict[str, Any] = {"images": [p.path for p in photos.photos]} if video is None else {"video": video}
    if video is None and (photos.folder / GPS_SIDECAR).is_file():  # GPS (and its stated error) from the sidecar: a changed one reruns
        inputs["gps"] = photos.folder / GPS_SIDECAR
    return run_stage(ws, STAGE, inputs, opts.model_dump(exclude=_RUNTIME), body,
                     CODE_VERSION, force=force, dry_run=dry_run)  # fmt: skip


def _frames(video: Path, frames_root: Path, vhash: str, opts: ReconstructOptions) -> tuple[Path, dict[str, Any]]:
    """A video's frames (by fps or by motion, blurred ones dropped) as a folder of photos."""
    from orchard_yield.photogrammetry.video import extract_frames
    from orchard_yield.runtime.progress import info, warn

    how = (f"by motion (every {opts.video_motion:g} × the image size)" if opts.video_fps == "motion"
           else f"at {opts.video_fps:g} fps")  # fmt: skip
    info(f"reconstruct: frames of {video.name} {how}")
    images_dir, video_info = extract_frames(video, frames_root, opts.video_fps, opts.video_min_sharpness, vhash,
                                            opts.video_motion)  # fmt: skip
    for r in video_info["dropped"]:
        warn(f"left out {r['name']} (t = {r['time_s']} s): {r['reason']}")
    return images_dir, video_info


def _match(run: StageRun, photos: PhotoSet, opts: ReconstructOptions, db: Path, log: Path, video: bool, gps_ok: bool,
           report: dict[str, Any]) -> str:  # fmt: skip
    """GPS pose priors, then feature matching (the matcher chosen for the photos); returns the matcher."""
    from orchard_yield.runtime.progress import info

    method, why = choose_matcher(opts, photos, video)
    if method == "spatial" or gps_ok:
        priors = {p.name: list(p.gps) for p in photos.photos if p.gps is not None}
        sfm.run_step("pose_priors", log, opts.step_timeout_s, database=str(db), priors=priors)
    with run.timed("match"):
        before = sfm.db_stats(db)
        info(f"reconstruct: matching ({method}: {why})")
        sfm.run_step("match", log, opts.step_timeout_s, database=str(db), method=method,
                     overlap=opts.sequential_overlap, threads=opts.threads, max_ratio=opts.max_ratio)  # fmt: skip
        after = sfm.db_stats(db)
    report["matching"] = {"method": method, "why": why, **after,
                          "pairs_reused": before["matched_pairs"], "pairs_new": after["matched_pairs"] - before["matched_pairs"]}  # fmt: skip
    run.log("unit", unit="match", **report["matching"])
    if after["verified_pairs"] == 0:
        raise ProcessingError(f"none of the {len(photos.photos)} images could be matched to another",
                              "the photos must overlap (60-80 % between neighbours)")  # fmt: skip
    return method


def _map(photos: PhotoSet, opts: ReconstructOptions, db_dir: Path, db: Path, log: Path, method: str, fix: bool,
         report: dict[str, Any]) -> dict[str, Any]:  # fmt: skip
    """The mapper's models (largest first), reused when these images were mapped with these options."""
    from orchard_yield.runtime.progress import info

    # kept beside the database (not in .work) so that changing only dense/georef options reuses it
    map_key = hash_json({"images": {p.name: p.hash for p in photos.photos}, "mapper": opts.mapper,
                         "fix": fix, "seed": opts.seed, "matcher": method, "ratio": opts.max_ratio,
                         "overlap": opts.sequential_overlap,
                         "join": ["merge3", sfm.JOIN_RELAXED] if opts.join_models else False})[:12]  # fmt: skip
    mdir = db_dir / "models" / map_key
    done = mdir / "mapped.json"
    if done.exists() and all(Path(m["path"]).exists() for m in json.loads(done.read_text())["models"]):
        info("reconstruct: mapping of these images already done; reusing it")
        report["mapping_reused"] = True
        return json.loads(done.read_text())
    info(f"reconstruct: {opts.mapper} mapping of {len(photos.photos)} images")
    res = sfm.run_step("map", log, opts.step_timeout_s, database=str(db), image_dir=str(photos.folder),
                       output=str(mdir / "out"), mapper=opts.mapper, names=photos.names,
                       fix_intrinsics=fix, threads=opts.threads, seed=opts.seed, join=opts.join_models)  # fmt: skip
    atomic_write_json(done, res)
    for old in (db_dir / "models").iterdir():  # keep the latest few mappings only
        if old != mdir and old.stat().st_mtime < mdir.stat().st_mtime - 3600:
            shutil.rmtree(old, ignore_errors=True)
    return res


def _main_model(res: dict[str, Any], photos: PhotoSet, opts: ReconstructOptions, db: Path, report: dict[str, Any]):
    """(the largest model, its image names); frames left out are reported with why, too few is an error."""
    import pycolmap

    from orchard_yield.runtime.progress import info, warn

    models = res["models"]
    if not models or models[0]["registered"] == 0:
        raise ProcessingError(f"mapping found no reconstruction: the {len(photos.photos)} images do not connect "
                              f"({report['matching']['verified_pairs']} verified pairs)", "the photos must overlap more")  # fmt: skip
    rec = pycolmap.Reconstruction(models[0]["path"])
    registered = {rec.images[i].name for i in rec.reg_image_ids()}
    unreg = _left_out_unregistered(photos, registered, models, db)
    frac = len(registered) / len(photos.photos)
    if frac < opts.min_registered_fraction or len(registered) < 3:
        names = ", ".join(r["name"] for r in unreg[:8])
        raise ProcessingError(f"only {len(registered)} of {len(photos.photos)} images connect into one model "
                              f"(not registered: {names}{' …' if len(unreg) > 8 else ''})",
                              "take photos closer together (more overlap), or lower min_registered_fraction")  # fmt: skip
    for r in unreg:
        warn(f"left out {r['name']}: {r['reason']}")
    report["left_out"] += unreg
    report["other_models"] = [{"registered": m["registered"], "names": m["names"]} for m in models[1:]]
    if res.get("joined"):
        j = res["joined"]
        report["joined"] = j
        if j["added"]:
            how = "merged with the other models" if j["merged"] else "registered"
            info(f"reconstruct: {len(j['added'])} frame(s) left out of the largest model ({j['before']} images) "
                 f"{how} into it: {', '.join(j['added'][:6])}"
                 f"{' …' if len(j['added']) > 6 else ''}")  # fmt: skip
    return rec, registered


def _georeference(rec, photos: PhotoSet, opts: ReconstructOptions, gps_ok: bool, report: dict[str, Any]):
    """(georef record, offset): GPS when it fixes the scale, else levelled on the ground and scaled by
    --scale-from; a model without a known scale says it is NOT metric."""
    from orchard_yield.photogrammetry import georef
    from orchard_yield.runtime.progress import warn

    offset = np.zeros(3)
    scale_spec = georef.parse_scale_from(opts.scale_from)
    nadir, dji = _dji(photos)
    if dji:
        report["dji"] = dji
    gr = None
    if gps_ok:
        gr = georef.align_to_gps(rec, photos.photos, opts.crs, opts.gps_max_error, opts.seed, opts.sensor,
                                 opts.gps_max_scale_error, nadir)  # fmt: skip
        if gr["metric"]:
            offset = np.asarray(gr["origin"]["offset"], float)
            if opts.scale_from:
                report["warnings"].append("--scale-from ignored: the images carry GPS")
        else:  # GPS too coarse for this camera path: levelled (and scaled) as without GPS, no CRS
            report["gps"] = gr
            why = gr["trust"]["reason"]
            gr = georef.level_with_ground(rec, opts.seed, opts.sensor, nadir)
            gr["gps_not_used"] = why
            if scale_spec:
                gr.update(georef.apply_scale(rec, scale_spec))
                gr["warning"] = f"{why}; scaled by --scale-from instead (local coordinates, no CRS)"
            else:
                gr["warning"] = (f"{why}: the model is NOT metric — sizes and kilograms are wrong; give "
                                 "--scale-from height:H (camera height, m) or distance:A.jpg,B.jpg,D (m)")  # fmt: skip
    if gr is None:
        gr = georef.level_with_ground(rec, opts.seed, opts.sensor, nadir)
        if scale_spec:
            gr.update(georef.apply_scale(rec, scale_spec))
        else:
            gr["warning"] = ("no GPS and no --scale-from: the model is NOT metric; sizes and kilograms "
                             "are wrong until it is scaled")  # fmt: skip
    if not scale_spec and not gr.get("metric") and dji.get("relative_altitude_median_m"):
        h = dji["relative_altitude_median_m"]
        gr["warning"] = (f"{gr.get('warning') or 'the model is NOT metric'} (the DJI relative altitude "
                         f"suggests --scale-from height:{h:.1f}, if the drone took off at the block's "
                         "ground level)")  # fmt: skip
    if gr.get("warning"):
        warn(gr["warning"])
        report["warnings"].append(gr["warning"])
    return gr, offset


def _warn_cameras_on_a_line(rec, fix: bool, report: dict[str, Any]) -> None:
    from orchard_yield.runtime.progress import warn

    cams = np.array([rec.images[i].projection_center() for i in rec.reg_image_ids()])
    sv = np.linalg.svd(cams - cams.mean(axis=0), compute_uv=False)
    if not fix and sv[1] < 0.05 * sv[0]:
        w = ("the registered cameras lie on one line: focal length and depth are ambiguous and the refined "
             "focal can be far off with a perfect-looking error; give calibrated --camera-params")  # fmt: skip
        warn(w)
        report["warnings"].append(w)


def _cloud(run: StageRun, rec, photos: PhotoSet, sparse_dir: Path, opts: ReconstructOptions, log: Path,
           offset: np.ndarray, report: dict[str, Any]):  # fmt: skip
    """The dense cloud (when asked for and it succeeds), else the sparse points."""
    cloud = None
    if opts.dense:
        from orchard_yield.photogrammetry.dense import densify

        with run.timed("dense"):
            cloud, dinfo = densify(run, rec, photos.folder, sparse_dir, opts, log, offset)
        report["dense"] = dinfo
        run.timings.update({f"dense_{k}": v for k, v in dinfo.get("timings", {}).items()})
    return sparse_cloud(rec, offset) if cloud is None else cloud


def _write_clouds(run: StageRun, cloud, gr: dict[str, Any], report: dict[str, Any]) -> dict[str, Any]:
    """cloud.ply and cloud.laz with the CRS and the scale record; returns the scale record."""
    from orchard_yield.io import write_cloud
    from orchard_yield.photogrammetry import georef

    crs = georef.crs_of(gr)
    report["crs"] = crs
    scale = {"metric": bool(gr.get("metric")), "method": gr.get("method"), "note": gr.get("warning")
             if not gr.get("metric") else None, "source": "reconstruct"}  # fmt: skip
    report["metric"] = scale["metric"]
    with run.timed("write"):
        write_cloud(run.dir / "cloud.ply", cloud, crs=crs, scale=scale)
        write_cloud(run.dir / "cloud.laz", cloud, crs=crs, scale=scale)
    return scale


def _summarise(run: StageRun, photos: PhotoSet, registered, rec, cloud, gr, scale, method: str,
               opts: ReconstructOptions, offset: np.ndarray, report: dict[str, Any]) -> None:  # fmt: skip
    from orchard_yield.runtime.progress import info

    run.counts.update(images=len(photos.photos), registered=len(registered), sparse_points=rec.num_points3D(),
                      cloud_points=len(cloud), left_out=len(report["left_out"]))  # fmt: skip
    run.extra.update(georef=gr.get("method"), metric=scale["metric"], matcher=method, mapper=opts.mapper,
                     offset=offset.tolist(), extraction=report["extraction"], matching=report["matching"],
                     mapping_reused=bool(report.get("mapping_reused")),
                     left_out=[r["name"] for r in report["left_out"]])  # fmt: skip
    info(f"reconstruct: {len(registered)}/{len(photos.photos)} images registered, {rec.num_points3D():,} sparse "
         f"points, cloud {len(cloud):,} points, reprojection error {report['sparse']['mean_reprojection_error_px']:.2f} px")  # fmt: skip


def run(ws: Workspace, options: ReconstructOptions, *, source: Path | None = None, force: bool = False,
        dry_run: bool = False, executor: Any = None) -> Plan:  # fmt: skip
    """The stage contract (orchard_yield.stages): ``source`` is the folder of photos or the video."""
    if source is None:
        raise InputError("reconstruct needs a folder of photos or a video", "pass IMAGES")
    return run_reconstruct(source, ws.root, options, force=force, dry_run=dry_run)
