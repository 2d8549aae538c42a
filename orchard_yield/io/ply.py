"""PLY reader and writer (ASCII and binary, any property order, float/double coordinates,
uchar/ushort/float colours, arbitrary scalar label properties).

Written here rather than taken from ``plyfile``/Open3D because we need chunked streaming of
the vertex element (50 M-point clouds), exact header validation for truncated or lying files,
and Open3D's reader drops custom properties such as ``semantic``/``instance``."""

from __future__ import annotations

import os
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from orchard_yield.cloud import PointCloud, choose_offset
from orchard_yield.errors import InputError
from orchard_yield.runtime.files import atomic_path

_PLY_TYPES = {
    "char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1",
    "short": "i2", "int16": "i2", "ushort": "u2", "uint16": "u2",
    "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
    "float": "f4", "float32": "f4", "double": "f8", "float64": "f8",
}  # fmt: skip
_NP_TO_PLY = {"i1": "char", "u1": "uchar", "i2": "short", "u2": "ushort", "i4": "int", "u4": "uint",
              "f4": "float", "f8": "double"}  # fmt: skip

COLOR_NAMES = (("red", "green", "blue"), ("r", "g", "b"), ("diffuse_red", "diffuse_green", "diffuse_blue"))
_SKIP_FIELDS = {"x", "y", "z", "nx", "ny", "nz", "alpha", "normal_x", "normal_y", "normal_z"}
# other tools' names of a scanner's return intensity, read as ``intensity`` (CloudCompare writes scalar
# fields as ``scalar_<name>``; PDAL, Open3D and most scanners' own exports use ``intensity``)
# (not `reflectance`: often in dB and negative, which the network's intensity scaling would garble)
INTENSITY_ALIASES = ("scalar_Intensity", "scalar_intensity", "Intensity")


@dataclass
class _Element:
    name: str
    count: int
    props: list[tuple[str, str]]  # (name, numpy dtype code) — scalar properties
    has_list: bool


@dataclass
class PlyHeader:
    fmt: str  # "ascii", "binary_little_endian", "binary_big_endian"
    elements: list[_Element]
    header_bytes: int
    header_lines: int
    comments: list[str]

    @property
    def vertex(self) -> _Element:
        for e in self.elements:
            if e.name == "vertex":
                return e
        raise InputError("PLY file has no 'element vertex'")

    def vertex_dtype(self) -> np.dtype:
        endian = ">" if self.fmt == "binary_big_endian" else "<"
        return np.dtype([(n, endian + t) for n, t in self.vertex.props])


def read_header(path: Path) -> PlyHeader:
    try:
        with open(path, "rb") as fh:
            first = fh.readline()
            if first.strip() != b"ply":
                raise InputError(f"{path} is not a PLY file (no 'ply' magic)", "check the file or its extension")
            fmt = None
            elements: list[_Element] = []
            comments: list[str] = []
            lines = 1
            while True:
                raw = fh.readline()
                lines += 1
                if not raw:
                    raise InputError(f"{path}: PLY header has no 'end_header' (file truncated?)")
                if len(raw) > 65536 or lines > 10000:
                    raise InputError(f"{path}: PLY header is malformed (too long)")
                line = raw.decode("ascii", errors="replace").strip()
                if not line:
                    continue
                parts = line.split()
                key = parts[0]
                if key == "format":
                    if len(parts) < 2 or parts[1] not in ("ascii", "binary_little_endian", "binary_big_endian"):
                        raise InputError(f"{path}: unknown PLY format line '{line}'")
                    fmt = parts[1]
                elif key in ("comment", "obj_info"):
                    comments.append(line[len(key) :].strip())
                elif key == "element":
                    if len(parts) != 3:
                        raise InputError(f"{path}: malformed PLY element line '{line}'")
                    try:
                        count = int(parts[2])
                    except ValueError:
                        raise InputError(f"{path}: PLY element count '{parts[2]}' is not a number") from None
                    if count < 0:
                        raise InputError(f"{path}: PLY element '{parts[1]}' has a negative count")
                    elements.append(_Element(parts[1], count, [], False))
                elif key == "property":
                    if not elements:
                        raise InputError(f"{path}: PLY property before any element")
                    if len(parts) >= 2 and parts[1] == "list":
                        elements[-1].has_list = True
                        continue
                    if len(parts) != 3 or parts[1] not in _PLY_TYPES:
                        raise InputError(f"{path}: unsupported PLY property line '{line}'")
                    elements[-1].props.append((parts[2], _PLY_TYPES[parts[1]]))
                elif key == "end_header":
                    break
                else:
                    raise InputError(f"{path}: unexpected PLY header line '{line[:60]}'")
            header_bytes = fh.tell()
    except OSError as exc:
        raise InputError(f"cannot read {path}: {exc.strerror}") from None
    if fmt is None:
        raise InputError(f"{path}: PLY header has no format line")
    return PlyHeader(fmt, elements, header_bytes, lines, comments)


