"""LAS/LAZ reading and writing through laspy (+ lazrs for compression).

Label fields are stored as 32-bit extra bytes; the LAS classification is filled from the
``semantic`` field when present."""

from __future__ import annotations

import os
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from orchard_yield.cloud import PointCloud
from orchard_yield.errors import InputError
from orchard_yield.labels import LAS_CLASSIFICATION
from orchard_yield.runtime.files import atomic_path

_STANDARD = {
    "X", "Y", "Z", "x", "y", "z", "red", "green", "blue", "intensity", "return_number",
    "number_of_returns", "scan_direction_flag", "edge_of_flight_line", "synthetic", "key_point",
    "withheld", "overlap", "scanner_channel", "scan_angle_rank", "scan_angle", "user_data",
    "point_source_id", "gps_time", "nir", "bit_fields", "classification_flags", "raw_classification",
    "classification",
}  # fmt: skip


def _laspy():
    import laspy

    return laspy


def _wrap(path: Path, exc: Exception) -> InputError:
    msg = str(exc).splitlines()[0][:120] if str(exc) else type(exc).__name__
    return InputError(f"{path} is not a readable LAS/LAZ file ({msg})", "copy the file again or export it anew")


def _check_header_bounds(path: Path) -> None:
    """Refuse headers whose VLR/EVLR tables cannot fit in the file before laspy reads them: laspy trusts
    the counts, and a damaged EVLR count (a billion records) makes it allocate until memory runs out."""
    import struct

    size = path.stat().st_size
    with open(path, "rb") as fh:
        raw = fh.read(255)

    def bad(what: str) -> InputError:
        return InputError(f"{path} is not a readable LAS/LAZ file (damaged header: {what})",
                          "copy the file again or export it anew")  # fmt: skip

    if len(raw) < 227 or raw[:4] != b"LASF":
        raise bad("too short or no 'LASF' signature")
    minor = raw[25]
    (hsize,) = struct.unpack_from("<H", raw, 94)
    offset, n_vlr = struct.unpack_from("<II", raw, 96)
    if not hsize <= offset <= size:
        raise bad(f"point data offset {offset} outside the {size}-byte file")
    if n_vlr * 54 > offset - hsize:
        raise bad(f"{n_vlr} VLRs cannot fit before the point data")
    if minor >= 4 and len(raw) >= 247:
        start, n_evlr = struct.unpack_from("<QI", raw, 235)
        if n_evlr and (start < offset or start + 60 * n_evlr > size):
            raise bad(f"{n_evlr} extended VLRs cannot fit in the file")


def las_point_count(path: str | os.PathLike) -> int:
    path = Path(path)
    laspy = _laspy()
    _check_header_bounds(path)
    try:
        with laspy.open(path) as reader:
            n = int(reader.header.point_count)
            start = int(reader.header.offset_to_point_data)
            laz = _laszip_vlr(reader.header) if reader.header.are_points_compressed else None
            rec_len = int(reader.header.point_format.size)
    except Exception as exc:  # laspy raises many exception types for corrupt files
        raise _wrap(path, exc) from None
    if n == 0:
        raise InputError(f"{path} has zero points", "export the cloud again or pick another file")
    if laz is not None:
        compressor, chunk_size, item_bytes = laz
        # lazrs allocates chunk_size × record size and the chunk table unchecked: a damaged VLR
        # aborts the process on a failed allocation, so refuse impossible values here
        if item_bytes != rec_len or (chunk_size != 0xFFFFFFFF and chunk_size > max(n, 1_000_000)):
            raise InputError(f"{path} is not a readable LAZ file (damaged laszip VLR)",
                             "copy the file again or export it anew")  # fmt: skip
        if compressor in (2, 3):
            _check_chunk_table(path, start, n)
    return n


def _laszip_vlr(header) -> tuple[int, int, int] | None:
    """(compressor, chunk size, sum of item sizes) from the laszip VLR; compressor 2, 3: chunked,
    with a chunk table; 1: point-wise, none. None when the VLR is missing (laspy then fails)."""
    import struct

    for v in header.vlrs:
        if getattr(v, "user_id", "") == "laszip encoded" and getattr(v, "record_id", 0) == 22204:
            data = bytes(getattr(v, "record_data", b"") or b"")
            if len(data) < 34:
                return (-1, 0xFFFFFFFF, -1)
            compressor = struct.unpack_from("<H", data, 0)[0]
            chunk_size = struct.unpack_from("<I", data, 12)[0]
            n_items = struct.unpack_from("<H", data, 32)[0]
            if len(data) < 34 + 6 * n_items:
                return (compressor, chunk_size, -1)
            sizes = sum(struct.unpack_from("<H", data, 34 + 6 * k + 2)[0] for k in range(n_items))
            return compressor, chunk_size, sizes
    return None


