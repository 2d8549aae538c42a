"""Coordinate reference systems: read from LAS/LAZ (WKT VLR or GeoTIFF keys, through laspy + pyproj) and
PLY (a ``comment crs_wkt`` line), carried through the workspace as a small JSON record, written back
into LAS/LAZ, PLY and Parquet outputs.

A record is ``{"wkt": WKT2 (one line), "name": ..., "epsg": int | None, "source": where it came from}``;
``None`` means "no CRS known" (local coordinates), which every output says in its own way."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

PLY_KEY = "orchard_yield_crs"  # our PLY files: one header line `comment orchard_yield_crs {record as JSON}`
SCALE_KEY = "orchard_yield_scale"  # PLY comment / LAS VLR user id: {"metric": bool, "method", "note"} JSON
PARQUET_KEY = b"orchard_yield:crs"  # Parquet schema metadata: the record as JSON ("null" when unknown)


def _pyproj():
    import pyproj

    return pyproj


def record(crs, source: str) -> dict[str, Any] | None:
    """The JSON record of a ``pyproj.CRS`` (None stays None)."""
    if crs is None:
        return None
    epsg = crs.to_epsg(min_confidence=90)
    return {"wkt": crs.to_wkt(), "name": crs.name, "epsg": None if epsg is None else int(epsg), "source": source}


def to_pyproj(rec: dict[str, Any] | None):
    """The ``pyproj.CRS`` of a record, or None."""
    return None if not rec else _pyproj().CRS.from_wkt(rec["wkt"])


def horizontal(rec: dict[str, Any] | None):
    """The horizontal part of a record's CRS (a compound UTM + height CRS → its UTM part), for 2D GIS files."""
    crs = to_pyproj(rec)
    if crs is not None and crs.is_compound:
        crs = next((c for c in crs.sub_crs_list if not c.is_vertical), crs)
    return crs


def las_header_crs(header, path: str | os.PathLike = "") -> dict[str, Any] | None:
    """The CRS of a laspy header: WKT VLR preferred, else GeoTIFF keys; None when absent or empty.

    A CRS VLR that pyproj cannot parse is treated as absent (laspy's own rule) — the data are still usable."""
    from laspy.vlrs.known import GeoKeyDirectoryVlr, WktCoordinateSystemVlr

    vlrs = list(header.vlrs) + list(header.evlrs or [])
    kinds = {type(v) for v in vlrs}
    if not kinds & {GeoKeyDirectoryVlr, WktCoordinateSystemVlr}:
        return None
    _pyproj()  # a missing pyproj is an installation fault, not "no CRS"
    try:
        crs = header.parse_crs()
    except Exception:  # pyproj raises CRSError and others for damaged WKT / keys
        return None
    if crs is None:
        return None
    wkt_ok = any(isinstance(v, WktCoordinateSystemVlr) and (v.string or "").strip() for v in vlrs)
    return record(crs, "LAS WKT VLR" if wkt_ok else "LAS GeoTIFF keys")


def ply_comment_crs(comments: list[str]) -> dict[str, Any] | None:
    import json

    for c in comments:
        if c.startswith(PLY_KEY + " "):
            try:
                rec = json.loads(c[len(PLY_KEY) + 1 :])
                got = record(_pyproj().CRS.from_wkt(rec["wkt"]), rec.get("source") or "PLY comment")
                return {**got, "name": rec.get("name") or got["name"]}
            except Exception:  # a damaged comment: no CRS rather than no cloud
                return None
    return None


def ply_comments(rec: dict[str, Any] | None) -> list[str]:
    """Header comment lines that carry ``rec`` in a PLY (none without a CRS). PLY headers are ASCII
    lines and WKT2 has '°': the record is written as JSON (non-ASCII escaped), its source kept."""
    import json

    return [f"{PLY_KEY} {json.dumps(rec, sort_keys=True)}"] if rec else []


def read_crs(path: str | os.PathLike) -> dict[str, Any] | None:
    """The CRS recorded in a cloud file's header (LAS/LAZ VLRs, our PLY comment), or None."""
    path = Path(path)
    ext = path.suffix.lower()
    if ext in (".las", ".laz"):
        import laspy

        with laspy.open(path) as r:
            return las_header_crs(r.header, path)
    if ext == ".ply":
        from orchard_yield.io.ply import read_header

        return ply_comment_crs(read_header(path).comments)
    return None


