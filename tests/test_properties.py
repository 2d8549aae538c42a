"""Property-based tests (hypothesis) of the PLY and LAS readers and of the voxelizer."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from orchard_yield.cloud import PointCloud
from orchard_yield.errors import InputError
from orchard_yield.geometry.voxel import voxelize
from orchard_yield.io import read_cloud, write_cloud

SETTINGS = settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])

coords = hnp.arrays(
    np.float64,
    st.tuples(st.integers(1, 200), st.just(3)),
    elements=st.floats(-1e5, 1e5, allow_nan=False, allow_infinity=False),
)


@SETTINGS
@given(xyz=coords, vs=st.floats(0.001, 10.0))
def test_voxelizer_every_point_in_exactly_one_containing_voxel(xyz, vs):
    v = voxelize(xyz, vs)
    assert v.inverse.shape == (len(xyz),)
    assert v.counts.sum() == len(xyz)
    assert np.all(v.counts >= 1)
    ijk = np.floor(xyz / vs).astype(np.int64)
    assert np.array_equal(v.coords[v.inverse].astype(np.int64), ijk)
    assert len(np.unique(v.coords, axis=0)) == len(v)  # no voxel twice


@SETTINGS
@given(xyz=coords, binary=st.booleans(), ext=st.sampled_from(["ply", "las", "laz"]),
       ids=st.lists(st.integers(-(2**31), 2**31 - 1), min_size=1, max_size=1))  # fmt: skip
def test_reader_round_trip(tmp_path, xyz, binary, ext, ids):
    n = len(xyz)
    rng = np.random.default_rng(len(xyz))
    lab = rng.integers(-(2**31), 2**31 - 1, n, dtype=np.int64)
    lab[0] = ids[0]
    c = PointCloud.from_absolute(xyz + [360000.0, 5.6e6, 0.0], rng.integers(0, 256, (n, 3)).astype(np.uint8), {"lab": lab})
    p = tmp_path / f"r.{ext}"
    kw = {"binary": binary} if ext == "ply" else {}
    write_cloud(p, c, **kw)
    d = read_cloud(p)
    tol = 1e-3 if (ext != "ply" or not binary) else 0.0
    assert np.abs(d.absolute - c.absolute).max() <= tol + 1e-9
    assert np.array_equal(d.fields["lab"], c.fields["lab"])
    assert np.array_equal(d.rgb, c.rgb)


@SETTINGS
@given(data=st.binary(min_size=0, max_size=600), head=st.sampled_from([b"", b"ply\n", b"ply\nformat ascii 1.0\n",
       b"ply\nformat binary_little_endian 1.0\nelement vertex 4\nproperty float x\nproperty float y\nproperty float z\nend_header\n"]))  # fmt: skip
def test_ply_reader_never_crashes_on_garbage(tmp_path, data, head):
    p = tmp_path / "g.ply"
    p.write_bytes(head + data)
    try:
        c = read_cloud(p)
    except InputError as e:
        assert "\n" not in str(e)
    else:
        assert len(c) > 0


@SETTINGS
@given(cut=st.floats(0.05, 0.95), flip=st.integers(0, 10_000))
def test_las_reader_never_crashes_on_damaged_files(tmp_path, cut, flip):
    rng = np.random.default_rng(0)
    c = PointCloud.from_absolute(rng.random((500, 3)) * 10, rng.integers(0, 256, (500, 3)).astype(np.uint8))
    for ext in ("las", "laz"):
        p = tmp_path / f"c.{ext}"
        write_cloud(p, c)
        raw = bytearray(p.read_bytes())
        raw[flip % len(raw)] ^= 0xFF
        q = tmp_path / f"bad.{ext}"
        q.write_bytes(bytes(raw[: max(1, int(len(raw) * cut))]))
        try:
            d = read_cloud(q)
        except InputError as e:
            assert "\n" not in str(e)
        else:
            assert len(d) <= 500


@pytest.mark.slow
@settings(max_examples=2000, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(data=st.binary(min_size=0, max_size=4000))
def test_fuzz_ply_header_bounded(tmp_path, data):
    p = tmp_path / "f.ply"
    p.write_bytes(b"ply\n" + data)
    try:
        read_cloud(p)
    except InputError:
        pass