def _check_chunk_table(path: Path, start: int, n_points: int) -> None:
    """Refuse a LAZ chunk table whose size is impossible for the file: lazrs allocates it unchecked
    and a damaged count (billions of chunks) aborts the whole process on a failed allocation."""
    import struct

    size = path.stat().st_size
    bad = InputError(f"{path} is not a readable LAZ file (damaged chunk table)", "copy the file again or export it anew")
    with open(path, "rb") as fh:
        fh.seek(start)
        raw = fh.read(8)
        if len(raw) < 8:
            raise bad
        (pos,) = struct.unpack("<q", raw)
        if pos == -1:  # written by a streaming compressor: the real position is in the last 8 bytes
            fh.seek(max(0, size - 8))
            (pos,) = struct.unpack("<q", fh.read(8).rjust(8, b"\0"))
        if pos < start + 8 or pos + 8 > size:
            raise bad
        fh.seek(pos)
        version, chunks = struct.unpack("<II", fh.read(8))
        if version != 0 or chunks > max(1, n_points) or chunks > size - pos:
            raise bad


def las_fields(point_format) -> tuple[list[tuple[str, str, int | None]], list[str]]:
    """The fields a LAS/LAZ point format yields, decided once per file (every chunk has the same ones):
    ([(field name, LAS dimension, component or None)], [names of float fields]).

    Extra bytes become fields; an array extra byte (e.g. ``normal`` of 3 floats) becomes ``normal_0`` …;
    scaled extra bytes and integers that may not fit int32 (uint32, 64-bit) are float fields. The ASPRS
    ``intensity`` (uint16, in every point format) is always a field, also when all zero (a scanner that
    wrote none: nn.preprocess treats an all-zero intensity as absent). The ASPRS ``classification`` is a
    field whenever there is no ``semantic`` extra byte, also when all zero."""
    layout: list[tuple[str, str, int | None]] = []
    floats: list[str] = []
    extra = [d for d in point_format.extra_dimension_names if d not in _STANDARD]
    for name in extra:
        dim = point_format.dimension_by_name(name)
        comps = int(getattr(dim, "num_elements", 1) or 1)
        dt = np.dtype(dim.dtype).base if dim.dtype is not None else np.dtype("u1")
        is_float = (dt.kind == "f" or getattr(dim, "is_scaled", False)
                    or (dt.kind in "iu" and (dt.itemsize > 4 or dt == np.uint32)))  # fmt: skip
        for k in range(comps) if comps > 1 else [None]:
            fname = name if k is None else f"{name}_{k}"
            layout.append((fname, name, k))
            if is_float:
                floats.append(fname)
    if "intensity" in set(point_format.dimension_names):
        layout.append(("intensity", "intensity", None))
    if "semantic" not in extra and "classification" in set(point_format.dimension_names):
        layout.append(("classification", "classification", None))
    return layout, floats


def check_scales(path: Path, header) -> None:
    """Scales and offsets must be finite and scales non-zero (a zero scale puts every point at the offset)."""
    sc, off = np.asarray(header.scales, float), np.asarray(header.offsets, float)
    if not (np.all(np.isfinite(sc)) and np.all(sc != 0) and np.all(np.isfinite(off))):
        raise InputError(f"{path} has unusable coordinate scales {sc.tolist()} / offsets {off.tolist()} in its header",
                         "export the cloud again")  # fmt: skip


def _points_to_cloud(points, offset: np.ndarray, layout: list[tuple[str, str, int | None]], has_rgb: bool) -> PointCloud:
    xyz = np.stack([np.asarray(points.x), np.asarray(points.y), np.asarray(points.z)], axis=1)
    rgb = None
    if has_rgb:
        cols = np.stack([np.asarray(points.red), np.asarray(points.green), np.asarray(points.blue)], axis=1)
        if cols.size and cols.max() > 255:
            cols = cols >> 8
        rgb = cols.astype(np.uint8)
    fields = {}
    for name, dim, k in layout:
        arr = np.asarray(points[dim])
        fields[name] = arr if k is None else arr[:, k]
    return PointCloud(xyz - offset, offset, rgb, fields)


def iter_las(path: str | os.PathLike, chunk_points: int = 2_000_000) -> Iterator[PointCloud]:
    """Stream a LAS/LAZ file in chunks (laspy's chunk iterator; LAZ decompressed by lazrs)."""
    path = Path(path)
    laspy = _laspy()
    las_point_count(path)
    backend = None
    if path.suffix.lower() == ".laz" and laspy.LazBackend.LazrsParallel.is_available():
        backend = laspy.LazBackend.LazrsParallel  # decompress chunks on all cores
    try:
        with laspy.open(path, laz_backend=backend) as reader:
            hdr = reader.header
            check_scales(path, hdr)
            offset = np.where(np.abs(hdr.mins) > 1000.0, np.floor(hdr.mins), 0.0).astype(np.float64)
            dims = set(hdr.point_format.dimension_names)
            has_rgb = {"red", "green", "blue"} <= dims
            layout, _ = las_fields(hdr.point_format)
            seen = 0
            for points in reader.chunk_iterator(chunk_points):
                seen += len(points)
                yield _points_to_cloud(points, offset, layout, has_rgb)
    except InputError:
        raise
    except Exception as exc:
        raise _wrap(path, exc) from None
    if seen != hdr.point_count:
        raise InputError(
            f"{path} is truncated: its header promises {hdr.point_count} points but the file holds {seen}",
            "copy the file again",
        )


