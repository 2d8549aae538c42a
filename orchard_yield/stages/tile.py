"""The `tile` stage: a big cloud → overlapping XY tiles with an index (the network voxelizes each tile
at its model's voxel size; the tile stage keeps every point).

Streaming: the input is read in chunks twice (bounds, then partition into per-tile spill files),
so memory stays bounded by one chunk plus one tile (a 50 M-point LAZ tiles on 24 GiB). Each
tile is one resumable unit."""

from __future__ import annotations

import json
import shutil
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from orchard_yield.cloud import PointCloud
from orchard_yield.config import TileOptions
from orchard_yield.errors import InputError
from orchard_yield.runtime.files import atomic_write_json, load_npz, save_npz
from orchard_yield.runtime.workspace import Plan, StageRun, Workspace, run_stage

STAGE = "tile"
CODE_VERSION = "5"  # 2: cloud.json records the input CRS and scale; 3: centred grid, one tile when the cloud fits,
# 2 m buffers; 4: no voxels (the network voxelizes at its own voxel size), no `voxels` index column; 5: a PLY's
# CloudCompare `scalar_Intensity` is the tiles' intensity (tiles made before kept it under its own name)
Options = TileOptions
SOURCE = "cloud"  # what the stage takes from outside the workspace
ONLY_WITH_SOURCE = False
INDEX_COLUMNS = ("tile_id", "i", "j", "xmin", "ymin", "xmax", "ymax", "zmin", "zmax", "points", "core_points",
                 "file")  # fmt: skip


@dataclass
class TileGrid:
    origin: np.ndarray  # (2,) absolute XY of the grid corner
    tile_size: float
    overlap: float
    nx: int
    ny: int

    def tile_id(self, i: int, j: int) -> str:
        return f"t{j:03d}_{i:03d}"

    def core_bounds(self, i: int, j: int) -> tuple[np.ndarray, np.ndarray]:
        lo = self.origin + np.array([i, j]) * self.tile_size
        return lo, lo + self.tile_size

    def assign(self, xy: np.ndarray) -> list[tuple[int, int, np.ndarray]]:
        """(i, j, point rows) for every tile whose extended box (core ± overlap/2) holds points of ``xy``;
        rows ascending, tiles in (i, j) order."""
        rel = (xy - self.origin) / self.tile_size
        half = self.overlap / 2 / self.tile_size
        ci = np.clip(np.floor(rel[:, 0]).astype(np.int64), 0, self.nx - 1)
        cj = np.clip(np.floor(rel[:, 1]).astype(np.int64), 0, self.ny - 1)
        keys, rows = [], []
        for di in (-1, 0, 1):
            for dj in (-1, 0, 1):
                ti, tj = ci + di, cj + dj
                if di == 0 and dj == 0:
                    ok = np.ones(len(xy), bool)
                else:
                    ok = (ti >= 0) & (ti < self.nx) & (tj >= 0) & (tj < self.ny)
                    ok &= (rel[:, 0] >= ti - half) & (rel[:, 0] < ti + 1 + half)
                    ok &= (rel[:, 1] >= tj - half) & (rel[:, 1] < tj + 1 + half)
                r = np.flatnonzero(ok)
                rows.append(r)
                keys.append(ti[r] * self.ny + tj[r])
        key = np.concatenate(keys)
        row = np.concatenate(rows)
        order = np.lexsort((row, key))  # group by tile, rows ascending inside each tile
        key, row = key[order], row[order]
        cuts = np.flatnonzero(np.diff(key)) + 1
        out = []
        for k, r in zip(key[np.r_[0, cuts]], np.split(row, cuts)):
            out.append((int(k // self.ny), int(k % self.ny), r))
        return out


def plan_grid(lo: np.ndarray, hi: np.ndarray, opts: TileOptions) -> TileGrid:
    """The tile grid of a cloud with XY bounds ``lo``..``hi``: as few tiles as cover it, centred on it.

    A cloud that fits in one tile's core is one tile: no grid line cuts it; every point stays in the
    core of exactly one tile. The grid is centred on the cloud (the old grid at multiples of the tile
    size cut a cloud around the origin into four even when it was smaller than one tile)."""
    span = np.maximum(np.asarray(hi[:2], float) - np.asarray(lo[:2], float), 0.0)
    n = np.maximum(np.ceil(span / opts.tile_size - 1e-9), 1).astype(np.int64)
    origin = np.asarray(lo[:2], float) - (n * opts.tile_size - span) / 2
    return TileGrid(origin, opts.tile_size, opts.overlap, int(n[0]), int(n[1]))


def _spill_dtype(fields: list[str], has_rgb: bool) -> np.dtype:
    desc = [("index", "<i8"), ("x", "<f8"), ("y", "<f8"), ("z", "<f8")]
    if has_rgb:
        desc += [("r", "u1"), ("g", "u1"), ("b", "u1")]
    desc += [(f"f_{k}", "<f8" if k.startswith("~") else "<i4") for k in fields]
    return np.dtype(desc)


def _scan_las_header(path: Path) -> dict | None:
    """LAS/LAZ headers hold count and bounds, and LAS coordinates cannot be NaN: no decompression pass.
    The fields are the ones ``io.las.iter_las`` yields for this point format (same helper)."""
    import laspy

    from orchard_yield.io.las import check_scales, las_fields, las_point_count

    n = las_point_count(path)
    with laspy.open(path) as r:
        h = r.header
        check_scales(path, h)
        lo, hi = np.asarray(h.mins, float), np.asarray(h.maxs, float)
        dims = set(h.point_format.dimension_names)
        layout, floats = las_fields(h.point_format)
    if not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi)) and np.all(hi >= lo)):
        return None
    return {"points": n, "non_finite": 0, "min": lo.tolist(), "max": hi.tolist(), "fields": [f for f, _, _ in layout],
            "float_fields": sorted(floats), "has_rgb": {"red", "green", "blue"} <= dims, "from_header": True}  # fmt: skip


