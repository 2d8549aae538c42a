"""`reconstruct`: SfM on rendered views with known cameras, resume, georeferencing and bad input."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from reconstruct_scene import evaluate, render_views
from typer.testing import CliRunner

from orchard_yield.cli import app
from orchard_yield.config import ReconstructOptions
from orchard_yield.stages.reconstruct import run_reconstruct

pycolmap = pytest.importorskip("pycolmap")

W, H = 320, 240
# one thread: COLMAP is then deterministic, so the accuracy checks do not depend on thread scheduling
FAST = {"threads": 1, "max_num_features": 2000, "dense_max_image_size": 320, "max_image_size": 320}
SHARED = Path(__file__).resolve().parents[2] / "shared" / "data" / "photos"


@pytest.fixture(scope="module")
def uav(tmp_path_factory):
    root = tmp_path_factory.mktemp("uav")
    truth = render_views(root, "uav", 10, W, H, seed=0)
    c = truth["centres"]
    dist = float(np.linalg.norm(np.subtract(c["uav_000.jpg"], c["uav_009.jpg"])))
    ws = root / "ws"
    opts = ReconstructOptions.from_config(**FAST, scale_from=f"distance:uav_000.jpg,uav_009.jpg,{dist}")
    run_reconstruct(root / "images" / "uav", ws, opts)
    return root, ws, opts


def _report(ws: Path) -> dict:
    return json.loads((ws / "reconstruct" / "report.json").read_text())


def test_uav_registers_and_matches_truth(uav):
    root, ws, _ = uav
    st = ws / "reconstruct"
    ev = evaluate(st, root / "truth" / "uav")
    assert ev["registered_fraction"] >= 0.9
    assert ev["centre_error_max_rel"] <= 0.01  # within 1 % of the scene extent after a similarity fit
    rep = _report(ws)
    assert rep["sparse"]["mean_reprojection_error_px"] < 1.5
    assert rep["sparse"]["mean_track_length"] > 2
    assert rep["matching"]["method"] == "exhaustive" and rep["matching"]["cameras"] == 1
    assert set(rep["timings_s"]) >= {"extract", "match", "map", "georef", "dense"}
    # the dense cloud beats the sparse one and lies on the true surfaces
    assert rep["dense"]["used"] and ev["cloud_points"] > 10 * ev["sparse_points"]
    assert ev["cloud_median_error_m"] < 0.08  # 0.5 % of the 16 m scene; the pixel footprint is ~2.5 cm
    assert ev["apples_covered"] >= ev["sparse_apples_covered"]
    # outputs: a COLMAP model, coloured PLY and LAZ, a manifest written last
    rec = pycolmap.Reconstruction(str(st / "sparse"))
    assert rec.num_reg_images() == rep["sparse"]["registered_images"]
    from orchard_yield.io import read_cloud

    ply, laz = read_cloud(st / "cloud.ply"), read_cloud(st / "cloud.laz")
    assert len(ply) == len(laz) == rep["cloud_points"] and ply.rgb is not None and ply.rgb.std() > 10
    assert json.loads((st / "manifest.json").read_text())["counts"]["registered"] >= 9


def test_scale_from_distance_is_metric(uav):
    root, ws, _ = uav
    from reconstruct_scene import umeyama

    truth = json.loads((root / "truth" / "uav" / "centres.json").read_text())["centres"]
    rec = pycolmap.Reconstruction(str(ws / "reconstruct" / "sparse"))
    est = {rec.images[i].name: rec.images[i].projection_center() for i in rec.reg_image_ids()}
    names = sorted(set(est) & set(truth))
    s, _, _ = umeyama(np.array([est[n] for n in names]), np.array([truth[n] for n in names]))
    assert abs(s - 1) < 0.01
    assert _report(ws)["georef"]["metric"] is True


def test_gps_alignment_to_enu(uav):
    """EXIF-like GPS (from the true centres) → model aligned to local ENU metres."""
    root, ws, _ = uav
    from orchard_yield.photogrammetry.georef import align_to_gps
    from orchard_yield.photogrammetry.images import Photo

    truth = json.loads((root / "truth" / "uav" / "centres.json").read_text())["centres"]
    lat0, lon0, alt0 = 44.5, 11.3, 40.0
    names = sorted(truth)
    enu = np.array([truth[n] for n in names])
    lla = pycolmap.GPSTransform().enu_to_ellipsoid(enu, lat0, lon0, alt0)
    photos = [Photo(n, Path(n), "", W, H, tuple(lla[k])) for k, n in enumerate(names)]
    rec = pycolmap.Reconstruction(str(ws / "reconstruct" / "sparse"))
    info = align_to_gps(rec, photos, "enu")
    assert info["roll_fixed"] is True and info["origin"]["lat"] == pytest.approx(lat0)
    ref = np.asarray(truth[names[0]])
    for i in rec.reg_image_ids():
        c = np.asarray(rec.images[i].projection_center())
        assert np.linalg.norm(c - (np.asarray(truth[rec.images[i].name]) - ref)) < 0.16  # 1 % of 16 m


def test_exif_gps_and_sidecar(tmp_path, uav):
    from fractions import Fraction

    from PIL import Image

    from orchard_yield.photogrammetry.images import scan_photos

    src = uav[0] / "images" / "uav"
    for k in range(3):
        shutil.copy(src / f"uav_00{k}.jpg", tmp_path / f"p{k}.jpg")
    with Image.open(tmp_path / "p0.jpg") as im:
        ex = im.getexif()
        ex.get_ifd(0x8825).update({1: "S", 2: (Fraction(44), Fraction(30), Fraction(36, 10)), 3: "W",
                                   4: (11.0, 18.0, 0.5), 6: Fraction(405, 10)})  # fmt: skip
        im.save(tmp_path / "p0.jpg", exif=ex)
    (tmp_path / "gps.csv").write_text("name,lat,lon,alt\np1.jpg,50.1,6.9,160\np0.jpg,1,1,1\n")
    ps = scan_photos(tmp_path)
    g = {p.name: p.gps for p in ps.photos}
    assert g["p0.jpg"] == pytest.approx((-44.501, -(11 + 18 / 60 + 0.5 / 3600), 40.5))  # EXIF wins
    assert g["p1.jpg"] == (50.1, 6.9, 160.0) and g["p2.jpg"] is None
    assert ps.left_out == []  # the sidecar is not reported as a non-image


def test_one_thread_gives_the_same_sparse_model(uav, tmp_path):
    """threads: 1 (pipelines/uav_flight.yaml, the demo): the same photos register the same images with the
    same number of tracks, camera centres within 1e-3 of the scene and the dense cloud within 1 %. Not the
    bytes: on the packages of 2026-12-18 two runs sometimes differ (camera centres by up to 2.5e-4 of the
    scene, 14 points of ~45,000), which a byte test turned into a flaky failure (docs/reliability.md,
    "Gaps")."""
    import pycolmap

    root, ws, opts = uav
    run_reconstruct(root / "images" / "uav", tmp_path / "ws", opts)
    ma, mb = (pycolmap.Reconstruction(str(w / "reconstruct" / "sparse")) for w in (ws, tmp_path / "ws"))
    ca, cb = ({m.images[i].name: m.images[i].projection_center() for i in m.reg_image_ids()} for m in (ma, mb))
    assert sorted(ca) == sorted(cb) and ma.num_points3D() == mb.num_points3D()
    extent = float(np.ptp(np.array(list(ca.values())), axis=0).max())
    assert max(float(np.abs(ca[n] - cb[n]).max()) for n in ca) <= 1e-3 * extent
    ra, rb = (json.loads((w / "reconstruct" / "report.json").read_text()) for w in (ws, tmp_path / "ws"))
    assert ra["sparse"]["registered_images"] == rb["sparse"]["registered_images"]
    assert ra["georef"]["scale"] == pytest.approx(rb["georef"]["scale"], rel=1e-3)
    assert abs(ra["cloud_points"] - rb["cloud_points"]) <= 0.01 * ra["cloud_points"]


def test_resume_reuses_features_camera_and_rehashes(uav, tmp_path):
    root, ws, opts = uav
    images = tmp_path / "images"
    shutil.copytree(root / "images" / "uav", images)
    ws2 = tmp_path / "ws"
    shutil.copytree(ws, ws2)
    # same name, new bytes: must be re-extracted (pycolmap keys images by name only)
    from PIL import Image

    with Image.open(images / "uav_003.jpg") as im:
        im.save(images / "uav_003.jpg", quality=80)
    o2 = opts.model_copy(update={"dense": False})
    plan = run_reconstruct(images, ws2, o2)
    assert plan.run
    rep = _report(ws2)
    assert rep["extraction"]["extracted"] == 1 and rep["extraction"]["reused"] == 9
    assert rep["extraction"]["re_extracted"] == ["uav_003.jpg"]
    assert rep["matching"]["cameras"] == 1  # the shared camera was reused, not duplicated
    assert rep["matching"]["pairs_reused"] == 36 and 1 <= rep["matching"]["pairs_new"] <= 9  # 36 = pairs of the 9 kept
    assert rep["sparse"]["registered_images"] >= 9
    assert not run_reconstruct(images, ws2, o2).run  # up to date
    # an option that only changes the placement reuses features, matches and the mapping
    run_reconstruct(images, ws2, o2.model_copy(update={"scale_from": "height:5"}))
    rep = _report(ws2)
    assert rep["mapping_reused"] and rep["extraction"]["extracted"] == 0 and rep["matching"]["pairs_new"] == 0
    assert rep["georef"]["scale"] > 0 and rep["sparse"]["registered_images"] >= 9


def test_bad_inputs_exit_codes(tmp_path, uav):
    root = uav[0]
    src = root / "images" / "uav"
    r = CliRunner()
    (tmp_path / "empty").mkdir()
    res = r.invoke(app, ["reconstruct", str(tmp_path / "empty"), "-w", str(tmp_path / "w")])
    assert res.exit_code == 2 and "is empty" in res.output
    res = r.invoke(app, ["reconstruct", str(tmp_path / "nope"), "-w", str(tmp_path / "w")])
    assert res.exit_code == 2 and "does not exist" in res.output
    few = tmp_path / "few"
    few.mkdir()
    shutil.copy(src / "uav_000.jpg", few / "a.jpg")
    shutil.copy(src / "uav_000.jpg", few / "b.jpg")  # byte-identical duplicate
    shutil.copy(src / "uav_001.jpg", few / "c.jpg")
    (few / "d.jpg").write_bytes((src / "uav_002.jpg").read_bytes()[:2000])  # truncated
    (few / "notes.txt").write_text("hello")
    res = r.invoke(app, ["reconstruct", str(few), "-w", str(tmp_path / "w")])
    assert res.exit_code == 2
    out = " ".join(res.output.split())
    assert "2 usable" in out and "b.jpg: byte-identical copy of a.jpg" in out and "d.jpg: corrupt or truncated" in out
    assert "notes.txt" in out and "Traceback" not in out
    res = r.invoke(app, ["reconstruct", str(src), "-w", str(tmp_path / "w"), "--camera-params", "1,2,3,4,5,6"])
    assert res.exit_code == 2 and "camera" in res.output
    res = r.invoke(app, ["reconstruct", str(src), "-w", str(tmp_path / "w"), "--camera-params", "360,360,900,150"])
    assert res.exit_code == 2 and "do not fit" in " ".join(res.output.split())
    res = r.invoke(app, ["reconstruct", str(src), "-w", str(tmp_path / "w"), "--scale-from", "banana"])
    assert res.exit_code == 2 and "scale-from" in res.output


def test_images_that_do_not_connect(tmp_path):
    import cv2

    d = tmp_path / "noise"
    d.mkdir()
    rng = np.random.default_rng(1)
    for k in range(3):
        img = cv2.resize(rng.integers(0, 255, (40, 50, 3), dtype=np.uint8), (200, 160), interpolation=cv2.INTER_NEAREST)
        cv2.imwrite(str(d / f"n{k}.jpg"), img)
    res = CliRunner().invoke(app, ["reconstruct", str(d), "-w", str(tmp_path / "w"), "--threads", "2", "--no-dense"])
    assert res.exit_code == 1, res.output
    assert "could be matched" in res.output or "do not connect" in res.output


def test_ugv_sequence_with_fixed_intrinsics(tmp_path):
    truth = render_views(tmp_path, "ugv", 8, W, H, seed=3)
    f, _, cx, cy = truth["camera"]
    opts = ReconstructOptions.from_config(**FAST, sensor="ugv", camera_params=[f, f, cx, cy], dense=False)
    run_reconstruct(tmp_path / "images" / "ugv", tmp_path / "ws", opts)
    rep = _report(tmp_path / "ws")
    assert rep["matching"]["method"] == "sequential" and rep["intrinsics_fixed"]
    assert rep["cameras"][0]["params"] == pytest.approx([f, f, cx, cy])
    ev = evaluate(tmp_path / "ws" / "reconstruct", tmp_path / "truth" / "ugv", seed=3)
    assert ev["registered_fraction"] >= 0.9 and ev["centre_error_max_rel"] <= 0.01
    # GPS along a straight row cannot fix the roll: it must be levelled by the ground and said so
    from orchard_yield.photogrammetry.georef import align_to_gps
    from orchard_yield.photogrammetry.images import Photo

    c = json.loads((tmp_path / "truth" / "ugv" / "centres.json").read_text())["centres"]
    names = sorted(c)
    lla = pycolmap.GPSTransform().enu_to_ellipsoid(np.array([c[n] for n in names]), 50.0, 7.0, 100.0)
    rec = pycolmap.Reconstruction(str(tmp_path / "ws" / "reconstruct" / "sparse"))
    info = align_to_gps(rec, [Photo(n, Path(n), "", W, H, tuple(lla[k])) for k, n in enumerate(names)])
    assert info["roll_fixed"] and "roll" in info["warning"]
    ref = np.asarray(c[names[0]])
    from scipy.spatial.transform import Rotation

    true_R = {}
    for line in (tmp_path / "truth" / "ugv" / "images.txt").read_text().split("\n"):
        f_ = line.split()
        if len(f_) == 10:
            qw, qx, qy, qz = map(float, f_[1:5])
            true_R[f_[9]] = Rotation.from_quat([qx, qy, qz, qw]).as_matrix()
    for i in rec.reg_image_ids():
        img = rec.images[i]
        err = np.asarray(img.projection_center()) - (np.asarray(c[img.name]) - ref)
        assert np.linalg.norm(err) < 0.1
        up_est, up_true = -np.asarray(img.cam_from_world().rotation.matrix())[1], -true_R[img.name][1]
        assert np.degrees(np.arccos(np.clip(up_est @ up_true, -1, 1))) < 10  # roll set to within 10° (not measured)


@pytest.mark.slow
@pytest.mark.skipif(not (SHARED / "sceaux_castle" / "images").exists(), reason="../shared/data/photos absent")
def test_real_photos_sceaux(tmp_path):
    opts = ReconstructOptions.from_config(threads=2, max_image_size=640, dense=False)
    run_reconstruct(SHARED / "sceaux_castle" / "images", tmp_path / "ws", opts)
    rep = _report(tmp_path / "ws")
    assert rep["sparse"]["registered_images"] >= 10 and rep["matching"]["cameras"] == 1


def _gps_photos(truth: dict, noise: float = 0.0, stated: float | None = None, seed: int = 0):
    from orchard_yield.photogrammetry.images import Photo

    names = sorted(truth)
    enu = np.array([truth[n] for n in names]) + np.random.default_rng(seed).normal(0, noise, (len(names), 3))
    lla = pycolmap.GPSTransform().enu_to_ellipsoid(enu, 44.5, 11.3, 40.0)
    return [Photo(n, Path(n), "", W, H, tuple(lla[k]), stated, None if stated is None else "test")
            for k, n in enumerate(names)]  # fmt: skip


@pytest.mark.parametrize("noise, stated, metric", [(0.0, None, True), (0.01, 0.02, True), (4.0, None, False),
                                                   (0.0, 10.0, False)])  # fmt: skip
def test_gps_trust_decides_metric(uav, noise, stated, metric):
    """GPS fixes the scale only when its error (residual, or the receiver's stated error) is small against
    the spread of the camera centres (about 6 × 4.4 m here): 4 m noise, or a phone's stated 10 m, is not."""
    root, ws, _ = uav
    from orchard_yield.photogrammetry.georef import align_to_gps

    truth = json.loads((root / "truth" / "uav" / "centres.json").read_text())["centres"]
    rec = pycolmap.Reconstruction(str(ws / "reconstruct" / "sparse"))
    info = align_to_gps(rec, _gps_photos(truth, noise, stated), "enu", max_error=20.0)
    t = info["trust"]
    assert info["metric"] is metric and t["scale_trusted"] is metric, t
    assert 1.5 < t["camera_spread_m"] < 4.5
    if metric:
        assert t["scale_uncertainty"] < 0.05 and abs(_scale_vs_truth(rec, truth) - 1) < 0.01
    else:
        assert "cannot fix the scale" in t["reason"] and t["scale_uncertainty"] > 0.05
    if stated is not None:
        assert t["gps_stated_error_m"] == stated and t["gps_stated_error_images"] == len(truth)


def _scale_vs_truth(rec, truth) -> float:
    """Scale of the (aligned) model's camera centres against the true ones: 1 when metric."""
    from reconstruct_scene import umeyama

    est = {rec.images[i].name: rec.images[i].projection_center() for i in rec.reg_image_ids()}
    names = sorted(set(est) & set(truth))
    return umeyama(np.array([est[n] for n in names]), np.array([truth[n] for n in names]))[0]


def test_stated_gps_error_from_exif_xmp_and_sidecar(tmp_path, uav):
    from PIL import Image

    from orchard_yield.photogrammetry.images import scan_photos

    src = uav[0] / "images" / "uav"
    for k in range(4):
        shutil.copy(src / f"uav_00{k}.jpg", tmp_path / f"p{k}.jpg")
    gps = {1: "N", 2: (44.0, 30.0, 1.0), 3: "E", 4: (11.0, 18.0, 0.5), 6: 40.0}
    with Image.open(tmp_path / "p0.jpg") as im:  # a phone: EXIF GPSHPositioningError
        ex = im.getexif()
        ex.get_ifd(0x8825).update({**gps, 31: 12.0})
        im.save(tmp_path / "p0.jpg", exif=ex)
    xmp = (b'<x:xmpmeta xmlns:x="adobe:ns:meta/"><rdf:RDF xmlns:rdf="http://www.w3.org/1999/02/22-rdf-syntax-ns#">'
           b'<rdf:Description xmlns:drone-dji="http://www.dji.com/drone-dji/1.0/" drone-dji:RtkFlag="50" '
           b'drone-dji:RtkStdLon="0.021" drone-dji:RtkStdLat="0.034"/></rdf:RDF></x:xmpmeta>')  # fmt: skip
    with Image.open(tmp_path / "p1.jpg") as im:  # a DJI RTK drone: XMP standard deviations
        ex = im.getexif()
        ex.get_ifd(0x8825).update(gps)
        im.save(tmp_path / "p1.jpg", exif=ex, xmp=xmp)
    (tmp_path / "gps.csv").write_text("name,lat,lon,alt,h_error\np2.jpg,50.1,6.9,160,3.5\np3.jpg,50.1,6.9,160,\n")
    ps = {p.name: p for p in scan_photos(tmp_path).photos}
    assert (ps["p0.jpg"].gps_error, ps["p0.jpg"].gps_error_source) == (12.0, "EXIF GPSHPositioningError")
    assert ps["p1.jpg"].gps_error == pytest.approx(0.034) and "RtkStdLat" in ps["p1.jpg"].gps_error_source
    assert ps["p2.jpg"].gps_error == 3.5 and ps["p3.jpg"].gps_error is None and ps["p3.jpg"].gps is not None


def test_stage_with_coarse_gps_is_not_metric_and_says_scale_from(uav, tmp_path):
    """A camera path small against the GPS error: levelled instead, report and cloud files say NOT metric
    (test_crs_gis: count shows it), no CRS; with --scale-from the model is scaled and metric."""
    from orchard_yield.io.crs import read_crs, read_scale

    root, ws, _ = uav
    images = tmp_path / "images"
    shutil.copytree(root / "images" / "uav", images)
    truth = json.loads((root / "truth" / "uav" / "centres.json").read_text())["centres"]
    rows = [f"{p.name},{float(p.gps[0])!r},{float(p.gps[1])!r},{float(p.gps[2])!r},8.0" for p in _gps_photos(truth, 0.5)]
    (images / "gps.csv").write_text("name,lat,lon,alt,h_error\n" + "\n".join(rows) + "\n")
    ws2 = tmp_path / "ws"
    shutil.copytree(ws, ws2)  # features and mapping reused
    run_reconstruct(images, ws2, ReconstructOptions.from_config(**FAST, dense=False))
    rep = _report(ws2)
    assert rep["metric"] is False and rep["georef"]["metric"] is False and rep["crs"] is None
    assert rep["gps"]["trust"]["gps_stated_error_m"] == 8.0
    assert any("--scale-from" in w and "NOT metric" in w for w in rep["warnings"])
    st = ws2 / "reconstruct"
    assert read_scale(st / "cloud.ply")["metric"] is False and read_scale(st / "cloud.laz")["metric"] is False
    assert read_crs(st / "cloud.ply") is None
    dist = float(np.linalg.norm(np.subtract(truth["uav_000.jpg"], truth["uav_009.jpg"])))
    run_reconstruct(images, ws2, ReconstructOptions.from_config(**FAST, dense=False,
                    scale_from=f"distance:uav_000.jpg,uav_009.jpg,{dist}"))  # fmt: skip
    rep = _report(ws2)
    assert rep["metric"] is True and "scale-from" in rep["georef"]["method"] and rep["crs"] is None
    assert read_scale(st / "cloud.ply")["metric"] is True


def test_video_sharpest_frame_per_slot_blurred_dropped_then_resumes(tmp_path):
    """A drone video (6 fps, 3 frames per view: soft, sharp, soft; one slot all out of focus) at 2 fps: the
    sharp frame of each slot is kept, the blurred slot dropped and said, the frames reconstruct as a sequence.

    (UGV drive videos, frames by motion and models joined: tests/test_video.py, tests/test_ugv_drive.py.)"""
    import cv2

    render_views(tmp_path, "uav", 10, W, H, seed=0)
    frames = [cv2.imread(str(p)) for p in sorted((tmp_path / "images" / "uav").glob("*.jpg"))]
    video = tmp_path / "flight.avi"  # Motion-JPEG: MPEG-4 part 2 at OpenCV's default bit rate smears the texture
    w = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"MJPG"), 6, (W, H))
    for k, img in enumerate(frames):
        soft = cv2.GaussianBlur(img, (0, 0), 1.5)
        for fr in (soft, img, soft):
            w.write(fr)
        if k == 3:  # the drone shook: a whole slot out of focus
            for _ in range(3):
                w.write(cv2.GaussianBlur(img, (0, 0), 4.0))
    w.release()
    ws = tmp_path / "ws"
    opts = ReconstructOptions.from_config(**FAST, dense=False, use_gps=False, video_fps=2.0)
    run_reconstruct(video, ws, opts)
    rep = _report(ws)
    v = rep["video"]
    assert (v["source_frames"], v["slots"], v["kept"]) == (33, 11, 10)
    assert [d["frame"] for d in v["dropped"]] == [12]  # the sharpest of the blurred slot 12-14, still blurred
    assert any("blurred" in r["reason"] for r in rep["left_out"])
    kept = json.loads(next((ws / "reconstruct" / "frames").glob("*.json")).read_text())["frames"]
    assert [fr["frame"] % 3 for fr in kept] == [1] * 10  # the sharp middle frame of each slot
    assert rep["matching"]["method"] == "sequential" and rep["sparse"]["registered_images"] >= 9
    # resumable like photos: nothing redone
    stamp = next((ws / "reconstruct" / "frames").glob("*.json")).stat().st_mtime_ns
    plan = run_reconstruct(video, ws, opts)
    assert not plan.run
    assert next((ws / "reconstruct" / "frames").glob("*.json")).stat().st_mtime_ns == stamp