def add_to_las_header(header, rec: dict[str, Any] | None) -> None:
    """Write ``rec`` into a laspy header (WKT VLR for point formats ≥ 6); nothing without a CRS."""
    crs = to_pyproj(rec)
    if crs is not None:
        header.add_crs(crs)


def parquet_metadata(rec: dict[str, Any] | None) -> dict[bytes, bytes]:
    import json

    return {PARQUET_KEY: json.dumps(rec, sort_keys=True).encode()}


def read_parquet_crs(path: str | os.PathLike) -> dict[str, Any] | None:
    """The CRS record of a Parquet table written by orchard-yield (None when none or not recorded)."""
    import json

    import pyarrow.parquet as pq

    meta = pq.read_schema(path).metadata or {}
    raw = meta.get(PARQUET_KEY)
    return None if raw is None else json.loads(raw)


def utm(zone: int, hemisphere: str) -> dict[str, Any]:
    """WGS 84 / UTM zone (EPSG 326zz north, 327zz south): what EXIF GPS → UTM gives."""
    crs = _pyproj().CRS.from_epsg((32600 if hemisphere.upper() == "N" else 32700) + int(zone))
    return record(crs, f"reconstruct: GPS → UTM zone {int(zone)}{hemisphere.upper()}")


def enu(lat: float, lon: float, alt: float) -> dict[str, Any]:
    """A local east-north-up frame at (lat, lon) as a CRS a GIS can place: the ellipsoidal orthographic
    projection on WGS 84 (EPSG method 9840) gives the tangent plane's east/north of points on the
    ellipsoid; ENU east/north of a point at ellipsoidal height h are larger by h/R (measured: 0.9 mm at
    55 m from an origin 100 m up; 3 cm at 200 m for an orchard 1000 m up); z is metres up from ``alt``."""
    lat, lon, alt = float(lat), float(lon), float(alt)  # numpy scalars' repr is "np.float64(...)"
    crs = _pyproj().CRS.from_proj4(f"+proj=ortho +lat_0={lat!r} +lon_0={lon!r} +x_0=0 +y_0=0 +ellps=WGS84 "
                                   "+units=m +no_defs +type=crs")  # fmt: skip
    rec = record(crs, f"reconstruct: GPS → local ENU at {lat:.7f}, {lon:.7f}, {alt:.2f} m")
    rec["name"] = f"local ENU (orthographic) at {lat:.7f}, {lon:.7f}; z above {alt:.2f} m ellipsoidal"
    return rec


def describe(rec: dict[str, Any] | None) -> str:
    if not rec:
        return "no CRS (local coordinates)"
    return f"EPSG:{rec['epsg']} {rec['name']}" if rec.get("epsg") else rec["name"]


# ----------------------------------------------------------------------------- scale ("is this metric?")
# A reconstruction without a trusted scale is not metric; LiDAR clouds carry no record (metric by nature).
def scale_ply_comments(scale: dict[str, Any] | None) -> list[str]:
    import json

    return [f"{SCALE_KEY} {json.dumps(scale, sort_keys=True)}"] if scale else []


def ply_comment_scale(comments: list[str]) -> dict[str, Any] | None:
    import json

    for c in comments:
        if c.startswith(SCALE_KEY + " "):
            try:
                rec = json.loads(c[len(SCALE_KEY) + 1 :])
                return rec if isinstance(rec, dict) and isinstance(rec.get("metric"), bool) else None
            except ValueError:
                return None
    return None


def add_scale_to_las_header(header, scale: dict[str, Any] | None) -> None:
    import json

    if scale:
        from laspy import VLR

        header.vlrs.append(VLR(user_id="orchard_yield", record_id=1, description=SCALE_KEY,
                               record_data=json.dumps(scale, sort_keys=True).encode()))  # fmt: skip


def read_scale(path: str | os.PathLike) -> dict[str, Any] | None:
    """The scale record of a cloud written by orchard-yield (None: no record, e.g. a laser scan)."""
    import json

    path = Path(path)
    ext = path.suffix.lower()
    if ext == ".ply":
        from orchard_yield.io.ply import read_header

        return ply_comment_scale(read_header(path).comments)
    if ext in (".las", ".laz"):
        import laspy

        with laspy.open(path) as r:
            for v in r.header.vlrs:
                if getattr(v, "user_id", "") == "orchard_yield" and getattr(v, "record_id", 0) == 1:
                    try:
                        rec = json.loads(bytes(v.record_data))
                    except ValueError:
                        return None
                    return rec if isinstance(rec, dict) and isinstance(rec.get("metric"), bool) else None
    return None
