"""Fuzzing of the point-cloud readers: mutate the bytes of valid PLY (ASCII, binary LE/BE) and LAS/LAZ
files for a bounded time; every input must either read as a consistent cloud or raise ``InputError``
with one line. Anything else (another exception, a multi-line message) is a failure; the failing
inputs are kept under the test's tmp folder and their names printed.

Fast suite: 2.5 s per format family. Slow suite: FUZZ_SECONDS (default 60) per family. Figures (trials,
failures, distinct inputs) are printed as ``FUZZ FIGURES {...}``. Plus hypothesis properties of the
chunked reader and of the voxelizer on the tile grid."""

from __future__ import annotations

import hashlib
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from orchard_yield.cloud import PointCloud
from orchard_yield.errors import InputError
from orchard_yield.io import iter_cloud, read_cloud, write_cloud

FIGURES: dict[str, dict[str, int]] = {}


def _seeds(d: Path) -> dict[str, list[Path]]:
    rng = np.random.default_rng(0)
    n = 300
    xyz = rng.random((n, 3)) * [6, 4, 3] + [361000.0, 5.6e6, 100.0]
    c = PointCloud.from_absolute(xyz, rng.integers(0, 256, (n, 3)).astype(np.uint8),
                                 {"semantic": rng.integers(0, 6, n), "instance": rng.integers(0, 50, n)})  # fmt: skip
    out: dict[str, list[Path]] = {"ply": [], "las": []}
    for name, kw in (("a.ply", {"binary": False}), ("b.ply", {"binary": True}),
                     ("f.ply", {"binary": True, "coord_dtype": "f4"})):  # fmt: skip
        write_cloud(d / name, c, **kw)
        out["ply"].append(d / name)
    be = (d / "b.ply").read_bytes().replace(b"binary_little_endian", b"binary_big_endian")
    (d / "be.ply").write_bytes(be)  # a big-endian header over little-endian data: valid syntax, garbage values
    out["ply"].append(d / "be.ply")
    for ext in ("las", "laz"):
        write_cloud(d / f"c.{ext}", c)
        out["las"].append(d / f"c.{ext}")
    return out


def _mutate(raw: bytes, rng: np.random.Generator) -> bytes:
    b = bytearray(raw)
    for _ in range(int(rng.integers(1, 4))):
        op = int(rng.integers(0, 8))
        if not b:
            b = bytearray(rng.integers(0, 256, int(rng.integers(1, 64)), dtype=np.uint8).tobytes())
        i = int(rng.integers(0, len(b)))
        if op == 0:  # bit flip
            b[i] ^= 1 << int(rng.integers(0, 8))
        elif op == 1:  # random bytes
            k = int(rng.integers(1, 32))
            b[i : i + k] = rng.integers(0, 256, k, dtype=np.uint8).tobytes()
        elif op == 2:  # truncate
            b = b[:i]
        elif op == 3:  # delete a run
            del b[i : i + int(rng.integers(1, 64))]
        elif op == 4:  # insert a run
            b[i:i] = rng.integers(0, 256, int(rng.integers(1, 64)), dtype=np.uint8).tobytes()
        elif op == 5:  # duplicate a run
            k = int(rng.integers(1, 256))
            b[i:i] = b[i : i + k]
        elif op == 6:  # interesting integers (counts, offsets, sizes)
            v = int(rng.choice([0, 1, 2**31 - 1, 2**32 - 1, 2**63 - 1, -1, 10**9, 255]))
            w = int(rng.choice([1, 2, 4, 8]))
            b[i : i + w] = (v % 2 ** (8 * w)).to_bytes(w, "little")
        else:  # a header number in text
            head = bytes(b[:400])
            j = head.find(b"vertex ")
            if j >= 0:
                end = head.find(b"\n", j)
                num = str(int(rng.choice([0, -3, 10**12, 2**31, int(rng.integers(0, 1000))]))).encode()
                b[j + 7 : end] = num
    return bytes(b)


def _consistent(c: PointCloud) -> None:
    n = len(c)
    assert c.xyz.shape == (n, 3) and c.offset.shape == (3,)
    if c.rgb is not None:
        assert c.rgb.shape == (n, 3)
    for v in c.fields.values():
        assert v.shape == (n,)


def _try(p: Path) -> str:
    """'ok' | 'input_error' | failure text."""
    try:
        c = read_cloud(p)
        _consistent(c)
        total = 0
        for chunk in iter_cloud(p, chunk_points=97):
            _consistent(chunk)
            total += len(chunk)
        if total != len(c):
            return f"iter_cloud gave {total} points, read_cloud {len(c)}"
        return "ok"
    except InputError as e:
        if "\n" in str(e) or not str(e).strip():
            return f"InputError message not one line: {str(e)!r}"
        return "input_error"
    except MemoryError:
        return "MemoryError (a lying count allocated without checking the file size)"
    except Exception as e:  # noqa: BLE001 — this is what the fuzzer is for
        return f"{type(e).__name__}: {str(e)[:200]}"


