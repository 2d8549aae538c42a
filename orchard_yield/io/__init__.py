"""Point-cloud file formats: PLY, LAS and LAZ, read whole or streamed in chunks."""

from __future__ import annotations

import os
from collections.abc import Iterator
from pathlib import Path

from orchard_yield.cloud import PointCloud
from orchard_yield.errors import InputError

SUPPORTED = (".ply", ".las", ".laz")


def _kind(path: Path) -> str:
    ext = path.suffix.lower()
    if ext not in SUPPORTED:
        raise InputError(f"{path}: unknown point-cloud extension '{ext or '(none)'}'", "use .ply, .las or .laz")
    return ext


def _exists(path: Path) -> None:
    if not path.exists():
        raise InputError(f"{path} does not exist", "check the path")
    if path.is_dir():
        raise InputError(f"{path} is a folder, not a point-cloud file")
    if path.stat().st_size == 0:
        raise InputError(f"{path} is empty (0 bytes)", "copy the file again")


def read_cloud(path: str | os.PathLike) -> PointCloud:
    """Read a whole PLY/LAS/LAZ cloud, point order preserved."""
    path = Path(path)
    ext = _kind(path)
    _exists(path)
    if ext == ".ply":
        from orchard_yield.io.ply import read_ply

        return read_ply(path)
    from orchard_yield.io.las import read_las

    return read_las(path)


def iter_cloud(path: str | os.PathLike, chunk_points: int = 2_000_000) -> Iterator[PointCloud]:
    """Stream a cloud in chunks that share one offset; memory stays bounded by the chunk."""
    path = Path(path)
    ext = _kind(path)
    _exists(path)
    if ext == ".ply":
        from orchard_yield.io.ply import iter_ply

        yield from iter_ply(path, chunk_points)
    else:
        from orchard_yield.io.las import iter_las

        yield from iter_las(path, chunk_points)


def point_count(path: str | os.PathLike) -> int:
    """Points promised by the file's header (validated against the file size for binary PLY)."""
    path = Path(path)
    ext = _kind(path)
    _exists(path)
    if ext == ".ply":
        from orchard_yield.io.ply import ply_point_count

        return ply_point_count(path)
    from orchard_yield.io.las import las_point_count

    return las_point_count(path)


def write_cloud(path: str | os.PathLike, cloud: PointCloud, **kwargs) -> None:
    """Write atomically as PLY (binary, double coordinates), LAS or LAZ, by extension."""
    path = Path(path)
    ext = _kind(path)
    if ext == ".ply":
        from orchard_yield.io.ply import write_ply

        write_ply(path, cloud, **kwargs)
    else:
        from orchard_yield.io.las import write_las

        write_las(path, cloud, **kwargs)


__all__ = ["PointCloud", "read_cloud", "iter_cloud", "write_cloud", "point_count", "SUPPORTED"]
