"""PLY / LAS / LAZ round trips, HOPS tiles and malformed headers."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import make_cloud, shared_path

from orchard_yield.cloud import PointCloud
from orchard_yield.errors import InputError
from orchard_yield.io import hops, iter_cloud, point_count, read_cloud, write_cloud
from orchard_yield.io.ply import write_ply


@pytest.mark.parametrize("ext", ["ply", "las", "laz"])
def test_round_trip_keeps_utm_to_a_millimetre_and_big_ids(tmp_path, ext):
    c = make_cloud(5000)
    c.fields["instance"][:10] = [256, 300, 1000, 65535, 65536, 100_000, 2**24 + 1, 7, 0, 999_999]
    p = tmp_path / f"c.{ext}"
    write_cloud(p, c)
    d = read_cloud(p)
    assert len(d) == len(c)
    assert np.abs(d.absolute - c.absolute).max() < 1e-3
    assert np.array_equal(d.rgb, c.rgb)
    assert np.array_equal(d.fields["instance"], c.fields["instance"])
    assert np.array_equal(d.fields["semantic"], c.fields["semantic"])
    assert d.fields["instance"].dtype == np.int32


def test_float32_utm_would_lose_millimetres():
    # why the offset exists: float32 cannot hold UTM eastings to a millimetre
    x = 361234.5678
    assert abs(float(np.float32(x)) - x) > 1e-3


def test_ply_ascii_any_property_order_float_colours(tmp_path):
    p = tmp_path / "a.ply"
    p.write_text(
        "ply\nformat ascii 1.0\ncomment made by hand\nelement vertex 3\n"
        "property float blue\nproperty double z\nproperty float red\nproperty double x\n"
        "property float green\nproperty double y\nproperty int label\nelement face 0\n"
        "property list uchar int vertex_indices\nend_header\n"
        "1.0 3.5 0.0 361000.25 0.5 5600000.125 7\n"
        "0.0 4.5 1.0 361001.25 0.5 5600001.125 300\n"
        "0.5 5.5 0.5 361002.25 1.0 5600002.125 0\n"
    )
    c = read_cloud(p)
    assert np.allclose(c.absolute[0], [361000.25, 5600000.125, 3.5])
    assert c.rgb[0].tolist() == [0, 128, 255]
    assert c.fields["label"].tolist() == [7, 300, 0]


def test_ply_big_endian_and_streaming(tmp_path):
    c = make_cloud(3000, utm=False)
    n = len(c)
    dt = np.dtype([("x", ">f4"), ("y", ">f4"), ("z", ">f4"), ("red", "u1"), ("green", "u1"), ("blue", "u1")])
    rec = np.empty(n, dt)
    for i, a in enumerate("xyz"):
        rec[a] = c.xyz[:, i]
    rec["red"], rec["green"], rec["blue"] = c.rgb.T
    p = tmp_path / "be.ply"
    hdr = f"ply\nformat binary_big_endian 1.0\nelement vertex {n}\n"
    hdr += "".join(f"property float {a}\n" for a in "xyz") + "property uchar red\nproperty uchar green\nproperty uchar blue\nend_header\n"
    p.write_bytes(hdr.encode() + rec.tobytes())
    chunks = list(iter_cloud(p, chunk_points=1000))
    assert [len(ch) for ch in chunks] == [1000, 1000, 1000]
    allxyz = np.concatenate([ch.absolute for ch in chunks])
    assert np.allclose(allxyz, c.xyz.astype(np.float32), atol=1e-4)


def test_hops_tile_loads_in_order_with_ids_above_255(tmp_path):
    rng = np.random.default_rng(3)
    n = 2000
    sem_train = rng.integers(1, 6, n)
    inst = np.where(np.isin(sem_train, (3, 4)), rng.integers(1, 5000, n), 0)
    tree = np.where(np.isin(sem_train, (3, 4)), rng.integers(1, 400, n), 0)
    c = PointCloud(rng.random((n, 3)) * 5, rgb=rng.integers(0, 255, (n, 3)).astype(np.uint8),
                   fields={"semantic": sem_train, "instance": inst, "tree": tree})
    p = tmp_path / "train" / "TLS" / "tile.ply"
    hops.write_tile(p, c)
    header = p.read_bytes()[:400].decode(errors="replace")
    for f in ("double semantic", "double instance", "double semantic_h", "double instance_h"):
        assert f"property {f}\n" in header
    t = hops.read_tile(p)
    assert np.array_equal(t.fields["semantic"], sem_train)
    assert np.array_equal(t.fields["semantic_raw"], sem_train + 1)
    assert np.array_equal(t.fields["instance"], inst)
    assert np.array_equal(t.fields["tree"], tree)
    assert np.allclose(t.xyz, c.xyz, atol=1e-5)
    assert hops.list_tiles(tmp_path, "train") == [("TLS", p)]


def test_las_classification_from_semantic(tmp_path):
    import laspy

    c = make_cloud(500)
    write_cloud(tmp_path / "c.laz", c)
    las = laspy.read(tmp_path / "c.laz")
    sem = c.fields["semantic"]
    assert np.all(np.asarray(las.classification)[sem == 1] == 2)  # ground
    assert np.all(np.asarray(las.classification)[sem == 2] == 5)  # vegetation


@pytest.mark.parametrize(
    "content, needle",
    [
        (b"", "empty"),
        (b"not a ply\n", "not a PLY"),
        (b"ply\nformat ascii 1.0\nelement vertex 0\nproperty float x\nproperty float y\nproperty float z\nend_header\n", "zero points"),
        (b"ply\nformat ascii 1.0\nelement vertex 2\nproperty float y\nproperty float z\nend_header\n1 2\n3 4\n", "no 'x'"),
        (b"ply\nformat binary_little_endian 1.0\nelement vertex 1000\nproperty float x\nproperty float y\n"
         b"property float z\nend_header\n" + b"\0" * 120, "truncated"),
        (b"ply\nformat ascii 1.0\nelement vertex 5\nproperty float x\nproperty float y\nproperty float z\n"
         b"end_header\n1 2 3\n4 5 6\n", "truncated"),
        (b"ply\nformat ascii 1.0\nelement vertex 5\nproperty float x\n", "end_header"),
    ],
)
def test_malformed_ply_gives_one_clear_error(tmp_path, content, needle):
    p = tmp_path / "bad.ply"
    p.write_bytes(content)
    with pytest.raises(InputError) as e:
        read_cloud(p)
    assert needle in str(e.value)
    assert "\n" not in str(e.value)


def test_corrupt_laz_and_lying_count(tmp_path):
    c = make_cloud(3000)
    p = tmp_path / "c.laz"
    write_cloud(p, c)
    data = bytearray(p.read_bytes())
    cut = tmp_path / "cut.laz"
    cut.write_bytes(bytes(data[: len(data) // 2]))
    with pytest.raises(InputError):
        read_cloud(cut)
    q = tmp_path / "c.las"
    write_cloud(q, c)
    raw = bytearray(q.read_bytes())
    short = tmp_path / "short.las"
    short.write_bytes(bytes(raw[: len(raw) - 10 * 36]))
    with pytest.raises(InputError):
        read_cloud(short)


def test_unknown_extension_and_missing_file(tmp_path):
    with pytest.raises(InputError, match="does not exist"):
        read_cloud(tmp_path / "nope.ply")
    (tmp_path / "x.xyz").write_text("1 2 3\n")
    with pytest.raises(InputError, match="extension"):
        read_cloud(tmp_path / "x.xyz")


def test_write_is_atomic_on_failure(tmp_path):
    c = make_cloud(100)
    p = tmp_path / "keep.ply"
    write_cloud(p, c)
    before = p.read_bytes()
    with pytest.raises(InputError):
        write_ply(p, c, fields=["no_such_field"])
    assert p.read_bytes() == before
    assert [q.name for q in tmp_path.iterdir()] == ["keep.ply"]


def test_point_count_without_reading(tmp_path):
    c = make_cloud(1234)
    write_cloud(tmp_path / "c.ply", c)
    write_cloud(tmp_path / "c.laz", c)
    assert point_count(tmp_path / "c.ply") == 1234
    assert point_count(tmp_path / "c.laz") == 1234


def test_real_lidr_laz_with_extra_bytes():
    p = shared_path("data", "clouds", "lidR", "MixedConifer.laz")
    c = read_cloud(p)
    assert len(c) == 37657
    assert "treeID" in c.fields
    assert len(np.unique(c.fields["treeID"])) > 100


def test_las14_extra_bytes_all_kinds_read_exactly(tmp_path):
    """Array extra bytes split into _0.._2, scaled ones as floats, 64-bit ids kept (not wrapped)."""
    import corpus
    import laspy

    p = corpus.las_extra_bytes(tmp_path)
    c = read_cloud(p)
    raw = laspy.read(p)
    assert np.abs(c.absolute - np.stack([raw.x, raw.y, raw.z], axis=1)).max() < 1e-9
    assert np.array_equal(c.fields["normal_2"], np.ones(len(c)))
    assert np.allclose(c.fields["amplitude"], 7.3)
    assert c.fields["gps_id"].dtype == np.float64 and c.fields["gps_id"][0] == 2**40 + 3
    assert np.allclose(c.fields["Deviation"], np.linspace(0, 1, len(c)), atol=1e-6)
    assert np.array_equal(c.fields["classification"], np.zeros(len(c)))
    assert c.rgb is not None and c.rgb.max() > 200  # 16-bit colours scaled to 8 bits


def test_las_fields_same_in_every_chunk(tmp_path):
    """The field set is decided per file, not per chunk (#17: an all-zero chunk lost `classification`)."""
    import corpus

    p = corpus.las_classification_half_zero(tmp_path)
    chunks = list(iter_cloud(p, chunk_points=1000))
    assert [sorted(ch.fields) for ch in chunks] == [["classification", "intensity"]] * 4
    assert chunks[0].fields["classification"].max() == 0 and chunks[-1].fields["classification"].min() == 2


@pytest.mark.parametrize("case", ["huge_coordinates", "odd_scales"])
def test_huge_coordinates_and_odd_scales_to_the_scale_step(tmp_path, case):
    import corpus
    import laspy

    p = corpus.REAL_LAS_CASES[case](tmp_path)
    c = read_cloud(p)
    raw = laspy.read(p)
    want = np.stack([raw.x, raw.y, raw.z], axis=1)
    assert np.abs(c.absolute - want).max() < 1e-6
    assert np.abs(c.xyz).max() < 1e4  # local coordinates stay small: float32 keeps millimetres
