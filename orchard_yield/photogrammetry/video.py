"""Video input for `reconstruct`: frames at ``video_fps`` or by motion, the sharpest of each, blurred ones dropped.

Decoded with OpenCV's FFmpeg backend (``cv2.VideoCapture``, already a dependency: no second decoder).
At ``video_fps`` the sharpest frame of each 1/fps slot is kept; with ``video_fps: motion`` a frame is
kept once the median optical flow (pyramidal Lucas-Kanade on corners of the last kept frame, grey,
≤ 320 px) reaches ``video_motion`` × the image's longest side, or when most corners are lost: the
sharpest of the next ¼ s of frames is kept, so a robot that stops adds no frames and one that speeds up
gets them closer in time.
Sharpness is the variance of the Laplacian of the grey frame scaled to ≤ 640 px (the usual focus
measure); a chosen frame below ``video_min_sharpness`` × the median of the chosen frames is dropped as
blurred. The frames are written once per (video bytes, options) into ``WS/reconstruct/frames/<key>/``
with ``<key>.json`` beside it (written last: a half-extracted set is redone), so a rerun reuses them and the
photo pipeline (features, matching, mapping) resumes as for photos."""

from __future__ import annotations

import json
import math
import shutil
from collections import deque
from pathlib import Path
from typing import Any

import numpy as np

from orchard_yield.errors import InputError
from orchard_yield.runtime.files import atomic_write_json, hash_json

VIDEO_EXTS = {".mp4", ".mov", ".avi", ".mkv", ".m4v", ".mts", ".webm"}


def is_video(path: Path) -> bool:
    return path.is_file() and path.suffix.lower() in VIDEO_EXTS


def sharpness(frame: np.ndarray) -> float:
    """Variance of the Laplacian of the grey image scaled to ≤ 640 px on its longest side."""
    import cv2

    g = cv2.cvtColor(frame, cv2.COLOR_BGR2GRAY) if frame.ndim == 3 else frame
    s = 640 / max(g.shape)
    if s < 1:
        g = cv2.resize(g, (round(g.shape[1] * s), round(g.shape[0] * s)), interpolation=cv2.INTER_AREA)
    return float(cv2.Laplacian(g, cv2.CV_64F).var())


MOTION_WINDOW_S = 0.25  # by motion: the sharpest frame of this long after the threshold is kept
MOTION_SHARPNESS_S = 2.0  # by motion: a kept frame is blurred against the median sharpness of this long
MOTION_LOST = 0.3  # by motion: fewer corners tracked than this fraction counts as enough motion


def _key(video_hash: str, fps: float | str, min_sharpness: float, motion: float = 0.0) -> str:
    sel = {"video": video_hash, "fps": fps, "min_sharpness": min_sharpness}
    if fps == "motion":
        sel["motion"] = motion
    return hash_json(sel)[:12]


def frames_done(out_root: Path, video_hash: str, fps: float | str, min_sharpness: float, motion: float = 0.0) -> bool:
    return (out_root / f"{_key(video_hash, fps, min_sharpness, motion)}.json").exists()


def _small_grey(frame: np.ndarray) -> np.ndarray:
    import cv2

    g = cv2.cvtColor(frame, cv2.COLOR_BGR2GRAY) if frame.ndim == 3 else frame
    s = 320 / max(g.shape)
    return cv2.resize(g, (round(g.shape[1] * s), round(g.shape[0] * s)), interpolation=cv2.INTER_AREA) if s < 1 else g


class _Motion:
    """Median Lucas-Kanade displacement of a reference frame's corners, as a fraction of the longest side."""

    def __init__(self, grey: np.ndarray) -> None:
        import cv2

        self.ref = grey
        self.pts = cv2.goodFeaturesToTrack(grey, maxCorners=300, qualityLevel=0.01, minDistance=7)

    def since(self, grey: np.ndarray) -> float:
        import cv2

        if self.pts is None or len(self.pts) < 8:
            return float("inf")  # nothing to track on the reference: count it as moved
        nxt, st, _ = cv2.calcOpticalFlowPyrLK(self.ref, grey, self.pts, None, winSize=(21, 21), maxLevel=3)
        ok = st.ravel() == 1
        if ok.sum() < MOTION_LOST * len(self.pts):
            return float("inf")
        d = np.linalg.norm((nxt - self.pts).reshape(-1, 2)[ok], axis=1)
        return float(np.median(d) / max(grey.shape))