def _fuzz_loop(seeds: list[Path], seconds: float, out: Path, seed: int) -> None:
    """The fuzz loop (run in a child process: a reader that aborts the process must not take pytest with it)."""
    rng = np.random.default_rng(seed)
    raws = [(p.suffix, p.read_bytes()) for p in seeds]
    seen: set[bytes] = set()
    stats = {"trials": 0, "distinct_inputs": 0, "read_ok": 0, "input_error": 0, "failures": 0}
    failures: list[str] = []
    t_end = time.monotonic() + seconds
    fail_dir = out / "failures"
    while time.monotonic() < t_end:
        suffix, raw = raws[int(rng.integers(0, len(raws)))]
        data = _mutate(raw, rng)
        stats["trials"] += 1
        h = hashlib.blake2b(data, digest_size=12).digest()
        if h in seen:
            continue
        seen.add(h)
        p = out / f"in{suffix}"
        p.write_bytes(data)
        (out / "current").write_text(p.name)
        res = _try(p)
        if res == "ok":
            stats["read_ok"] += 1
        elif res == "input_error":
            stats["input_error"] += 1
        else:
            stats["failures"] += 1
            fail_dir.mkdir(exist_ok=True)
            keep = fail_dir / f"{h.hex()}{suffix}"
            keep.write_bytes(data)
            failures.append(f"{keep.name}: {res}")
    stats["distinct_inputs"] = len(seen)
    (out / "stats.json").write_text(json.dumps({"stats": stats, "failures": failures}))


def fuzz(family: str, seeds: list[Path], seconds: float, out: Path, seed: int = 0) -> dict[str, int]:
    r = subprocess.run([sys.executable, __file__, str(seconds), str(out), str(seed), *map(str, seeds)],
                       capture_output=True, text=True, timeout=seconds + 120)  # fmt: skip
    res = out / "stats.json"
    if r.returncode != 0 or not res.exists():
        cur = out / "current"
        keep = ""
        if cur.exists():
            (out / "failures").mkdir(exist_ok=True)
            src = out / cur.read_text()
            keep = str(out / "failures" / f"crash{src.suffix}")
            src.replace(keep)
        FIGURES[family] = {"crashed": 1}
        pytest.fail(f"the {family} fuzz process died (rc {r.returncode}) on {keep}: {r.stderr.strip()[-300:]}")
    got = json.loads(res.read_text())
    stats, failures = got["stats"], got["failures"]
    FIGURES[family] = stats
    print(f"\nFUZZ FIGURES {family} {json.dumps(stats)}")
    assert not failures, f"{len(failures)} failing inputs in {out / 'failures'}:\n" + "\n".join(failures[:10])
    return stats


@pytest.fixture(scope="module")
def seeds(tmp_path_factory):
    return _seeds(tmp_path_factory.mktemp("seeds"))


@pytest.mark.parametrize("family", ["ply", "las"])
def test_fuzz_readers_briefly(family, seeds, tmp_path):
    fuzz(family, seeds[family], 2.5, tmp_path, seed=1)


@pytest.mark.slow
@pytest.mark.parametrize("family", ["ply", "las"])
def test_fuzz_readers_bounded_time(family, seeds, tmp_path):
    fuzz(family, seeds[family], float(os.environ.get("FUZZ_SECONDS", "60")), tmp_path, seed=2)


# ----------------------------------------------------------------------------- properties
SETTINGS = settings(max_examples=20, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])

coords = hnp.arrays(np.float64, st.tuples(st.integers(1, 300), st.just(3)),
                    elements=st.floats(-1e4, 1e4, allow_nan=False, allow_infinity=False))  # fmt: skip


@SETTINGS
@given(xyz=coords, chunk=st.integers(1, 400), ext=st.sampled_from(["ply", "las", "laz"]), binary=st.booleans())
def test_chunked_reading_equals_whole_reading(tmp_path, xyz, chunk, ext, binary):
    c = PointCloud.from_absolute(xyz + [360000.0, 5.6e6, 0.0], fields={"id": np.arange(len(xyz))})
    p = tmp_path / f"c.{ext}"
    write_cloud(p, c, **({"binary": binary} if ext == "ply" else {}))
    whole = read_cloud(p)
    parts = list(iter_cloud(p, chunk_points=chunk))
    assert sum(len(x) for x in parts) == len(whole) == len(xyz)
    assert all(len(x) <= chunk for x in parts)
    ids = np.concatenate([x.fields["id"] for x in parts])
    assert np.array_equal(ids, np.arange(len(xyz)))  # input order kept across chunks
    a = np.concatenate([x.absolute for x in parts])
    assert np.allclose(a, whole.absolute, atol=1e-9)


@SETTINGS
@given(xyz=coords, vs=st.floats(0.005, 2.0), dup=st.integers(1, 4))
def test_voxels_are_small_and_counts_match(xyz, vs, dup):
    """Points sharing a voxel lie within one voxel edge per axis; duplicates share their voxel; counts add up."""
    from orchard_yield.geometry.voxel import voxelize

    pts = np.repeat(xyz, dup, axis=0)
    v = voxelize(pts, vs)
    assert np.array_equal(np.bincount(v.inverse, minlength=len(v)), v.counts)
    lo = np.full((len(v), 3), np.inf)
    hi = np.full((len(v), 3), -np.inf)
    np.minimum.at(lo, v.inverse, pts)
    np.maximum.at(hi, v.inverse, pts)
    assert np.all(hi - lo <= vs * (1 + 1e-9) + 1e-9)
    assert np.all(v.inverse.reshape(-1, dup) == v.inverse.reshape(-1, dup)[:, :1])


if __name__ == "__main__":  # the child of fuzz(): SECONDS OUT SEED SEED_FILES...
    import resource

    # a reader that trusts a lying count must fail here (MemoryError, reported) rather than eat the machine
    resource.setrlimit(resource.RLIMIT_AS, (8 << 30, 8 << 30))  # a field laptop; lazrs may ask for 4 GiB
    _fuzz_loop([Path(a) for a in sys.argv[4:]], float(sys.argv[1]), Path(sys.argv[2]), int(sys.argv[3]))