def _scan(path: Path, chunk: int) -> dict:
    from orchard_yield.io import iter_cloud

    if path.suffix.lower() in (".las", ".laz"):
        hdr = _scan_las_header(path)
        if hdr is not None:
            _check_span(path, np.array(hdr["min"]), np.array(hdr["max"]))
            return hdr
    n = bad = 0
    lo = np.full(3, np.inf)
    hi = np.full(3, -np.inf)
    fields: list[str] | None = None
    has_rgb = True
    kinds: dict[str, str] = {}
    for c in iter_cloud(path, chunk):
        ok = np.all(np.isfinite(c.xyz), axis=1)
        bad += int((~ok).sum())
        n += len(c)
        if ok.any():
            a = c.absolute[ok]
            lo = np.minimum(lo, a.min(axis=0))
            hi = np.maximum(hi, a.max(axis=0))
        fields = list(c.fields) if fields is None else [f for f in fields if f in c.fields]
        for k, v in c.fields.items():
            kinds[k] = "f" if np.issubdtype(v.dtype, np.floating) else kinds.get(k, "i")
        has_rgb &= c.rgb is not None
    if n == 0:
        raise InputError(f"{path} has zero points")
    if bad == n:
        raise InputError(f"all {n} points of {path} have NaN/inf coordinates", "check the export of the cloud")
    _check_span(path, lo, hi)
    return {"points": n, "non_finite": bad, "min": lo.tolist(), "max": hi.tolist(), "fields": fields or [],
            "float_fields": sorted(k for k in (fields or []) if kinds.get(k) == "f"), "has_rgb": has_rgb}  # fmt: skip


def _check_span(path: Path, lo: np.ndarray, hi: np.ndarray) -> None:
    span = hi - lo
    if np.any(span > 1e6):
        raise InputError(
            f"{path} spans {span.max():.3g} m — coordinates look wrong (1e12 values or mixed units?)",
            "check the cloud's coordinates",
        )


