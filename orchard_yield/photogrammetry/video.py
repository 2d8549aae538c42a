"""Video input for `reconstruct`: frames at ``video_fps``, the sharpest of each time slot, blurred ones dropped.

Decoded with OpenCV's FFmpeg backend (``cv2.VideoCapture``, already a dependency: no second decoder).
Sharpness is the variance of the Laplacian of the grey frame scaled to ≤ 640 px (the usual focus
measure); a chosen frame below ``video_min_sharpness`` × the median of the chosen frames is dropped as
blurred. The frames are written once per (video bytes, options) into ``WS/reconstruct/frames/<key>/``
with ``<key>.json`` beside it (written last: a half-extracted set is redone), so a rerun reuses them and the
photo pipeline (features, matching, mapping) resumes as for photos."""

from __future__ import annotations

import json
import math
import shutil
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


def _key(video_hash: str, fps: float, min_sharpness: float) -> str:
    return hash_json({"video": video_hash, "fps": fps, "min_sharpness": min_sharpness})[:12]


def frames_done(out_root: Path, video_hash: str, fps: float, min_sharpness: float) -> bool:
    return (out_root / f"{_key(video_hash, fps, min_sharpness)}.json").exists()


def extract_frames(video: Path, out_root: Path, fps: float, min_sharpness: float, video_hash: str) -> tuple[Path, dict]:
    """(folder of JPEG frames, frames report) for ``video``; reused when already extracted."""
    import cv2

    d = out_root / _key(video_hash, fps, min_sharpness)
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
    step = max(1.0, src_fps / fps)  # source frames per slot
    best: dict[int, tuple[float, int, np.ndarray]] = {}
    chosen: list[dict[str, Any]] = []
    k = 0
    while True:
        ok, frame = cap.read()
        if not ok:
            break
        slot = int(k // step)
        s = sharpness(frame)
        if slot not in best or s > best[slot][0]:
            best[slot] = (s, k, frame)
        # slots finish in order: only the current slot's best frame stays in memory
        for old in [o for o in best if o < slot]:
            chosen.append(_write(d, best.pop(old), src_fps))
        k += 1
    cap.release()
    for old in sorted(best):
        chosen.append(_write(d, best.pop(old), src_fps))
    if k == 0:
        raise InputError(f"{video} has no frames that OpenCV can decode", "convert it to MP4 (H.264) and try again")
    med = float(np.median([c["sharpness"] for c in chosen]))
    kept, dropped = [], []
    for c in chosen:
        if c["sharpness"] < min_sharpness * med:
            (d / c["name"]).unlink()
            dropped.append({**c, "reason": f"blurred (sharpness {c['sharpness']:.0f} < {min_sharpness} × median {med:.0f})"})
        else:
            kept.append(c)
    rep = {"video": str(video), "source_fps": src_fps, "source_frames": k, "fps": fps, "slots": len(chosen),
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