def _check_vertex(path: Path, hdr: PlyHeader) -> None:
    v = hdr.vertex
    names = [n for n, _ in v.props]
    for axis in ("x", "y", "z"):
        if axis not in names:
            raise InputError(f"{path}: PLY vertices have no '{axis}' property", "the cloud needs x, y and z")
    if len(set(names)) != len(names):
        raise InputError(f"{path}: PLY vertex properties repeat a name")
    if v.count == 0:
        raise InputError(f"{path} has zero points", "export the cloud again or pick another file")
    if v.has_list:
        raise InputError(f"{path}: list properties on vertices are not supported")
    if hdr.fmt != "ascii":
        before = 0
        for e in hdr.elements:
            if e.name == "vertex":
                break
            if e.has_list:
                raise InputError(f"{path}: binary PLY with list elements before the vertices is not supported")
            before += e.count * np.dtype([(n, t) for n, t in e.props]).itemsize
        need = hdr.header_bytes + before + v.count * hdr.vertex_dtype().itemsize
        size = os.path.getsize(path)
        if size < need:
            have = max(0, (size - hdr.header_bytes - before) // hdr.vertex_dtype().itemsize)
            raise InputError(
                f"{path} is truncated: its header promises {v.count} points but the file holds {have}",
                "copy the file again",
            )


def _binary_vertex_offset(hdr: PlyHeader) -> int:
    off = hdr.header_bytes
    for e in hdr.elements:
        if e.name == "vertex":
            return off
        off += e.count * np.dtype([(n, t) for n, t in e.props]).itemsize
    raise InputError("PLY file has no vertex element")


def _ascii_rows(path: Path, hdr: PlyHeader, start: int, count: int) -> np.ndarray:
    import pandas as pd

    skip = hdr.header_lines
    for e in hdr.elements:
        if e.name == "vertex":
            break
        skip += e.count
    names = [n for n, _ in hdr.vertex.props]
    try:
        df = pd.read_csv(
            path, sep=r"\s+", header=None, names=names, skiprows=skip + start, nrows=count,
            engine="c", dtype=np.float64, skip_blank_lines=True, comment=None,
        )  # fmt: skip
    except (ValueError, pd.errors.ParserError) as exc:
        raise InputError(f"{path}: malformed ASCII PLY vertex data ({str(exc).splitlines()[0][:80]})") from None
    if len(df) < count:
        raise InputError(
            f"{path} is truncated: its header promises {hdr.vertex.count} points but the file holds {start + len(df)}",
            "copy the file again",
        )
    if df.isna().to_numpy().any():
        raise InputError(f"{path}: ASCII PLY has rows with missing values")
    out = np.empty(count, dtype=np.dtype([(n, "<" + t) for n, t in hdr.vertex.props]))
    for n in names:
        out[n] = df[n].to_numpy()
    return out


def _records_to_cloud(rec: np.ndarray, offset: np.ndarray | None) -> PointCloud:
    names = rec.dtype.names or ()
    xyz = np.stack([rec["x"], rec["y"], rec["z"]], axis=1).astype(np.float64)
    rgb = None
    color_names: tuple[str, ...] = ()
    for cn in COLOR_NAMES:
        if all(c in names for c in cn):
            color_names = cn
            cols = np.stack([rec[c] for c in cn], axis=1)
            if np.issubdtype(cols.dtype, np.floating):
                finite = cols[np.isfinite(cols)]
                scale = 255.0 if (finite.size == 0 or finite.max() <= 1.0) else 1.0
                rgb = np.clip(np.rint(np.nan_to_num(cols) * scale), 0, 255).astype(np.uint8)
            elif cols.dtype.itemsize > 1 and cols.size and cols.max() > 255:
                rgb = (cols.astype(np.uint32) >> 8).astype(np.uint8)
            else:
                rgb = np.clip(cols, 0, 255).astype(np.uint8)
            break
    fields = {}
    for n in names:
        if n in _SKIP_FIELDS or n in color_names:
            continue
        fields[n] = rec[n]
    if "intensity" not in fields:
        alias = next((a for a in INTENSITY_ALIASES if a in fields), None)
        if alias is not None:
            fields = {("intensity" if k == alias else k): v for k, v in fields.items()}
    if offset is None:
        finite = xyz[np.all(np.isfinite(xyz), axis=1)]
        offset = choose_offset(finite)
    return PointCloud(xyz - offset, offset, rgb, fields)


def ply_point_count(path: str | os.PathLike) -> int:
    path = Path(path)
    hdr = read_header(path)
    _check_vertex(path, hdr)
    return hdr.vertex.count


def iter_ply(
    path: str | os.PathLike, chunk_points: int = 2_000_000, offset: np.ndarray | None = None
) -> Iterator[PointCloud]:
    """Stream a PLY's vertices in chunks; every chunk shares one offset (from the first chunk)."""
    path = Path(path)
    hdr = read_header(path)
    _check_vertex(path, hdr)
    n = hdr.vertex.count
    if hdr.fmt == "ascii":
        for start in range(0, n, chunk_points):
            rec = _ascii_rows(path, hdr, start, min(chunk_points, n - start))
            cloud = _records_to_cloud(rec, offset)
            offset = cloud.offset
            yield cloud
        return
    dt = hdr.vertex_dtype()
    mm = np.memmap(path, dtype=dt, mode="r", offset=_binary_vertex_offset(hdr), shape=(n,))
    for start in range(0, n, chunk_points):
        rec = np.array(mm[start : start + chunk_points])
        if dt.byteorder == ">" or any(dt[f].byteorder == ">" for f in dt.names):
            rec = rec.astype(rec.dtype.newbyteorder("="))
        cloud = _records_to_cloud(rec, offset)
        offset = cloud.offset
        yield cloud
    del mm


def read_ply(path: str | os.PathLike) -> PointCloud:
    """Read a whole PLY file (point order preserved)."""
    chunks = list(iter_ply(path, chunk_points=1 << 62))
    return chunks[0]


def write_ply(
    path: str | os.PathLike,
    cloud: PointCloud,
    binary: bool = True,
    coord_dtype: str = "f8",
    field_dtypes: dict[str, str] | None = None,
    fields: list[str] | None = None,
    comments: list[str] | None = None,
    crs: dict | None = None,
    scale: dict | None = None,
) -> None:
    """Write ``cloud`` atomically as PLY with absolute coordinates (``crs``: a ``comment crs_wkt`` line).

    ``coord_dtype`` "f8" (double, keeps UTM to sub-mm) or "f4"; ``field_dtypes`` overrides the
    dtype of named fields (HOPS stores labels as double); ``fields`` selects and orders fields."""
    path = Path(path)
    n = len(cloud)
    names = list(cloud.fields) if fields is None else list(fields)
    field_dtypes = field_dtypes or {}
    desc: list[tuple[str, str]] = [("x", coord_dtype), ("y", coord_dtype), ("z", coord_dtype)]
    if cloud.rgb is not None:
        desc += [("red", "u1"), ("green", "u1"), ("blue", "u1")]
    for k in names:
        if k not in cloud.fields:
            raise InputError(f"cannot write field '{k}': the cloud has no such field")
        default = "i4" if np.issubdtype(cloud.fields[k].dtype, np.integer) else "f4"
        desc.append((k, field_dtypes.get(k, default)))
    dt = np.dtype([(a, "<" + t) for a, t in desc])
    rec = np.empty(n, dtype=dt)
    absolute = cloud.absolute
    rec["x"], rec["y"], rec["z"] = absolute[:, 0], absolute[:, 1], absolute[:, 2]
    if cloud.rgb is not None:
        rec["red"], rec["green"], rec["blue"] = cloud.rgb[:, 0], cloud.rgb[:, 1], cloud.rgb[:, 2]
    for k in names:
        rec[k] = cloud.fields[k]
    lines = ["ply", f"format {'binary_little_endian' if binary else 'ascii'} 1.0"]
    from orchard_yield.io.crs import ply_comments, scale_ply_comments

    lines += [f"comment {c}" for c in (comments or []) + ply_comments(crs) + scale_ply_comments(scale)]
    lines.append(f"element vertex {n}")
    lines += [f"property {_NP_TO_PLY[t]} {a}" for a, t in desc]
    lines.append("end_header")
    header = ("\n".join(lines) + "\n").encode("ascii")
    with atomic_path(path, suffix=".ply") as tmp:
        with open(tmp, "wb") as fh:
            fh.write(header)
            if binary:
                rec.tofile(fh)
            else:
                fmts = []
                for _, t in desc:
                    fmts.append("%.6f" if t == "f4" else "%.10g" if t == "f8" else "%d")
                if coord_dtype == "f8":
                    fmts[0] = fmts[1] = fmts[2] = "%.4f"
                cols = np.column_stack([rec[a].astype(np.float64) for a, _ in desc]) if n else np.zeros((0, len(desc)))
                np.savetxt(fh, cols, fmt=fmts)
