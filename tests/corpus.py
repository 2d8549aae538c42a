"""Builders of malformed inputs for the reliability tests (generated at test time; no binary junk in git).

Each builder writes one damaged file into ``d`` and returns its path. ``CLOUD_CASES`` maps a case name to
(builder, text the one-line error must contain); every case must make ``orchard-yield tile`` exit 2."""

from __future__ import annotations

import struct
from collections.abc import Callable
from pathlib import Path

import numpy as np

from orchard_yield.cloud import PointCloud
from orchard_yield.io import write_cloud


def small_cloud(n: int = 2000, seed: int = 0) -> PointCloud:
    rng = np.random.default_rng(seed)
    xyz = rng.random((n, 3)) * [6.0, 4.0, 3.0] + [361234.0, 5621987.0, 112.0]
    return PointCloud.from_absolute(xyz, rng.integers(0, 256, (n, 3)).astype(np.uint8),
                                    {"semantic": rng.integers(0, 6, n)})  # fmt: skip


def _ply_bytes(d: Path, binary: bool = True, n: int = 2000) -> bytes:
    p = d / f".valid_{int(binary)}_{n}.ply"
    if not p.exists():
        write_cloud(p, small_cloud(n), binary=binary)
    return p.read_bytes()


def _split_header(raw: bytes) -> tuple[bytes, bytes]:
    i = raw.index(b"end_header\n") + len(b"end_header\n")
    return raw[:i], raw[i:]


