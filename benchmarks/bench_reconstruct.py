"""Benchmark `reconstruct`: time per step for N rendered UAV views, incremental vs global mapper,
the wrapper's overhead against calling pycolmap directly, and the CPU densifier against the sparse cloud.

    .venv/bin/python benchmarks/bench_reconstruct.py --sizes 20 40 --width 400 --threads 2
    .venv/bin/python benchmarks/bench_reconstruct.py --sizes 0 --ugv-drive 40 --gap 30 1.2   # one model (#17)
    .venv/bin/python benchmarks/bench_reconstruct.py --sizes 0 --video 300 --spacing 0.1      # a drive video

Views come from reconstruct_scene (ray-cast textured scene, exact cameras), so
accuracy is the camera-centre error after a similarity fit, relative to the 16 m scene extent."""

from __future__ import annotations

import argparse
import json
import shutil
import tempfile
import time
from pathlib import Path

import numpy as np


def _centre_error(rec, truth: dict) -> tuple[float, float]:
    from reconstruct_scene import umeyama

    est = {rec.images[i].name: np.asarray(rec.images[i].projection_center()) for i in rec.reg_image_ids()}
    names = [n for n in truth["centres"] if n in est]
    if len(names) < 3:
        return len(names) / len(truth["centres"]), float("nan")
    src, dst = np.array([est[n] for n in names]), np.array([truth["centres"][n] for n in names])
    s, R, t = umeyama(src, dst)
    err = np.linalg.norm(s * src @ R.T + t - dst, axis=1)
    return len(names) / len(truth["centres"]), float(err.max() / truth["extent"])


def direct(images: Path, work: Path, threads: int, max_features: int, truth: dict) -> dict:
    """Plain pycolmap calls in this process, no wrapper."""
    import pycolmap

    db = work / "direct.db"
    out: dict = {}
    t = time.perf_counter()
    eo = pycolmap.FeatureExtractionOptions()
    eo.num_threads = threads
    eo.sift.max_num_features = max_features
    pycolmap.extract_features(db, images, camera_mode=pycolmap.CameraMode.SINGLE, extraction_options=eo,
                              device=pycolmap.Device.cpu)  # fmt: skip
    out["extract"] = time.perf_counter() - t
    t = time.perf_counter()
    mo = pycolmap.FeatureMatchingOptions()
    mo.num_threads = threads
    pycolmap.match_exhaustive(db, matching_options=mo, device=pycolmap.Device.cpu)
    out["match"] = time.perf_counter() - t
    for mapper in ("incremental", "global"):
        d = work / f"direct_{mapper}"
        d.mkdir()
        t = time.perf_counter()
        if mapper == "incremental":
            o = pycolmap.IncrementalPipelineOptions()
            o.num_threads = threads
            recs = pycolmap.incremental_mapping(db, images, d, o)
        else:
            o = pycolmap.GlobalPipelineOptions()
            o.num_threads = threads
            recs = pycolmap.global_mapping(db, images, d, o)
        out[f"map_{mapper}"] = time.perf_counter() - t
        best = max(recs.values(), key=lambda r: r.num_reg_images()) if recs else None
        out[f"acc_{mapper}"] = _centre_error(best, truth) if best else (0.0, float("nan"))
        out[f"err_px_{mapper}"] = float(best.compute_mean_reprojection_error()) if best else float("nan")
    return out


def wrapped(images: Path, ws: Path, threads: int, max_features: int, dense: bool, dense_size: int) -> tuple[dict, float]:
    from orchard_yield.config import ReconstructOptions
    from orchard_yield.stages.reconstruct import run_reconstruct

    opts = ReconstructOptions.from_config(threads=threads, max_num_features=max_features, dense=dense,
                                          dense_max_image_size=dense_size)  # fmt: skip
    t = time.perf_counter()
    run_reconstruct(images, ws, opts)
    total = time.perf_counter() - t
    return json.loads((ws / "reconstruct" / "report.json").read_text()), total