def extract_frames(video: Path, out_root: Path, fps: float | str, min_sharpness: float, video_hash: str,
                   motion: float = 0.08) -> tuple[Path, dict]:  # fmt: skip
    """(folder of JPEG frames, frames report) for ``video``; reused when already extracted."""
    import cv2

    d = out_root / _key(video_hash, fps, min_sharpness, motion)
    done = out_root / f"{d.name}.json"  # beside the folder: the folder holds only the frames
    if done.exists():
        return d, json.loads(done.read_text())
    shutil.rmtree(d, ignore_errors=True)
    d.mkdir(parents=True)
    cap = cv2.VideoCapture(str(video))
    if not cap.isOpened():
        raise InputError(f"{video} is not a readable video", "convert it to MP4 (H.264) and try again")
    src_fps = cap.get(cv2.CAP_PROP_FPS)
    if not (math.isfinite(src_fps) and src_fps > 0):
        raise InputError(f"{video} states no frame rate", "convert it to MP4 (H.264) and try again")
    chosen: list[dict[str, Any]] = []
    dropped: list[dict[str, Any]] = []
    k = 0
    if fps == "motion":
        window = max(1, round(src_fps * MOTION_WINDOW_S))
        recent: deque[float] = deque(maxlen=max(3, round(src_fps * MOTION_SHARPNESS_S)))
        ref: _Motion | None = None
        cands: list[tuple[float, int, np.ndarray, float]] = []  # (sharpness, frame, image, motion)
        while True:
            ok, frame = cap.read()
            if not ok:
                break
            s = sharpness(frame)
            recent.append(s)
            if ref is None or cands:  # the first frames, or within the window after the threshold
                cands.append((s, k, frame, cands[0][3] if cands else 0.0))
            else:
                moved = ref.since(_small_grey(frame))
                if moved >= motion:
                    cands.append((s, k, frame, moved))
            if cands and (len(cands) >= window):
                best = max(cands, key=lambda c: c[0])
                local = float(np.median(recent))
                item = {**_write(d, best[:3], src_fps), "motion": round(min(best[3], 9.0), 4), "local_sharpness": local}
                if best[0] < min_sharpness * local:  # blurred against the frames around it: the next window follows
                    (d / item["name"]).unlink()
                    dropped.append({**item, "reason": f"blurred (sharpness {best[0]:.0f} < {min_sharpness} × "
                                                      f"{local:.0f}, the median of the last {len(recent)} frames)"})  # fmt: skip
                else:
                    chosen.append(item)
                    ref = _Motion(_small_grey(best[2]))
                cands = []
            k += 1
        if cands:
            best = max(cands, key=lambda c: c[0])
            chosen.append({**_write(d, best[:3], src_fps), "motion": round(min(best[3], 9.0), 4)})
    else:
        step = max(1.0, src_fps / fps)  # source frames per slot
        slots: dict[int, tuple[float, int, np.ndarray]] = {}
        while True:
            ok, frame = cap.read()
            if not ok:
                break
            slot = int(k // step)
            s = sharpness(frame)
            if slot not in slots or s > slots[slot][0]:
                slots[slot] = (s, k, frame)
            # slots finish in order: only the current slot's best frame stays in memory
            for old in [o for o in slots if o < slot]:
                chosen.append(_write(d, slots.pop(old), src_fps))
            k += 1
        for old in sorted(slots):
            chosen.append(_write(d, slots.pop(old), src_fps))
    cap.release()
    if k == 0:
        raise InputError(f"{video} has no frames that OpenCV can decode", "convert it to MP4 (H.264) and try again")
    med = float(np.median([c["sharpness"] for c in chosen]))
    kept = []
    for c in chosen:
        if fps != "motion" and c["sharpness"] < min_sharpness * med:  # by motion: judged locally above
            (d / c["name"]).unlink()
            dropped.append({**c, "reason": f"blurred (sharpness {c['sharpness']:.0f} < {min_sharpness} × median {med:.0f})"})
        else:
            kept.append(c)
    rep = {"video": str(video), "source_fps": src_fps, "source_frames": k, "fps": fps, "slots": len(chosen),
           **({"motion": motion} if fps == "motion" else {}),
           "kept": len(kept), "dropped": dropped, "median_sharpness": med, "frames": kept}  # fmt: skip
    atomic_write_json(done, rep)
    return d, rep


def _write(d: Path, item: tuple[float, int, np.ndarray], src_fps: float) -> dict[str, Any]:
    import cv2

    s, k, frame = item
    name = f"frame_{k:06d}.jpg"
    if not cv2.imwrite(str(d / name), frame, [cv2.IMWRITE_JPEG_QUALITY, 95]):
        raise OSError(f"cannot write {d / name}")
    return {"name": name, "frame": k, "time_s": round(k / src_fps, 3), "sharpness": s}
