"""CRS carried from the input cloud through tile → segment → count, and the GIS files of count (#17).

The chain runs for real (tile, segment with the oracle predictor of test_stitch, count) on a small
two-row orchard placed in UTM 32N; every file is read back with the library that wrote it."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from test_stitch import OraclePredictor, make_scene

from orchard_yield.cloud import PointCloud
from orchard_yield.io import crs as C
from orchard_yield.io import read_cloud, write_cloud

pyogrio = pytest.importorskip("pyogrio")
UTM = np.array([361000.0, 5621000.0, 110.0])


def _utm32() -> dict:
    import pyproj

    return C.record(pyproj.CRS.from_epsg(32632), "test")


@pytest.fixture(scope="module")
def counted(tmp_path_factory):
    """{"utm": WS, "none": WS, "not_metric": WS}: the same scene with and without a CRS, and as an unscaled
    reconstruction would come, tiled, segmented and counted."""
    from orchard_yield.stages.count import run_count
    from orchard_yield.stages.segment import SegmentOptions, run_segment
    from orchard_yield.stages.tile import TileOptions

    out = {}
    scene = make_scene()
    unscaled = {"metric": False, "method": "levelled by the ground plane", "note": "test: NOT metric"}
    for name, crs, scale in (("utm", _utm32(), None), ("none", None, None), ("not_metric", None, unscaled)):
        d = tmp_path_factory.mktemp(name)
        path = d / ("scan.laz" if name != "not_metric" else "cloud.ply")
        write_cloud(path, PointCloud(scene.xyz + UTM, np.zeros(3), scene.rgb), crs=crs, scale=scale)
        ws = d / "ws"
        run_segment(ws, SegmentOptions(), cloud=path, tile_options=TileOptions(tile_size=2.0, overlap=0.5),
                    predictor=OraclePredictor())  # fmt: skip
        run_count(ws)
        out[name] = ws
    return out


def test_las_and_ply_crs_round_trip(tmp_path):
    import laspy
    import pyproj

    c = PointCloud.from_absolute(np.random.default_rng(0).random((100, 3)) + UTM)
    rec = _utm32()
    for ext in ("las", "laz", "ply"):
        write_cloud(tmp_path / f"c.{ext}", c, crs=rec)
        got = C.read_crs(tmp_path / f"c.{ext}")
        assert got["epsg"] == 32632 and got["wkt"] == rec["wkt"], ext
        assert got["source"] == ("test" if ext == "ply" else "LAS WKT VLR")  # PLY keeps the whole record
        assert np.abs(read_cloud(tmp_path / f"c.{ext}").absolute - c.absolute).max() < 1e-3
    assert laspy.read(tmp_path / "c.laz").header.parse_crs().to_epsg() == 32632  # other software sees it
    # GeoTIFF keys (LAS 1.2, point format 1), as lidR writes them
    h = laspy.LasHeader(point_format=1, version="1.2")
    h.add_crs(pyproj.CRS.from_epsg(26912))
    las = laspy.LasData(h)
    las.x, las.y, las.z = [481260.0, 481261.0], [3812921.0, 3812922.0], [0.0, 1.0]
    las.write(tmp_path / "geotiff.las")
    got = C.read_crs(tmp_path / "geotiff.las")
    assert got["epsg"] == 26912 and got["source"] == "LAS GeoTIFF keys"
    write_cloud(tmp_path / "none.laz", c)
    write_cloud(tmp_path / "none.ply", c)
    assert C.read_crs(tmp_path / "none.laz") is None and C.read_crs(tmp_path / "none.ply") is None


def test_damaged_or_empty_crs_is_no_crs_not_an_error(tmp_path):
    c = PointCloud.from_absolute(np.random.default_rng(0).random((50, 3)))
    p = tmp_path / "c.ply"
    write_cloud(p, c, comments=["orchard_yield_crs {not json"])
    assert C.read_crs(p) is None and len(read_cloud(p)) == 50
    tls = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "clouds" / "spanner" / "TLS_Clip.laz"
    if tls.exists():  # a WKT VLR holding an empty string
        assert C.read_crs(tls) is None


def test_crs_carried_into_every_output(counted):
    ws = counted["utm"]
    assert json.loads((ws / "tile" / "cloud.json").read_text())["crs"]["epsg"] == 32632
    for f in ("segment/labeled.ply", "segment/labeled.laz", "segment/preview_semantic.ply"):
        assert C.read_crs(ws / f)["epsg"] == 32632, f
    for f in ("segment/instances.parquet", "count/per_tree.parquet", "count/fruits.parquet"):
        assert C.read_parquet_crs(ws / f)["epsg"] == 32632, f
    s = json.loads((ws / "count" / "summary.json").read_text())
    assert s["crs"]["epsg"] == 32632 and "32632" in s["crs_note"]
    none = counted["none"]
    assert json.loads((none / "tile" / "cloud.json").read_text())["crs"] is None
    assert C.read_parquet_crs(none / "count" / "per_tree.parquet") is None
    s = json.loads((none / "count" / "summary.json").read_text())
    assert s["crs"] is None and "no coordinate reference system" in s["crs_note"]


def test_geopackage_and_geojson_read_back_with_crs_and_columns(counted):
    ws = counted["utm"]
    d = ws / "count"
    per_tree = pd.read_parquet(d / "per_tree.parquet")
    fruits = pd.read_parquet(d / "fruits.parquet")
    assert len(per_tree) == 10 and len(fruits) > 50
    assert sorted(pyogrio.list_layers(d / "count.gpkg")[:, 0]) == ["fruits", "rows", "trees"]
    for path, layer in ((d / "count.gpkg", "trees"), (d / "trees.geojson", None)):
        gdf = pyogrio.read_dataframe(path, layer=layer)
        assert gdf.crs.to_epsg() == 32632, path
        assert set(per_tree.columns) <= set(gdf.columns), path
        assert len(gdf) == len(per_tree)
        assert np.allclose(gdf.geometry.x, per_tree["x"], atol=1e-6) and np.allclose(gdf["n_fruits"], per_tree["n_fruits"])
    for path, layer in ((d / "count.gpkg", "fruits"), (d / "fruits.geojson", None)):
        gdf = pyogrio.read_dataframe(path, layer=layer)
        assert gdf.crs.to_epsg() == 32632 and len(gdf) == len(fruits) and set(fruits.columns) <= set(gdf.columns)
    rows = pyogrio.read_dataframe(d / "count.gpkg", layer="rows")
    assert rows.crs.to_epsg() == 32632 and list(rows["row"]) == [1, 2] and list(rows["trees"]) == [5, 5]
    assert list(rows.geometry.geom_type) == ["LineString"] * 2
    assert np.allclose(rows["length_m"], 4.0, atol=0.1)  # trunks 1 m apart, five per row
    assert np.allclose(rows.geometry.length, rows["length_m"])
    assert rows["fruits"].sum() == per_tree["n_fruits"].sum()


def test_without_crs_the_files_say_so(counted):
    d = counted["none"] / "count"
    gdf = pyogrio.read_dataframe(d / "count.gpkg", layer="trees")
    assert gdf.crs is None
    desc = json.loads(pyogrio.read_info(d / "count.gpkg", layer="trees")["layer_metadata"]["DESCRIPTION"])
    assert desc["crs"] is None and "no coordinate reference system" in desc["note"]
    gj = json.loads((d / "trees.geojson").read_text())
    assert gj["crs"] is None and gj["orchard_yield"]["crs"] is None  # null "crs": no CRS can be assumed


def test_gis_files_same_bytes_on_rerun(counted, tmp_path):
    from orchard_yield.io.gis import export_count

    d = counted["utm"] / "count"
    per_tree, fruits = pd.read_parquet(d / "per_tree.parquet"), pd.read_parquet(d / "fruits.parquet")
    summary = json.loads((d / "summary.json").read_text())
    export_count(tmp_path, per_tree, fruits, summary, C.read_crs(counted["utm"] / "segment" / "labeled.ply"))
    for f in ("count.gpkg", "trees.geojson", "fruits.geojson", "rows.geojson"):
        assert (tmp_path / f).read_bytes() == (d / f).read_bytes(), f


def test_local_enu_frame_matches_pycolmap_and_geojson_is_lon_lat(tmp_path):
    """The ENU CRS of a GPS-referenced reconstruction: pyproj places points where pycolmap's ENU put them;
    a GeoJSON of it is in WGS 84 degrees (RFC 7946) and comes back to the same metres."""
    pycolmap = pytest.importorskip("pycolmap")
    import pyproj

    from orchard_yield.io.gis import export_count

    lat, lon, alt = 51.5, 7.1, 100.0
    lla = np.array([[51.5005, 7.1008, 103.0], [51.4995, 7.0990, 98.0], [51.5001, 7.1001, 101.0]])
    enu = pycolmap.GPSTransform().ellipsoid_to_enu(lla, lat, lon, alt)
    rec = C.enu(lat, lon, alt)
    fwd = pyproj.Transformer.from_crs(4326, C.to_pyproj(rec), always_xy=True)
    xy = np.array([fwd.transform(p[1], p[0]) for p in lla])
    assert np.abs(xy - enu[:, :2]).max() < 0.002  # h/R: 1 mm at 55 m from an origin 100 m up
    per_tree = pd.DataFrame({"tree_id": [1, 2, 3], "row": [1, 1, 1], "x": enu[:, 0], "y": enu[:, 1], "z": enu[:, 2],
                             "n_fruits": [1, 2, 3], "yield_kg": [0.1, 0.2, 0.3]})  # fmt: skip
    fruits = pd.DataFrame({"fruit_id": [1], "tree_id": [1], "x": [0.0], "y": [0.0], "z": [0.0]})
    export_count(tmp_path, per_tree, fruits, {"by_row": []}, rec)
    gj = pyogrio.read_dataframe(tmp_path / "trees.geojson")
    assert gj.crs.to_epsg() == 4326 and abs(gj.geometry.y.iloc[0] - 51.5005) < 1e-5
    back = gj.to_crs(C.to_pyproj(rec))
    assert np.abs(back.geometry.x - per_tree["x"]).max() < 0.02  # 7 decimals of a degree: ~1 cm
    gp = pyogrio.read_dataframe(tmp_path / "count.gpkg", layer="trees")
    assert gp.crs == C.to_pyproj(rec) and np.allclose(gp.geometry.x, per_tree["x"])


def test_not_metric_reconstruction_is_said_by_count(counted):
    from orchard_yield.io.crs import read_scale

    ws = counted["not_metric"]
    assert json.loads((ws / "tile" / "cloud.json").read_text())["scale"]["metric"] is False
    assert read_scale(ws / "segment" / "labeled.ply")["metric"] is False
    assert read_scale(ws / "segment" / "labeled.laz")["metric"] is False
    s = json.loads((ws / "count" / "summary.json").read_text())
    assert s["metric"] is False and s["metric_note"] == "test: NOT metric"
    s = json.loads((counted["utm"] / "count" / "summary.json").read_text())
    assert s["metric"] is True and s["metric_note"] is None


def test_enu_crs_from_numpy_scalars():
    """GPS origins come as numpy scalars (a median of the photos' positions): the CRS must still build
    (`make demo` stopped with "Invalid projection: +lat_0=np.float64(...)")."""
    import numpy as np

    from orchard_yield.io.crs import enu

    rec = enu(np.float64(50.619000257), np.float64(6.991952631), np.float64(160.0))
    assert "50.6190003" in rec["name"] and rec.get("wkt")