def _partition(run: StageRun, path: Path, grid: TileGrid, scan: dict, opts: TileOptions) -> dict[str, int]:
    """Stream the cloud into per-tile spill files; a completed partition is recorded in done.json."""
    from orchard_yield.io import iter_cloud
    from orchard_yield.runtime.progress import bar

    done = run.work / "partition.json"
    if done.exists():
        return json.loads(done.read_text())["counts"]
    spill = run.work / "spill"
    shutil.rmtree(spill, ignore_errors=True)
    spill.mkdir()
    fields = [("~" + k if k in scan["float_fields"] else k) for k in scan["fields"]]
    dt = _spill_dtype(fields, scan["has_rgb"])
    counts: dict[str, int] = {}
    start = 0
    with bar("tile: partition", scan["points"]) as b:
        for c in iter_cloud(path, opts.chunk_points):
            a = c.absolute
            idx = np.arange(start, start + len(c), dtype=np.int64)
            start += len(c)
            ok = np.all(np.isfinite(a), axis=1)
            if not ok.all():
                c, a, idx = c.subset(ok), a[ok], idx[ok]
            for i, j, m in grid.assign(a[:, :2]):
                rec = np.empty(len(m), dtype=dt)
                rec["index"] = idx[m]
                rec["x"], rec["y"], rec["z"] = a[m, 0], a[m, 1], a[m, 2]
                if scan["has_rgb"]:
                    rec["r"], rec["g"], rec["b"] = c.rgb[m, 0], c.rgb[m, 1], c.rgb[m, 2]
                for k in fields:
                    rec[f"f_{k}"] = c.fields[k.lstrip("~")][m]
                tid = grid.tile_id(i, j)
                with open(spill / f"{tid}.bin", "ab") as fh:
                    rec.tofile(fh)
                counts[tid] = counts.get(tid, 0) + len(rec)
            b.advance(len(c))
    atomic_write_json(done, {"counts": dict(sorted(counts.items())), "dtype": dt.descr})
    return dict(sorted(counts.items()))


def _build_tile(run: StageRun, tid: str, grid: TileGrid, scan: dict):
    fields = [("~" + k if k in scan["float_fields"] else k) for k in scan["fields"]]
    dt = _spill_dtype(fields, scan["has_rgb"])
    rec = np.fromfile(run.work / "spill" / f"{tid}.bin", dtype=dt)
    a = np.stack([rec["x"], rec["y"], rec["z"]], axis=1)
    j_str, i_str = tid[1:].split("_")
    i, j = int(i_str), int(j_str)
    lo, hi = grid.core_bounds(i, j)
    xy = a[:, :2]
    border = np.minimum(np.minimum(xy[:, 0] - lo[0], hi[0] - xy[:, 0]), np.minimum(xy[:, 1] - lo[1], hi[1] - xy[:, 1]))
    offset = np.floor(np.concatenate([lo, [np.floor(a[:, 2].min())]]))
    arrays = {
        "point_index": rec["index"],
        "xyz": a - offset,
        "offset": offset,
        "border_distance": border.astype(np.float32),
        "core_min": lo,
        "core_max": hi,
    }
    if scan["has_rgb"]:
        arrays["rgb"] = np.stack([rec["r"], rec["g"], rec["b"]], axis=1)
    for k in fields:
        arrays[f"field_{k.lstrip('~')}"] = rec[f"f_{k}"]
    out = run.unit_path(tid)
    save_npz(out, **arrays)
    return {
        "tile_id": tid, "i": i, "j": j,
        "xmin": float(lo[0]), "ymin": float(lo[1]), "xmax": float(hi[0]), "ymax": float(hi[1]),
        "zmin": float(a[:, 2].min()), "zmax": float(a[:, 2].max()),
        "points": int(len(rec)), "core_points": int((border >= 0).sum()),
    }  # fmt: skip


