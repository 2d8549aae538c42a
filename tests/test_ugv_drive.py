"""A UGV drive along a row stays one model: frames after a gap (the robot sped up) are joined in (#17)."""

from __future__ import annotations

import json

import pytest
from reconstruct_scene import evaluate, render_views

from orchard_yield.config import ReconstructOptions
from orchard_yield.stages.reconstruct import run_reconstruct

pytest.importorskip("pycolmap")

W, H = 320, 240
FAST = {"threads": 1, "max_num_features": 2000, "max_image_size": 320, "dense": False, "sensor": "ugv",
        "min_registered_fraction": 0.2}  # fmt: skip


def test_drive_with_a_gap_is_one_model(tmp_path):
    """40 frames 0.6 m apart with 1.8 m between frames 30 and 31: COLMAP alone keeps 31 and puts the last 9
    into a second model (the issue's 31/40); merged by a similarity from the matches between the two
    models and bundle-adjusted, all 40 are in one model within 1 % of the drive."""
    truth = render_views(tmp_path, "ugv", 40, W, H, seed=0, gap=(30, 1.2))
    f, _, cx, cy = truth["camera"]
    images = tmp_path / "images" / "ugv"
    split = ReconstructOptions.from_config(**FAST, camera_params=[f, f, cx, cy], join_models=False)
    run_reconstruct(images, tmp_path / "ws", split)
    rep = json.loads((tmp_path / "ws" / "reconstruct" / "report.json").read_text())
    assert rep["sparse"]["registered_images"] < 38 and rep["other_models"]
    why = {r["name"]: r["reason"] for r in rep["left_out"]}
    assert "separate model #1" in why["ugv_035.jpg"] and "verified matches with" in why["ugv_031.jpg"]

    # joining is a mapping option: the same workspace reruns reconstruct, its features and matches reused
    opts = ReconstructOptions.from_config(**FAST, camera_params=[f, f, cx, cy])
    run_reconstruct(images, tmp_path / "ws", opts)
    rep = json.loads((tmp_path / "ws" / "reconstruct" / "report.json").read_text())
    assert rep["extraction"]["extracted"] == 0 and rep["extraction"]["reused"] == 40
    assert rep["matching"]["pairs_new"] == 0 and rep["matching"]["pairs_reused"] > 0
    assert rep["sparse"]["registered_images"] >= 38 and not rep["other_models"]
    assert rep["joined"]["before"] < 38 and "ugv_035.jpg" in rep["joined"]["merged"][0]["added"]
    ev = evaluate(tmp_path / "ws" / "reconstruct", tmp_path / "truth" / "ugv")
    drive = 0.6 * 39 + 1.2
    assert ev["registered_fraction"] >= 0.95
    assert ev["centre_error_max_rel"] * truth["extent"] <= 0.01 * drive