def test_dji_xmp_gimbal_pitch_and_relative_altitude(tmp_path, uav):
    """DJI XMP: gimbal pitch splits nadir from oblique views (only nadir ones give the UAV's up axis) and
    the relative altitude is summarised (suggested for --scale-from height when the model is not metric)."""
    from PIL import Image

    from orchard_yield.photogrammetry.georef import up_hint
    from orchard_yield.photogrammetry.images import scan_photos
    from orchard_yield.stages.reconstruct import _dji

    src = uav[0] / "images" / "uav"
    pitches = {0: "-90.0", 1: "-89.9", 2: "-45.0", 3: "+0.0"}
    for k, pitch in pitches.items():
        xmp = (f'<x:xmpmeta xmlns:x="adobe:ns:meta/"><rdf:RDF xmlns:rdf="http://www.w3.org/1999/02/22-rdf-syntax-ns#">'
               f'<rdf:Description xmlns:drone-dji="http://www.dji.com/drone-dji/1.0/" '
               f'drone-dji:RelativeAltitude="+{30 + k}.50" drone-dji:GimbalPitchDegree="{pitch}"/></rdf:RDF>'
               f"</x:xmpmeta>").encode()  # fmt: skip
        with Image.open(src / f"uav_00{k}.jpg") as im:
            im.save(tmp_path / f"uav_00{k}.jpg", xmp=xmp, quality=95)
    ps = scan_photos(tmp_path)
    got = {p.name: (p.relative_altitude, p.gimbal_pitch) for p in ps.photos}
    assert got["uav_000.jpg"] == (30.5, -90.0) and got["uav_003.jpg"] == (33.5, 0.0)
    nadir, info = _dji(ps)
    assert nadir == {"uav_000.jpg", "uav_001.jpg"}
    assert (info["nadir"], info["oblique"], info["relative_altitude_median_m"]) == (2, 2, 32.0)
    rec = pycolmap.Reconstruction(str(uav[1] / "reconstruct" / "sparse"))
    axes = [-np.asarray(rec.images[i].cam_from_world().rotation.matrix())[2] for i in rec.reg_image_ids()
            if rec.images[i].name in nadir]  # fmt: skip
    want = np.mean(axes, axis=0)
    assert up_hint(rec, "uav", nadir) == pytest.approx(want / np.linalg.norm(want))
    assert up_hint(rec, "uav", {"uav_000.jpg"}) == pytest.approx(up_hint(rec, "uav"))  # one is too few