def run_tile(
    cloud: str | Path, workspace: str | Path, opts: TileOptions | None = None, force: bool = False,
    dry_run: bool = False,
):  # fmt: skip
    """Tile ``cloud`` into ``WS/tile/``: ``tiles/<id>.npz``, ``tiles.parquet`` and ``manifest.json``."""
    import pandas as pd

    from orchard_yield.io import point_count
    from orchard_yield.io.crs import read_crs, read_scale
    from orchard_yield.runtime.progress import bar, info, warn

    opts = opts or TileOptions()
    cloud = Path(cloud)
    point_count(cloud)  # validates existence, extension and header before any work
    ws = Workspace(workspace)

    def body(run: StageRun) -> dict[str, Path]:
        with run.timed("scan"):
            scan_file = run.work / "scan.json"
            if scan_file.exists():
                scan = json.loads(scan_file.read_text())
            else:
                scan = _scan(cloud, opts.chunk_points)
                atomic_write_json(scan_file, scan)
        if scan["non_finite"]:
            warn(f"dropped {scan['non_finite']} of {scan['points']} points with NaN/inf coordinates")
        lo, hi = np.array(scan["min"]), np.array(scan["max"])
        grid = plan_grid(lo, hi, opts)
        origin, nx, ny = grid.origin, grid.nx, grid.ny
        with run.timed("partition"):
            counts = _partition(run, cloud, grid, scan, opts)
        rows = []
        tiles_dir = run.dir / "tiles"
        tiles_dir.mkdir(exist_ok=True)
        with run.timed("write"), bar("tile: write", len(counts)) as b:
            for tid in counts:
                unit = run.unit_path(tid)
                row_file = run.unit_path(tid, ".json")
                if unit.exists() and row_file.exists():
                    rows.append(json.loads(row_file.read_text()))
                else:
                    row = _build_tile(run, tid, grid, scan)
                    atomic_write_json(row_file, row)
                    rows.append(row)
                    run.log("unit", unit=tid, points=row["points"])
                b.advance()
        # publish: move finished units into place, then the index
        for row in rows:
            src = run.unit_path(row["tile_id"])
            dst = tiles_dir / f"{row['tile_id']}.npz"
            if src.exists():
                src.replace(dst)
            row["file"] = f"tiles/{row['tile_id']}.npz"
        keep = {f"{r['tile_id']}.npz" for r in rows}
        for stale in tiles_dir.glob("*.npz"):
            if stale.name not in keep:
                stale.unlink()
        # explicit column order: rows of resumed tiles come back from JSON with sorted keys
        df = pd.DataFrame(rows, columns=list(INDEX_COLUMNS))
        index = run.dir / "tiles.parquet"
        from orchard_yield.runtime.files import atomic_path

        with atomic_path(index) as tmp:
            df.to_parquet(tmp, index=False)
        cloud_info = {"source": str(cloud.absolute()), "points": scan["points"], "non_finite": scan["non_finite"],
                      "min": scan["min"], "max": scan["max"], "fields": scan["fields"], "has_rgb": scan["has_rgb"],
                      "grid_origin": origin.tolist(), "nx": nx, "ny": ny,
                      **opts.model_dump(), "crs": read_crs(cloud), "scale": read_scale(cloud)}  # fmt: skip
        atomic_write_json(run.dir / "cloud.json", cloud_info)
        run.counts.update(points=scan["points"], dropped_non_finite=scan["non_finite"], tiles=len(rows))
        info(f"tile: {len(rows)} tiles, {scan['points']:,} points")
        outs = {"index": index, "cloud": run.dir / "cloud.json"}
        for r in rows:
            outs[f"tile:{r['tile_id']}"] = tiles_dir / f"{r['tile_id']}.npz"
        return outs

    options = opts.model_dump(exclude={"chunk_points"})
    return run_stage(ws, STAGE, {"cloud": cloud}, options, body, CODE_VERSION, force=force, dry_run=dry_run)


def load_tile(path: str | Path) -> dict[str, np.ndarray]:
    """Arrays of one tile file (see docs/workspace.md)."""
    return load_npz(path)


def tile_cloud(arrays: dict[str, np.ndarray]) -> PointCloud:
    """The tile's points as a PointCloud (local coordinates against the tile's offset)."""
    fields = {k[6:]: v for k, v in arrays.items() if k.startswith("field_")}
    return PointCloud(arrays["xyz"], arrays["offset"], arrays.get("rgb"), fields)


def run(ws: Workspace, options: TileOptions, *, source: Path | None = None, force: bool = False,
        dry_run: bool = False, executor: Any = None) -> Plan:  # fmt: skip
    """The stage contract (orchard_yield.stages): ``source`` is the cloud; without one, reconstruct's cloud."""
    if source is None:
        source = _source_in(ws)
        if source is None:
            if dry_run:
                return Plan(STAGE, True, "after reconstruct", "")
            source = ws.output("reconstruct", "cloud_ply")  # says what is missing
    return run_tile(source, ws.root, options, force=force, dry_run=dry_run)


def _source_in(ws: Workspace) -> Path | None:
    """Without a cloud given: reconstruct's cloud, else the cloud the finished tile stage was made from."""
    if ws.manifest("reconstruct") is not None:
        return ws.output("reconstruct", "cloud_ply")
    if ws.manifest("tile") is not None:
        src = json.loads(ws.output("tile", "cloud").read_text()).get("source")
        return Path(src) if src else None
    return None