def orchard(root: Path, kind: str, n: int, width: int, trees: int, threads: int, max_features: int,
            dense_size: int, seed: int = 0) -> dict:
    """Dense vs sparse on a rendered orchard (orchard_yield.synth): points, error to the mesh, apples covered."""
    import open3d as o3d
    import pycolmap
    from reconstruct_scene import umeyama

    from orchard_yield.config import ReconstructOptions
    from orchard_yield.io import read_cloud
    from orchard_yield.stages.reconstruct import run_reconstruct
    from orchard_yield.synth.images import render_views as synth_views
    from orchard_yield.synth.scene import build_scene

    scene = build_scene(seed, n_trees=trees)
    out = root / f"orchard_{kind}"
    t = time.perf_counter()
    K, views = synth_views(scene, kind, n, width, width * 3 // 4, seed=seed, out=out)
    t_render = time.perf_counter() - t
    params = [K.fx, K.fy, K.cx, K.cy]
    opts = ReconstructOptions.from_config(threads=threads, max_num_features=max_features, sensor=kind,
                                          dense_max_image_size=dense_size,
                                          camera_params=params,
                                          min_registered_fraction=0.2)  # fmt: skip
    t = time.perf_counter()
    run_reconstruct(out, root / f"ws_{kind}", opts)
    total = time.perf_counter() - t
    st = root / f"ws_{kind}" / "reconstruct"
    rep = json.loads((st / "report.json").read_text())
    rec = pycolmap.Reconstruction(str(st / "sparse"))
    truth = {v.name + ".jpg": v.center for v in views}
    est = {rec.images[i].name: np.asarray(rec.images[i].projection_center()) for i in rec.reg_image_ids()}
    names = [k for k in truth if k in est]
    geo = rep["georef"]
    if geo["method"] == "gps":  # use our own georeferencing: ENU origin → the synth frame (its flat-earth GPS)
        from orchard_yield.synth.images import GPS_ORIGIN

        lat0, lon0, alt0 = GPS_ORIGIN
        o = geo["origin"]
        r_e = 6378137.0
        org = np.array([np.radians(o["lon"] - lon0) * r_e * np.cos(np.radians(lat0)),
                        np.radians(o["lat"] - lat0) * r_e, o["alt"] - alt0])  # fmt: skip
        s, R, tr = 1.0, np.eye(3), org
    else:
        s, R, tr = umeyama(np.array([est[k] for k in names]), np.array([truth[k] for k in names]))
    cam_err = [np.linalg.norm(s * R @ est[k] + tr - truth[k]) for k in names]
    rc = o3d.t.geometry.RaycastingScene()
    rc.add_triangles(scene.vertices.astype(np.float32), scene.triangles.astype(np.uint32))
    res = {"kind": kind, "images": n, "registered": len(names), "render_s": t_render, "total_s": total,
           "georef": geo["method"], "camera_err_max_m": float(max(cam_err)), "timings": rep["timings_s"]}  # fmt: skip
    apples = np.asarray(scene.apples)  # (instance, tree, cx, cy, cz, radius)
    xyz_sparse = np.array([p.xyz for p in rec.points3D.values()])
    dense = read_cloud(st / "cloud.ply").absolute - np.asarray(rep["offset"])
    for label, xyz in (("sparse", xyz_sparse), ("dense", dense)):
        p = s * xyz @ R.T + tr
        d = rc.compute_distance(o3d.core.Tensor(p.astype(np.float32))).numpy()
        from scipy.spatial import cKDTree

        tree = cKDTree(p)
        covered = sum(len(tree.query_ball_point(a[2:5], a[5] + 0.01)) >= 3 for a in apples)
        res[label] = {"points": len(p), "median_err_m": float(np.median(d)), "apples_covered": int(covered),
                      "apples": len(apples)}  # fmt: skip
    return res


def ugv_drive(root: Path, n: int, width: int, gap: tuple[int, float] | None, threads: int, max_features: int,
              spacing: float = 0.6) -> list[dict]:
    """A UGV drive (testscene, no GPS) with and without joining the models, calibrated and not."""
    from reconstruct_scene import evaluate, render_views

    from orchard_yield.config import ReconstructOptions
    from orchard_yield.stages.reconstruct import run_reconstruct

    base = root / f"ugv{n}"
    shutil.rmtree(base, ignore_errors=True)
    truth = render_views(base, "ugv", n, width, width * 3 // 4, seed=0, spacing=spacing, gap=gap)
    c = np.array(list(truth["centres"].values()))
    drive = float(np.linalg.norm(c.max(axis=0) - c.min(axis=0)))
    f, _, cx, cy = truth["camera"]
    rows = []
    for calib in (True, False):
        for join in (False, True):
            ws = base / f"ws_{int(calib)}{int(join)}"
            opts = ReconstructOptions.from_config(threads=threads, max_num_features=max_features, dense=False,
                                                  max_image_size=width, sensor="ugv", join_models=join,
                                                  min_registered_fraction=0.1,
                                                  camera_params=[f, f, cx, cy] if calib else None)  # fmt: skip
            t = time.perf_counter()
            run_reconstruct(base / "images" / "ugv", ws, opts)
            total = time.perf_counter() - t
            rep = json.loads((ws / "reconstruct" / "report.json").read_text())
            ev = evaluate(ws / "reconstruct", base / "truth" / "ugv")
            rows.append({"calibrated": calib, "join": join, "registered": rep["sparse"]["registered_images"],
                         "other": [m["registered"] for m in rep["other_models"]], "total_s": total,
                         "map_s": rep["timings_s"]["map"], "drive_m": drive,
                         "err_rel_drive": ev["centre_error_max_rel"] * truth["extent"] / drive,
                         "reproj_px": rep["sparse"]["mean_reprojection_error_px"]})  # fmt: skip
    return rows


def video_drive(root: Path, n: int, width: int, spacing: float, threads: int, max_features: int,
                modes: list[str], src_fps: float = 10.0, reuse: bool = False, calibs: tuple = (True, False)) -> list[dict]:
    """A UGV drive video (testscene, a view every ``spacing`` m, one frame each, Motion-JPEG) through
    `reconstruct VIDEO`, at every frame (``--fps`` = the video's) and by motion."""
    import resource

    import cv2
    from reconstruct_scene import render_views, umeyama

    from orchard_yield.config import ReconstructOptions
    from orchard_yield.stages.reconstruct import run_reconstruct

    base = root / f"video{n}"
    video = base / "drive.avi"
    t = time.perf_counter()
    if reuse and video.exists():  # the same render (same arguments and --out): only the workspaces are redone
        truth = json.loads((base / "truth" / "ugv" / "centres.json").read_text())
        for ws in base.glob("ws_*"):
            shutil.rmtree(ws)
    else:
        shutil.rmtree(base, ignore_errors=True)
        truth = render_views(base, "ugv", n, width, width * 3 // 4, seed=0, spacing=spacing)
        w = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"MJPG"), src_fps, (width, width * 3 // 4))
        for v in sorted((base / "images" / "ugv").glob("*.jpg")):
            w.write(cv2.imread(str(v)))
        w.release()
    views = sorted((base / "images" / "ugv").glob("*.jpg"))
    t_render = time.perf_counter() - t
    c = np.array([truth["centres"][v.name] for v in views])
    drive = float(np.linalg.norm(c.max(axis=0) - c.min(axis=0)))
    f, _, cx, cy = truth["camera"]
    rows = []
    for mode in modes:
        for calib in calibs:
            ws = base / f"ws_{mode}_{int(calib)}"
            opts = ReconstructOptions.from_config(threads=threads, max_num_features=max_features, dense=False,
                                                  sensor="ugv", video_fps="motion" if mode == "motion" else src_fps,
                                                  min_registered_fraction=0.1,
                                                  camera_params=[f, f, cx, cy] if calib else None)  # fmt: skip
            t = time.perf_counter()
            ru0 = [resource.getrusage(w) for w in (resource.RUSAGE_SELF, resource.RUSAGE_CHILDREN)]
            run_reconstruct(video, ws, opts)
            total = time.perf_counter() - t
            # CPU seconds of this process and the pycolmap children: on a shared machine the wall time is
            # inflated, CPU / threads is what 2 free cores would take (at best)
            ru1 = [resource.getrusage(w) for w in (resource.RUSAGE_SELF, resource.RUSAGE_CHILDREN)]
            cpu = sum(b.ru_utime + b.ru_stime - a.ru_utime - a.ru_stime for a, b in zip(ru0, ru1))
            rep = json.loads((ws / "reconstruct" / "report.json").read_text())
            import pycolmap

            rec = pycolmap.Reconstruction(str(ws / "reconstruct" / "sparse"))
            est = {rec.images[i].name: np.asarray(rec.images[i].projection_center()) for i in rec.reg_image_ids()}
            src = np.array(list(est.values()))
            dst = np.array([c[int(k[6:12])] for k in est])  # frame_000123.jpg is view 123
            s, R, tr = umeyama(src, dst)
            err = float(np.linalg.norm(s * src @ R.T + tr - dst, axis=1).max())
            rows.append({"mode": mode, "calibrated": calib, "frames": rep["usable"],
                         "registered": rep["sparse"]["registered_images"],
                         "other": [m["registered"] for m in rep["other_models"]],
                         "joined": bool(rep.get("joined", {}) and rep["joined"].get("added")),
                         "err_rel_drive": err / drive, "drive_m": drive, "total_s": total,
                         "timings": rep["timings_s"], "render_s": t_render, "cpu_s": cpu})  # fmt: skip
            print(rows[-1], flush=True)
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[20, 40])
    ap.add_argument("--width", type=int, default=400)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--max-features", type=int, default=4000)
    ap.add_argument("--dense-size", type=int, default=400)
    ap.add_argument("--no-dense", action="store_true")
    ap.add_argument("--out", type=Path, default=None)
    ap.add_argument("--orchard", type=int, default=0, help="also N views of a rendered orchard (uav and ugv)")
    ap.add_argument("--trees", type=int, default=4)
    ap.add_argument("--orchard-kinds", nargs="+", default=["uav", "ugv"])
    ap.add_argument("--orchard-width", type=int, default=480)
    ap.add_argument("--ugv-drive", type=int, default=0, help="also an N-frame UGV drive (testscene, no GPS)")
    ap.add_argument("--gap", type=float, nargs=2, default=None, metavar=("K", "M"),
                    help="with --ugv-drive: M m more between frames K and K+1")
    ap.add_argument("--spacing", type=float, default=0.6, help="with --ugv-drive/--video: metres between frames")
    ap.add_argument("--video", type=int, default=0, help="also an N-frame UGV drive video through reconstruct VIDEO")
    ap.add_argument("--video-modes", nargs="+", default=["all", "motion"], help="all frames and/or motion")
    ap.add_argument("--reuse", action="store_true", help="with --video and --out: reuse the rendered video")
    ap.add_argument("--calibrated-only", action="store_true", help="with --video: only with known intrinsics")
    a = ap.parse_args()

    import os

    os.environ.setdefault("ORCHARD_YIELD_QUIET", "1")
    from reconstruct_scene import evaluate, render_views

    root = a.out or Path(tempfile.mkdtemp(prefix="bench_rc_"))
    if a.video:
        rows = video_drive(root, a.video, a.width, a.spacing, a.threads, a.max_features, a.video_modes,
                           reuse=a.reuse, calibs=(True,) if a.calibrated_only else (True, False))
        print(f"\nUGV drive video: {a.video} frames (10 fps), a view every {a.spacing} m, {a.width} px, "
              f"{a.threads} threads, {a.max_features} SIFT features, no GPS, sparse only "
              f"(nice -n 10, machine shared with other jobs: times inflated)\n")  # fmt: skip
        print("| frames kept | intrinsics | frames | registered (main) | other models | joined | "
              "centre err max (% of drive) | extract s | match s | map s | total s | CPU s |")
        print("|---|---|---|---|---|---|---|---|---|---|---|---|")
        for r in rows:
            tm = r["timings"]
            print(f"| {'every frame' if r['mode'] == 'all' else 'by motion'} | "
                  f"{'calibrated' if r['calibrated'] else 'estimated'} | {r['frames']} | {r['registered']} | "
                  f"{r['other'] or '–'} | {'yes' if r['joined'] else 'no'} | {100 * r['err_rel_drive']:.2f} "
                  f"(drive {r['drive_m']:.1f} m) | {tm['extract']:.0f} | {tm['match']:.0f} | {tm['map']:.0f} | "
                  f"{r['total_s']:.0f} | {r['cpu_s']:.0f} |")  # fmt: skip
        if not a.sizes or a.sizes == [0]:
            return
    if a.ugv_drive:
        gap = (int(a.gap[0]), a.gap[1]) if a.gap else None
        rows = ugv_drive(root, a.ugv_drive, a.width, gap, a.threads, a.max_features, a.spacing)
        print(f"\nUGV drive: {a.ugv_drive} frames {a.spacing} m apart, gap {gap}, {a.width} px, {a.threads} threads, "
              f"no GPS (machine shared: times inflated)\n")  # fmt: skip
        print("| intrinsics | join models | registered (main) | other models | centre err max (% of drive) | "
              "reproj px | map s | total s |")
        print("|---|---|---|---|---|---|---|---|")
        for r in rows:
            print(f"| {'calibrated' if r['calibrated'] else 'estimated'} | {'yes' if r['join'] else 'no'} | "
                  f"{r['registered']}/{a.ugv_drive} | {r['other'] or '–'} | {100 * r['err_rel_drive']:.2f} "
                  f"(drive {r['drive_m']:.1f} m) | {r['reproj_px']:.2f} | {r['map_s']:.1f} | {r['total_s']:.1f} |")  # fmt: skip
        if not a.sizes or a.sizes == [0]:
            return
    if a.orchard:
        print("| orchard | images | registered | georef | camera err max m | dense s | total s | "
              "sparse pts / median err m / apples | dense pts / median err m / apples |")
        print("|---|---|---|---|---|---|---|---|---|")
        for kind in a.orchard_kinds:
            from orchard_yield.errors import OrchardError

            try:
                r = orchard(root, kind, a.orchard, a.orchard_width, a.trees, a.threads, a.max_features, a.dense_size)
            except OrchardError as exc:
                print(f"| {kind} | {a.orchard} | failed: {exc} |", flush=True)
                continue
            sp, de = r["sparse"], r["dense"]
            print(f"| {kind} | {r['images']} | {r['registered']} | {r['georef']} | {r['camera_err_max_m']:.3f} | "
                  f"{r['timings'].get('dense', 0):.1f} | "
                  f"{r['total_s']:.1f} | {sp['points']:,} / {sp['median_err_m']:.4f} / {sp['apples_covered']} "
                  f"| {de['points']:,} / {de['median_err_m']:.4f} / {de['apples_covered']} of {de['apples']} |",
                  flush=True)  # fmt: skip
        if not a.sizes or a.sizes == [0]:
            return
    rows = []
    for n in a.sizes:
        base = root / f"n{n}"
        shutil.rmtree(base, ignore_errors=True)
        truth = render_views(base, "uav", n, a.width, a.width * 3 // 4, seed=0)
        images = base / "images" / "uav"
        d = direct(images, base, a.threads, a.max_features, truth)
        rep, total = wrapped(images, base / "ws", a.threads, a.max_features, dense=False, dense_size=a.dense_size)
        tw = rep["timings_s"]
        wrapper_steps = tw["extract"] + tw["match"] + tw["map"]
        direct_steps = d["extract"] + d["match"] + d["map_incremental"]
        rows.append((n, d, tw, total, wrapper_steps - direct_steps, rep))
        if not a.no_dense:
            drep, dtotal = wrapped(images, base / "ws", a.threads, a.max_features, dense=True, dense_size=a.dense_size)
            ev = evaluate(base / "ws" / "reconstruct", base / "truth" / "uav")
            rows[-1] = (*rows[-1], drep, ev)

    print(f"\nreconstruct benchmark: {a.width}×{a.width * 3 // 4} px UAV views, {a.threads} threads, "
          f"{a.max_features} SIFT features (machine shared with other jobs: times are inflated and noisy)\n")  # fmt: skip
    print("| images | extract s | match s | map incremental s | map global s | reg. inc/glob | centre err inc/glob "
          "(% extent) | reproj px inc/glob | wrapper extract+match+map s | wrapper overhead s | wrapper total s |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for n, d, tw, total, over, _rep, *_rest in rows:
        ai, ag = d["acc_incremental"], d["acc_global"]
        print(f"| {n} | {d['extract']:.1f} | {d['match']:.1f} | {d['map_incremental']:.1f} | {d['map_global']:.1f} "
              f"| {ai[0]:.2f}/{ag[0]:.2f} | {100 * ai[1]:.3f}/{100 * ag[1]:.3f} "
              f"| {d['err_px_incremental']:.2f}/{d['err_px_global']:.2f} "
              f"| {tw['extract'] + tw['match'] + tw['map']:.1f} | {over:+.1f} | {total:.1f} |")  # fmt: skip
    if not a.no_dense:
        print("\n| images | dense s (undistort/stereo/filter) | dense points | sparse points | median err m | "
              "p90 err m | apples covered dense/sparse |")
        print("|---|---|---|---|---|---|---|")
        for n, _d, _tw, _t, _o, _rep, drep, ev in rows:
            dt = drep["dense"]["timings"]
            print(f"| {n} | {drep['timings_s']['dense']:.1f} ({dt['undistort']:.1f}/{dt['stereo']:.1f}/"
                  f"{dt['filter']:.1f}) | {ev['cloud_points']:,} | {ev['sparse_points']:,} | "
                  f"{ev['cloud_median_error_m']:.4f} | {ev['cloud_p90_error_m']:.4f} | "
                  f"{ev['apples_covered']}/{ev['sparse_apples_covered']} of {ev['apples']} |")  # fmt: skip
    print(f"\ndata in {root}")


if __name__ == "__main__":
    main()
