"""`reconstruct VIDEO --fps motion`: frames kept by optical flow, the sharpest of each, a stop adds none (#17)."""

from __future__ import annotations

import json

import numpy as np
import pytest
from reconstruct_scene import render_views, umeyama

from orchard_yield.config import ReconstructOptions
from orchard_yield.stages.reconstruct import run_reconstruct

pycolmap = pytest.importorskip("pycolmap")
cv2 = pytest.importorskip("cv2")

W, H = 320, 240
FAST = {"threads": 1, "max_num_features": 2000, "max_image_size": 320, "dense": False, "sensor": "ugv",
        "use_gps": False}  # fmt: skip


def _drive_video(tmp_path):
    """A UGV drive, a view every 0.2 m, each as a blurred then a sharp frame at 10 fps, and a 1 s stop at view 12."""
    truth = render_views(tmp_path, "ugv", 30, W, H, seed=1, spacing=0.2)
    views = sorted((tmp_path / "images" / "ugv").glob("*.jpg"))
    video = tmp_path / "drive.avi"  # Motion-JPEG: keeps the texture (see test_reconstruct's video test)
    w = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"MJPG"), 10, (W, H))
    stop, view_of = [], {}
    for i, p in enumerate(views):
        img = cv2.imread(str(p))
        for fr in (cv2.GaussianBlur(img, (0, 0), 2.0), img) + ((img,) * 10 if i == 12 else ()):
            if i == 12:
                stop.append(len(view_of))
            view_of[len(view_of)] = p.name
            w.write(fr)
    w.release()
    return truth, video, stop, view_of


def test_video_by_motion_keeps_moving_sharp_frames_and_reconstructs(tmp_path):
    truth, video, stop, view_of = _drive_video(tmp_path)
    f, _, cx, cy = truth["camera"]
    ws = tmp_path / "ws"
    opts = ReconstructOptions.from_config(**FAST, video_fps="motion", camera_params=[f, f, cx, cy])
    run_reconstruct(video, ws, opts)
    rep = json.loads((ws / "reconstruct" / "report.json").read_text())
    v = rep["video"]
    assert v["fps"] == "motion" and v["source_frames"] == 70
    kept = json.loads(next((ws / "reconstruct" / "frames").glob("*.json")).read_text())["frames"]
    idx = [fr["frame"] for fr in kept]
    # 0.045 of the image per view at 0.08: about every second view, none of them the blurred copy
    assert 10 <= len(kept) <= 20, idx
    assert all(i % 2 == 1 or i in stop for i in idx), idx
    assert sum(i in stop for i in idx) <= 1  # standing still adds no frames
    assert all(fr["motion"] >= 0.08 for fr in kept[1:])
    assert rep["sparse"]["registered_images"] >= len(kept) - 1 and not rep["other_models"]
    rec = pycolmap.Reconstruction(str(ws / "reconstruct" / "sparse"))
    est = {rec.images[i].name: np.asarray(rec.images[i].projection_center()) for i in rec.reg_image_ids()}
    src = np.array(list(est.values()))
    dst = np.array([truth["centres"][view_of[int(n[6:12])]] for n in est])
    s, R, t = umeyama(src, dst)
    assert np.linalg.norm(s * src @ R.T + t - dst, axis=1).max() <= 0.01 * 0.2 * 29  # 1 % of the drive
    # resumable like photos
    plan = run_reconstruct(video, ws, opts)
    assert not plan.run


def test_video_fps_option_is_a_number_or_motion():
    from orchard_yield.errors import InputError

    assert ReconstructOptions.from_config(video_fps="motion").video_fps == "motion"
    assert ReconstructOptions.from_config(video_fps="3").video_fps == 3.0
    for bad in ("fast", -1, 0):
        with pytest.raises(InputError, match="video_fps"):
            ReconstructOptions.from_config(video_fps=bad)