# ----------------------------------------------------------------------------- PLY
def ply_truncated_header(d: Path) -> Path:
    head, _ = _split_header(_ply_bytes(d))
    p = d / "truncated_header.ply"
    p.write_bytes(head[: len(head) // 2])  # cut inside the header: no end_header, no data
    return p


def ply_truncated_data(d: Path) -> Path:
    raw = _ply_bytes(d)
    p = d / "truncated_data.ply"
    p.write_bytes(raw[: len(raw) * 2 // 3])  # a half-copied file from an SD card
    return p


def _edited_header(d: Path, name: str, old: bytes, new: bytes, binary: bool = True) -> Path:
    """A valid PLY whose header line ``old`` was replaced by ``new`` (the body left as it was)."""
    head, body = _split_header(_ply_bytes(d, binary=binary))
    p = d / name
    p.write_bytes(head.replace(old, new) + body)
    return p


def ply_lying_count(d: Path) -> Path:
    return _edited_header(d, "lying_count.ply", b"element vertex 2000", b"element vertex 9000000")


def ply_lying_type(d: Path) -> Path:
    return _edited_header(d, "lying_type.ply", b"property double x", b"property blob x")


def ply_lying_count_ascii(d: Path) -> Path:
    return _edited_header(d, "lying_count_ascii.ply", b"element vertex 2000", b"element vertex 2500", binary=False)


def ply_negative_count(d: Path) -> Path:
    return _edited_header(d, "negative_count.ply", b"element vertex 2000", b"element vertex -5")


def ply_zero_vertices(d: Path) -> Path:
    p = d / "zero_vertices.ply"
    p.write_bytes(b"ply\nformat binary_little_endian 1.0\nelement vertex 0\n"
                  b"property float x\nproperty float y\nproperty float z\nend_header\n")  # fmt: skip
    return p


def ply_missing_x(d: Path) -> Path:
    p = d / "missing_x.ply"
    rows = "".join(f"{k} {k * 0.5}\n" for k in range(10))
    p.write_text(f"ply\nformat ascii 1.0\nelement vertex 10\nproperty float y\nproperty float z\nend_header\n{rows}")
    return p


def ply_not_ply(d: Path) -> Path:
    p = d / "not_a_ply.ply"
    p.write_bytes(b"\x89PNG\r\n\x1a\n" + bytes(range(256)) * 4)
    return p


def ply_ascii_garbage_row(d: Path) -> Path:
    head, body = _split_header(_ply_bytes(d, binary=False, n=50))
    lines = body.split(b"\n")
    lines[20] = b"1.0 banana 3.0 1 2 3 4"
    p = d / "ascii_garbage.ply"
    p.write_bytes(head + b"\n".join(lines))
    return p


# ----------------------------------------------------------------------------- LAS / LAZ
def _las_bytes(d: Path, ext: str) -> bytes:
    p = d / f".valid.{ext}"
    if not p.exists():
        write_cloud(p, small_cloud(3000))
    return p.read_bytes()


def _patch_las_count(raw: bytes, n: int) -> bytes:
    b = bytearray(raw)
    b[107:111] = struct.pack("<I", n)  # legacy number of point records (LAS 1.2-1.4)
    minor = b[25]
    if minor >= 4 and len(b) >= 255:
        b[247:255] = struct.pack("<Q", n)  # LAS 1.4 64-bit point count
    return bytes(b)


def las_wrong_count(d: Path) -> Path:
    p = d / "wrong_count.las"
    p.write_bytes(_patch_las_count(_las_bytes(d, "las"), 50_000))  # says 50 000, holds 3 000
    return p


def laz_wrong_count(d: Path) -> Path:
    p = d / "wrong_count.laz"
    p.write_bytes(_patch_las_count(_las_bytes(d, "laz"), 50_000))
    return p


def laz_corrupt_chunk(d: Path) -> Path:
    raw = bytearray(_las_bytes(d, "laz"))
    start = len(raw) // 2
    rng = np.random.default_rng(3)
    raw[start : start + 400] = rng.integers(0, 256, 400, dtype=np.uint8).tobytes()
    p = d / "corrupt_chunk.laz"
    p.write_bytes(bytes(raw))
    return p


def las_truncated(d: Path) -> Path:
    raw = _las_bytes(d, "las")
    p = d / "truncated.las"
    p.write_bytes(raw[: len(raw) // 2])
    return p


def laz_huge_chunk_table(d: Path) -> Path:
    """The chunk table claims 4 billion chunks (found by the fuzzer: lazrs aborted the process)."""
    raw = bytearray(_las_bytes(d, "laz"))
    (start,) = struct.unpack_from("<I", raw, 96)
    (pos,) = struct.unpack_from("<q", raw, start)
    raw[pos + 4 : pos + 8] = struct.pack("<I", 0xFFFFFFF0)
    p = d / "huge_chunk_table.laz"
    p.write_bytes(bytes(raw))
    return p


def laz_huge_chunk_size(d: Path) -> Path:
    """The laszip VLR's chunk size is 4 billion points (fuzzer: a 4 GiB allocation, process aborted)."""
    raw = bytearray(_las_bytes(d, "laz"))
    i = raw.index(b"laszip encoded") - 2 + 54  # VLR header: reserved(2) user_id(16) id len desc(32)
    raw[i + 12 : i + 16] = struct.pack("<I", 0xFFFFFF00)
    p = d / "huge_chunk_size.laz"
    p.write_bytes(bytes(raw))
    return p


def las_huge_evlr_count(d: Path) -> Path:
    """A LAS 1.4 header claiming a billion extended VLRs (fuzzer: laspy allocated until memory ran out)."""
    raw = bytearray(_las_bytes(d, "las"))
    raw[235:247] = struct.pack("<QI", 1000, 1_000_000_000)
    p = d / "huge_evlr_count.las"
    p.write_bytes(bytes(raw))
    return p


def las_zero_points(d: Path) -> Path:
    p = d / "zero_points.las"
    write_cloud(p, PointCloud(np.zeros((0, 3))))
    return p


def zero_byte_laz(d: Path) -> Path:
    p = d / "zero_byte.laz"
    p.write_bytes(b"")
    return p


def write_laspy(path: Path, xyz: np.ndarray, point_format: int = 6, scales=(0.001, 0.001, 0.001),
                offsets=None, classification: np.ndarray | None = None, extra: dict | None = None,
                rgb: bool = False, version: str | None = None) -> Path:
    """A LAS/LAZ written by laspy itself (not by orchard-yield), as other software writes them."""
    import laspy

    h = laspy.LasHeader(point_format=point_format, version=version or ("1.4" if point_format >= 6 else "1.2"))
    h.scales = np.asarray(scales, float)
    h.offsets = np.floor(xyz.min(axis=0)) if offsets is None else np.asarray(offsets, float)
    extra = extra or {}
    params = []
    for name, (arr, kw) in extra.items():
        params.append(laspy.ExtraBytesParams(name=name, type=kw.get("type", arr.dtype), scales=kw.get("scales"),
                                             offsets=kw.get("offsets")))  # fmt: skip
    if params:
        h.add_extra_dims(params)
    las = laspy.LasData(h)
    las.x, las.y, las.z = xyz[:, 0], xyz[:, 1], xyz[:, 2]
    if classification is not None:
        las.classification = classification
    if rgb:
        rng = np.random.default_rng(4)
        c = rng.integers(0, 65536, (len(xyz), 3))
        las.red, las.green, las.blue = c[:, 0], c[:, 1], c[:, 2]
    for name, (arr, _) in extra.items():
        las[name] = arr
    las.write(path)
    return path


def _orchard_xyz(n: int = 3000, seed: int = 0, base=(361234.0, 5621987.0, 112.0)) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return rng.random((n, 3)) * [6.0, 4.0, 3.0] + np.asarray(base)


def las14_format(fmt: int, ext: str = "laz"):
    """LAS 1.4 point format ``fmt`` (6-10) with classification all zero, as TLS/MLS exports come."""

    def build(d: Path) -> Path:
        xyz = _orchard_xyz(3000, seed=fmt)
        return write_laspy(d / f"las14_fmt{fmt}.{ext}", xyz, fmt, rgb=fmt in (7, 8, 10),
                           classification=np.zeros(len(xyz), np.uint8))  # fmt: skip

    return build


def las_classification_half_zero(d: Path) -> Path:
    """Classes only in the second half of the points: chunks read one by one differ (the KeyError of #17)."""
    xyz = _orchard_xyz(4000, seed=7)
    cls = np.zeros(len(xyz), np.uint8)
    cls[2000:] = 2
    return write_laspy(d / "half_classified.laz", xyz, 6, classification=cls)


def las_extra_bytes(d: Path) -> Path:
    """Extra bytes of every kind: a 3-float array, a scaled uint16, a uint64 id above 2**31, a float64."""
    xyz = _orchard_xyz(3000, seed=8)
    n = len(xyz)
    extra = {"normal": (np.tile(np.float32([0, 0, 1]), (n, 1)), {"type": "3f4"}),
             "amplitude": (np.full(n, 7.3), {"type": np.uint16, "scales": np.array([0.1]), "offsets": np.array([5.0])}),
             "gps_id": (np.full(n, 2**40 + 3, np.uint64), {}),
             "Deviation": (np.linspace(0, 1, n), {"type": np.float64})}  # fmt: skip
    return write_laspy(d / "extra_bytes.laz", xyz, 7, extra=extra, rgb=True)


def las_huge_coordinates(d: Path) -> Path:
    """Geocentric (ECEF) coordinates, millions of metres on every axis, 1 mm scale."""
    return write_laspy(d / "huge_coords.laz", _orchard_xyz(3000, 9, (4_190_321.0, 171_234.0, 4_780_456.0)), 6)


def las_odd_scales(d: Path) -> Path:
    """Scales that are no power of ten and differ per axis, and a non-round offset."""
    return write_laspy(d / "odd_scales.las", _orchard_xyz(3000, 10), 1, scales=(0.00025, 0.003, 0.0123),
                       offsets=(361000.5, 5621000.25, 100.125))  # fmt: skip


def las_zero_scale(d: Path) -> Path:
    """A header whose X scale is 0 (every point would sit on the offset)."""
    import struct

    p = write_laspy(d / "zero_scale.las", _orchard_xyz(500, 11), 6)
    raw = bytearray(p.read_bytes())
    raw[131:139] = struct.pack("<d", 0.0)  # X scale factor
    p.write_bytes(bytes(raw))
    return p


# ----------------------------------------------------------------------------- degenerate coordinates
def all_nan(d: Path) -> Path:
    p = d / "all_nan.ply"
    xyz = np.full((100, 3), np.nan)
    xyz[::2] = np.inf
    write_cloud(p, PointCloud(xyz))
    return p


def coords_1e12(d: Path) -> Path:
    p = d / "coords_1e12.ply"
    xyz = small_cloud(500).absolute
    xyz[7] = [1e12, 1e12, 0.0]
    write_cloud(p, PointCloud(xyz))
    return p


def all_one_voxel(d: Path) -> Path:
    """Valid: 500 points inside one 2 cm voxel (not an error; one tile, one voxel)."""
    p = d / "one_voxel.ply"
    rng = np.random.default_rng(1)
    write_cloud(p, PointCloud.from_absolute(rng.random((500, 3)) * 0.005 + [361000.0, 5.6e6, 100.0]))
    return p


def duplicate_points(d: Path) -> Path:
    """Valid: every point written five times (duplicates are kept, all land in one voxel)."""
    p = d / "duplicates.ply"
    c = small_cloud(400)
    write_cloud(p, PointCloud.from_absolute(np.repeat(c.absolute, 5, axis=0), np.repeat(c.rgb, 5, axis=0)))
    return p


def one_point(d: Path) -> Path:
    p = d / "one_point.ply"
    write_cloud(p, PointCloud.from_absolute(np.array([[361000.0, 5.6e6, 100.0]])))
    return p


# (builder, needle in the error) — each must exit 2 from `tile`, one line, no traceback
CLOUD_CASES: dict[str, tuple[Callable[[Path], Path], str]] = {
    "ply_truncated_header": (ply_truncated_header, "ply"),
    "ply_truncated_data": (ply_truncated_data, "ply"),
    "ply_lying_count": (ply_lying_count, "ply"),
    "ply_lying_count_ascii": (ply_lying_count_ascii, "ply"),
    "ply_lying_type": (ply_lying_type, "ply"),
    "ply_negative_count": (ply_negative_count, "ply"),
    "ply_zero_vertices": (ply_zero_vertices, "ply"),
    "ply_missing_x": (ply_missing_x, "x"),
    "ply_not_ply": (ply_not_ply, "ply"),
    "ply_ascii_garbage_row": (ply_ascii_garbage_row, "ply"),
    "las_wrong_count": (las_wrong_count, "las"),
    "laz_wrong_count": (laz_wrong_count, "laz"),
    "laz_corrupt_chunk": (laz_corrupt_chunk, "laz"),
    "las_truncated": (las_truncated, "las"),
    "laz_huge_chunk_table": (laz_huge_chunk_table, "laz"),
    "laz_huge_chunk_size": (laz_huge_chunk_size, "laz"),
    "las_huge_evlr_count": (las_huge_evlr_count, "las"),
    "las_zero_points": (las_zero_points, "las"),
    "zero_byte_laz": (zero_byte_laz, "empty"),
    "all_nan_inf": (all_nan, "NaN/inf"),
    "coords_1e12": (coords_1e12, "coordinates look wrong"),
    "las_zero_scale": (las_zero_scale, "scales"),
}

# valid but degenerate clouds: `tile` must succeed
DEGENERATE_CASES: dict[str, Callable[[Path], Path]] = {
    "all_one_voxel": all_one_voxel,
    "duplicate_points": duplicate_points,
    "one_point": one_point,
}

# LAS/LAZ as other software writes them (issue #17): `tile` must succeed and keep every field
REAL_LAS_CASES: dict[str, Callable[[Path], Path]] = {
    **{f"las14_fmt{f}": las14_format(f) for f in range(6, 11)},
    "las14_fmt6_uncompressed": las14_format(6, "las"),
    "classification_half_zero": las_classification_half_zero,
    "extra_bytes": las_extra_bytes,
    "huge_coordinates": las_huge_coordinates,
    "odd_scales": las_odd_scales,
}


# ----------------------------------------------------------------------------- images
def jpeg_zero_byte(d: Path) -> Path:
    p = d / "zero.jpg"
    p.write_bytes(b"")
    return p


def jpeg_truncated(src: Path, d: Path) -> Path:
    p = d / "truncated.jpg"
    raw = src.read_bytes()
    p.write_bytes(raw[: len(raw) // 3])
    return p


def jpeg_garbage_exif(src: Path, d: Path, name: str = "garbage_exif.jpg") -> Path:
    """A valid JPEG whose APP1 Exif segment is random bytes (a broken camera firmware)."""
    raw = src.read_bytes()
    assert raw[:2] == b"\xff\xd8"
    junk = b"Exif\x00\x00" + b"II*\x00" + np.random.default_rng(5).integers(0, 256, 600, dtype=np.uint8).tobytes()
    seg = b"\xff\xe1" + struct.pack(">H", len(junk) + 2) + junk
    p = d / name
    p.write_bytes(raw[:2] + seg + raw[2:])
    return p


# ----------------------------------------------------------------------------- models, configs, manifests
def model_cut_in_half(model: Path, d: Path) -> Path:
    p = d / "half.pt"
    raw = model.read_bytes()
    p.write_bytes(raw[: len(raw) // 2])
    return p


def model_not_torch(d: Path) -> Path:
    p = d / "not_a_model.pt"
    p.write_text("this is a text file named .pt\n")
    return p


BAD_TRAIN_CONFIGS: dict[str, tuple[str, str]] = {
    "unknown_top": ("seed: 1\nepochz: 3\n", "unknown key 'epochz'"),
    "unknown_nested": ("optimizer: {lr: 0.01, momentum: 0.9}\n", "unknown key 'optimizer.momentum'"),
    "wrong_type": ("epochs: many\n", "'epochs'"),
    "wrong_nested_type": ("model: {width: [1, 2]}\n", "model.width"),
    "not_mapping": ("- a\n- b\n", "mapping"),
    "bad_yaml": ("seed: [1,\n", "not valid YAML"),
}

BAD_RECONSTRUCT_CONFIGS: dict[str, tuple[str, str]] = {
    "unknown_key": ("matcher: exhaustive\nbanana: 3\n", "banana"),
    "wrong_type": ("max_image_size: huge\n", "max_image_size"),
}
