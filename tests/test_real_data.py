"""Every real cloud under ../shared/data runs through `orchard-yield run` (issue #17), skipped when absent.

Fast suite: the LAS 1.4 files (point formats 6/7, all-zero classification, extra bytes), subsampled with
laspy so that format, VLRs and extra bytes stay as the owners wrote them. Slow suite: every file whole,
the Fuji apples (converted to PLY) and the photo sets."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from conftest import SHARED, run_cli, shared_path

CLOUDS = SHARED / "data" / "clouds"
LAS14 = ["spanner/ALS_Clip.laz", "spanner/MLS_Clip.laz", "spanner/TLS_Clip.laz", "spanner/UAS_Clip.laz",
         "lidR/dbh.laz"]  # fmt: skip
# the CRS each file's header declares (name part), None: no CRS (the TLS WKT VLR is an empty string)
CRS_NAME = {"spanner/ALS_Clip.laz": "UTM zone 12N", "spanner/UAS_Clip.laz": "UTM zone 12N", "spanner/MLS_Clip.laz": None,
            "spanner/TLS_Clip.laz": None, "lidR/dbh.laz": None, "lidR/MixedConifer.laz": "UTM zone 12N",
            "lidR/Megaplot.laz": "UTM zone 17N", "lidR/Topography.laz": "MTM zone 7"}  # fmt: skip
ALL = sorted(str(p.relative_to(CLOUDS)) for p in CLOUDS.glob("*/*.laz")) if CLOUDS.exists() else LAS14


def _subsample(src: Path, dst: Path, step: int) -> Path:
    import laspy

    las = laspy.read(src)
    out = laspy.LasData(las.header)
    out.points = las.points[::step].copy()
    out.write(dst)
    return dst


def _check_run(cloud: Path, ws: Path, timeout: float = 600, crs_name: str | None = "?") -> dict:
    r = run_cli("run", cloud, "-w", ws, timeout=timeout)
    out = r.stdout + r.stderr
    assert "internal error" not in out and "Traceback" not in out, out[-3000:]
    assert r.returncode == 0, out[-3000:]
    summary = json.loads((ws / "count" / "summary.json").read_text())
    info = json.loads((ws / "tile" / "cloud.json").read_text())
    assert summary["points"] == info["points"]
    assert (ws / "report" / "report.html").is_file()
    if crs_name != "?":
        crs = info["crs"]
        assert (crs is None) if crs_name is None else (crs_name in crs["name"]), crs
        assert (summary["crs"] is None) == (crs_name is None)
        assert (ws / "count" / "count.gpkg").is_file()
    return {"summary": summary, "cloud": info}


@pytest.mark.parametrize("name", LAS14)
def test_las14_real_clouds_run_subsampled(name, tmp_path):
    src = shared_path("data", "clouds", *name.split("/"))
    import laspy

    n = laspy.open(src).header.point_count
    cloud = _subsample(src, tmp_path / src.name, max(1, n // 10_000))
    res = _check_run(cloud, tmp_path / "ws", crs_name=CRS_NAME[name])
    assert res["cloud"]["points"] == laspy.open(cloud).header.point_count


@pytest.mark.slow
@pytest.mark.parametrize("name", ALL)
def test_every_real_cloud_runs_whole(name, tmp_path):
    res = _check_run(shared_path("data", "clouds", *name.split("/")), tmp_path / "ws", crs_name=CRS_NAME.get(name, "?"))
    # every one is a forest: never taken for orchard rows (dbh.laz, one tree, is too small to tell)
    s = res["summary"]
    assert s["stands_in_rows"] is (None if name == "lidR/dbh.laz" else False), (s["in_rows"], s["open_alleys"])
    assert ("trees not in rows" in (tmp_path / "ws" / "report" / "report.html").read_text()) is (s["stands_in_rows"] is False)


@pytest.mark.slow
def test_fuji_apples_as_ply_run(tmp_path):
    from orchard_yield.cloud import PointCloud
    from orchard_yield.io import write_cloud

    z = np.load(shared_path("data", "clouds", "fuji_sfm_apples_instances_vox1cm.npz"))
    p = tmp_path / "fuji.ply"
    write_cloud(p, PointCloud.from_absolute(z["xyz"].astype(np.float64), z["rgb"]))
    _check_run(p, tmp_path / "ws")


@pytest.mark.slow
@pytest.mark.parametrize("name", ["sceaux_castle/images", "monstree"])
def test_real_photo_sets_run(name, tmp_path):
    """reconstruct → … → report on real photos (minutes each): exit 0, or one clear line with exit 1/2."""
    photos = shared_path("data", "photos", *name.split("/"))
    r = run_cli("run", photos, "-w", tmp_path / "ws", timeout=1200)
    out = r.stdout + r.stderr
    assert "internal error" not in out and "Traceback" not in out, out[-3000:]
    if r.returncode != 0:
        errs = [ln for ln in out.splitlines() if ln.startswith("error:")]
        assert r.returncode in (1, 2) and len(errs) == 1, out[-3000:]
        return
    rep = json.loads((tmp_path / "ws" / "reconstruct" / "report.json").read_text())
    assert rep["sparse"]["registered_images"] >= 0.7 * rep["usable"]
    # neither set can be scaled: sceaux has no GPS, monstree's phone GPS (stated 6-16 m) spans a 2 m path
    assert rep["metric"] is False and any("NOT metric" in w and "--scale-from" in w for w in rep["warnings"])
    summary = json.loads((tmp_path / "ws" / "count" / "summary.json").read_text())
    assert summary["metric"] is False
