"""GIS files of the count results: GeoPackage (one file, layers ``trees``, ``fruits``, ``rows``) and GeoJSON
(one file per layer), written through geopandas + pyogrio (GDAL), and Parquet tables carrying the CRS.

Trees and fruits are 2D points (their ``z`` stays a column, every per-tree/per-fruit column is an
attribute); rows are lines through their trees in order along the row. The CRS is the input cloud's
(``io.crs`` record); a compound CRS (e.g. UTM + a height datum) gives its horizontal part. GeoJSON keeps
a CRS with an EPSG code as GDAL writes it (a ``crs`` member); a custom CRS (a local ENU frame) is written
in WGS 84 longitude/latitude (RFC 7946), which every GIS places. Without a CRS the files say so: the
GeoPackage layers' description and the GeoJSON ``orchard_yield`` member carry ``"crs": null`` and a note."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from orchard_yield.io.crs import horizontal, parquet_metadata
from orchard_yield.runtime.files import atomic_path

NO_CRS_NOTE = ("no coordinate reference system is known for the input cloud: coordinates are local "
               "metres, a GIS cannot place them on a map")  # fmt: skip
LAYERS = ("trees", "fruits", "rows")


def _fixed_gdal_date() -> None:
    """GeoPackage records a last-change time in gpkg_contents: fixed, so that same inputs give same bytes."""
    import pyogrio

    pyogrio.set_gdal_config_options({"OGR_CURRENT_DATE": "2000-01-01T00:00:00.000Z"})


def write_parquet(df, path: Path, crs: dict[str, Any] | None) -> None:
    """Atomic Parquet whose schema metadata records the CRS (``orchard_yield:crs``; JSON null when none)."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    table = pa.Table.from_pandas(df, preserve_index=False)
    table = table.replace_schema_metadata({**(table.schema.metadata or {}), **parquet_metadata(crs)})
    with atomic_path(path) as tmp:
        pq.write_table(table, tmp)


def _points(df, crs_h):
    import geopandas as gpd

    cols = df.copy()
    for c in cols.columns:  # GDAL fields: plain bool / int64 / float64 / str
        if cols[c].dtype == bool:
            cols[c] = cols[c].astype("int32")
    return gpd.GeoDataFrame(cols, geometry=gpd.points_from_xy(df["x"], df["y"]), crs=crs_h)


def row_lines(per_tree, by_row: list[dict[str, Any]], crs_h):
    """One line per row with ≥ 2 trees: through its trees sorted along the row direction (from
    ``summary.json`` ``by_row``, else the trees' principal axis); the row's totals as attributes."""
    import geopandas as gpd
    from shapely import LineString

    info = {int(r["row"]): r for r in by_row}
    recs, geoms = [], []
    for r, g in per_tree[per_tree["row"] > 0].groupby("row", sort=True):
        xy = g[["x", "y"]].to_numpy(float)
        xy = xy[np.all(np.isfinite(xy), axis=1)]
        if len(xy) < 2:
            continue
        row = info.get(int(r), {})
        d = row.get("direction")
        if d is None or any(v is None for v in d):
            c = xy - xy.mean(axis=0)
            d = np.linalg.svd(c, full_matrices=False)[2][0]
        xy = xy[np.argsort(xy @ np.asarray(d, float), kind="stable")]
        line = LineString(xy)
        geoms.append(line)
        recs.append({"row": int(r), "trees": int(len(g)), "fruits": int(g["n_fruits"].sum()),
                     "yield_kg": float(g["yield_kg"].sum()), "length_m": float(line.length),
                     "yield_kg_calibrated": row.get("yield_kg_calibrated"),
                     "fruits_calibrated": row.get("fruits_calibrated")})  # fmt: skip
    import pandas as pd

    cols = ["row", "trees", "fruits", "yield_kg", "length_m", "yield_kg_calibrated", "fruits_calibrated"]
    df = pd.DataFrame(recs, columns=cols).astype({"yield_kg_calibrated": float, "fruits_calibrated": float})
    return gpd.GeoDataFrame(df, geometry=gpd.GeoSeries(geoms, crs=crs_h), crs=crs_h)


def _write(gdf, path: Path, layer: str, driver: str, options: dict[str, str]) -> None:
    import warnings

    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=".*'crs' was not provided")  # on purpose: said in the file
        # GDAL's own notes while a write fails (e.g. a half-written GeoPackage on a full disk): the error says it
        warnings.filterwarnings("ignore", category=RuntimeWarning, module=r"pyogrio\.")
        try:
            gdf.to_file(path, layer=layer, driver=driver, engine="pyogrio", layer_options=options)
        except Exception as exc:  # GDAL reports a full disk as its own error types: make it the OSError it is
            import errno
            import shutil

            msg = str(exc).lower()
            if "disk is full" in msg or "no space" in msg or shutil.disk_usage(path.parent).free < (1 << 20):
                raise OSError(errno.ENOSPC, "No space left on device", str(path)) from None
            raise


def export_count(d: Path, per_tree, fruits, summary: dict[str, Any], crs: dict[str, Any] | None) -> dict[str, Path]:
    """``d/count.gpkg`` (layers trees, fruits, rows) and ``d/{trees,fruits,rows}.geojson``; returns the paths.
    ``per_tree`` may be None (count without --per-tree): then only fruits."""
    crs_h = horizontal(crs)
    layers: dict[str, Any] = {"fruits": _points(fruits, crs_h)}
    if per_tree is not None:
        layers = {"trees": _points(per_tree, crs_h), **layers, "rows": row_lines(per_tree, summary["by_row"], crs_h)}
    note = {"crs": None if crs is None else {k: crs[k] for k in ("name", "epsg", "source")}}
    if crs is None:
        note["note"] = NO_CRS_NOTE
    outs: dict[str, Path] = {}
    gpkg = d / "count.gpkg"
    _fixed_gdal_date()
    with atomic_path(gpkg, suffix=".gpkg") as tmp:
        tmp.unlink()  # GDAL creates the file itself
        for name in LAYERS:
            if name in layers:
                _write(layers[name], tmp, name, "GPKG", {"DESCRIPTION": json.dumps(note)})
    outs["gpkg"] = gpkg
    to_wgs84 = crs_h is not None and crs_h.to_epsg(min_confidence=90) is None
    for name in LAYERS:
        if name not in layers:
            (d / f"{name}.geojson").unlink(missing_ok=True)
            continue
        gdf = layers[name].to_crs(4326) if to_wgs84 else layers[name]
        member = {**note, "written_in": "WGS 84 longitude/latitude (RFC 7946)" if to_wgs84 else
                  ("the input CRS" if crs is not None else "local coordinates")}  # fmt: skip
        p = d / f"{name}.geojson"
        with atomic_path(p, suffix=".geojson") as tmp:
            tmp.unlink()
            top: dict[str, Any] = {"orchard_yield": member}
            if crs is None:
                top["crs"] = None  # GeoJSON 2008: a null "crs" means no CRS can be assumed (not WGS 84)
            opts: dict[str, str] = {"FOREIGN_MEMBERS_COLLECTION": json.dumps(top)}
            if to_wgs84:
                opts["RFC7946"] = "YES"
            _write(gdf, tmp, name, "GeoJSON", opts)
        outs[f"{name}_geojson"] = p
    return outs