def read_las(path: str | os.PathLike) -> PointCloud:
    chunks = list(iter_las(path, chunk_points=50_000_000))
    return chunks[0] if len(chunks) == 1 else PointCloud.concatenate(chunks)


def make_header(lo: np.ndarray, hi: np.ndarray, extras: list[tuple[str, type]], crs: dict | None = None,
                scale: dict | None = None):
    """The LAS 1.4 point format 7 header of every LAS/LAZ orchard-yield writes: offsets at the floor of
    ``lo``, 0.1 mm scale (1 mm when the span would overflow int32), ``extras`` as extra bytes, the CRS as
    a WKT VLR, a fixed creation date (same inputs, same bytes)."""
    import datetime

    laspy = _laspy()
    header = laspy.LasHeader(point_format=7, version="1.4")
    header.offsets = np.floor(np.asarray(lo, np.float64))
    header.scales = np.array([0.0001, 0.0001, 0.0001])  # 0.1 mm
    if np.any((np.asarray(hi, np.float64) - header.offsets) / header.scales > 2**31 - 1):
        header.scales = np.array([0.001, 0.001, 0.001])
    header.creation_date = datetime.date(2000, 1, 1)
    if extras:
        header.add_extra_dims([laspy.ExtraBytesParams(name=name, type=dt) for name, dt in extras])
    from orchard_yield.io.crs import add_scale_to_las_header, add_to_las_header

    add_to_las_header(header, crs)
    add_scale_to_las_header(header, scale)
    return header


def _las_intensity(values: np.ndarray) -> np.ndarray:
    """An ``intensity`` field as the LAS uint16 dimension: integers clipped to 0..65535; floats in
    0..1 (synth, many PLY exports) scaled by 65535, larger floats rounded as counts."""
    a = np.asarray(values)
    if a.dtype.kind == "f":
        a = np.where(np.isfinite(a), a, 0.0)
        if a.size and float(a.max()) <= 1.0:
            a = a * 65535.0
        a = np.rint(a)
    return np.clip(a, 0, 65535).astype(np.uint16)


def write_las(path: str | os.PathLike, cloud: PointCloud, chunk_points: int = 2_000_000, crs: dict | None = None,
              scale: dict | None = None) -> None:  # fmt: skip
    """Write ``cloud`` atomically as LAS or LAZ (by extension), absolute coordinates at 0.1 mm, ``crs``
    (an ``io.crs`` record) as a WKT VLR, ``scale`` (is it metric?) as an orchard_yield VLR."""
    laspy = _laspy()
    path = Path(path)
    compress = path.suffix.lower() == ".laz"
    absolute = cloud.absolute
    if len(cloud):
        lo, hi = absolute.min(axis=0), absolute.max(axis=0)
    else:
        lo = hi = cloud.offset
    standard = ("classification", "intensity")  # LAS dimensions of their own, not extra bytes
    extras = [(name, np.int32 if np.issubdtype(arr.dtype, np.integer) else arr.dtype.type)
              for name, arr in cloud.fields.items() if name not in standard]  # fmt: skip
    inten = _las_intensity(cloud.fields["intensity"]) if "intensity" in cloud.fields else None
    header = make_header(lo, hi, extras, crs, scale)
    sem = cloud.fields.get("semantic")
    with atomic_path(path, suffix=path.suffix) as tmp:
        with laspy.open(tmp, mode="w", header=header, do_compress=compress) as writer:
            for s in range(0, max(len(cloud), 1), chunk_points):
                e = min(len(cloud), s + chunk_points)
                rec = laspy.ScaleAwarePointRecord.zeros(e - s, header=header)
                rec.x, rec.y, rec.z = absolute[s:e, 0], absolute[s:e, 1], absolute[s:e, 2]
                if cloud.rgb is not None:
                    c = cloud.rgb[s:e].astype(np.uint16) * 257
                    rec.red, rec.green, rec.blue = c[:, 0], c[:, 1], c[:, 2]
                for name, arr in cloud.fields.items():
                    if name in standard:
                        continue
                    rec[name] = arr[s:e]
                if inten is not None:
                    rec.intensity = inten[s:e]
                if sem is not None:
                    lut = np.ones(max(int(sem.max(initial=0)) + 1, 6), dtype=np.uint8)
                    for k, v in LAS_CLASSIFICATION.items():
                        lut[k] = v
                    rec.classification = lut[np.clip(sem[s:e], 0, len(lut) - 1)]
                elif "classification" in cloud.fields:
                    rec.classification = np.clip(cloud.fields["classification"][s:e], 0, 255).astype(np.uint8)
                if e > s:
                    writer.write_points(rec)
