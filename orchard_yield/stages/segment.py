"""The `segment` stage: tiled HAPT3D inference, overlaps resolved, instances stitched, labeled outputs.

Per tile (one resumable unit under ``segment/.work/<key>/units/``): :func:`segment_tile` runs a
predictor on the tile's points and keeps per-point semantic, confidence and tile-local instance
and tree ids. Tiles run in this process or in ``--workers`` spawned processes, each with
``threads`` torch threads per tile (CPU float sums depend on the thread count, so it is fixed,
not derived from the worker count): a tile's result depends only on the tile, and any number of
workers gives the same bytes. Then
:func:`orchard_yield.geometry.stitch.stitch` streams over the units (one or two at a time) into per-point
memmaps of N, and the outputs are written from those memmaps in chunks: memory stays bounded by a
tile plus chunks, whatever the cloud size.

Outputs in ``WS/segment/`` (docs/workspace.md): ``labeled.ply``, ``labeled.laz``,
``instances.parquet``, ``preview_semantic.ply``, ``preview_instances.ply``, ``manifest.json``."""

from __future__ import annotations

import contextlib
import errno
import json
import math
import os
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, Protocol

import numpy as np

from orchard_yield.config import SegmentOptions, TileOptions
from orchard_yield.errors import InputError
from orchard_yield.geometry.stitch import TilePos, compact_labels, stitch
from orchard_yield.labels import APPLE, CLASS_COLORS, LAS_CLASSIFICATION, TRUNK
from orchard_yield.nn import resolve
from orchard_yield.runtime.files import atomic_path, atomic_write_json, load_npz, save_npz
from orchard_yield.runtime.workspace import Plan, StageRun, Workspace, run_stage

if TYPE_CHECKING:
    from orchard_yield.stages.tile import TileOptions

STAGE = "segment"
CODE_VERSION = "8"  # 2: CRS in labeled.ply/.laz, instances.parquet; 3: trees from the orchard structure;
# 4: fruit instances from sphere votes (postprocess.refine_fruit_instances); 5: a comb spacing must beat chance;
# 6: rows.parquet in_rows, open_alleys (does the block stand in rows); the two arms of a V-trellis row are one row;
# 7: trunk pieces whose base is > 1 m above the ground (leader pieces) are no tree positions; a tree's base
# height comes from its heaviest piece on the ground; 8: the comb also tries every trunk candidate's gaps
# when the strong trunks' gaps are too few
Options = SegmentOptions
SOURCE = None  # what the stage takes from outside the workspace
ONLY_WITH_SOURCE = False
UNIT_FIELDS = ("point_index", "border_distance", "semantic", "confidence", "instance", "tree")
PHASES = ("load", "voxelize", "network", "clustering", "stitching", "write")


# ============================================================================ predictors
class Predictor(Protocol):
    """Anything called like ``orchard_yield.nn.inference.predict_tile`` without model/cfg/device."""

    def __call__(
        self, xyz_local: np.ndarray, rgb: np.ndarray, ground_z: float | None = None
    ) -> dict[str, Any]: ...


_MODEL_CACHE: dict[tuple[str, str], tuple[Any, Any, Any]] = {}


class NetworkPredictor:
    """The HAPT3D network as a predictor. Picklable: only the path travels; each process loads once.
    It also takes the tile's LiDAR ``intensity`` (used by colourless models only)."""

    takes_intensity = True

    def __init__(self, model_path: str | os.PathLike, device: str = "cpu", precision: str = "float32",
                 views: int = 1) -> None:  # fmt: skip
        self.model_path = str(Path(model_path).absolute())
        self.device = device
        self.precision = precision
        self.views = views

    @property
    def key(self) -> str:
        return f"network:{Path(self.model_path).name}"

    def load(self) -> tuple[Any, Any, Any]:
        from orchard_yield.nn.inference import load_model

        k = (self.model_path, self.device)
        if k not in _MODEL_CACHE:
            _MODEL_CACHE.clear()
            _MODEL_CACHE[k] = load_model(self.model_path, self.device)
        return _MODEL_CACHE[k]

    def __call__(
        self, xyz_local: np.ndarray, rgb: np.ndarray, ground_z: float | None = None,
        intensity: np.ndarray | None = None,
    ) -> dict[str, Any]:  # fmt: skip
        from orchard_yield.nn.inference import predict_tile

        model, cfg, _ = self.load()
        timings: dict[str, Any] = {}
        out = predict_tile(model, cfg, xyz_local, rgb, self.device, ground_z=ground_z, timings=timings,
                           precision=self.precision, intensity=intensity, views=self.views)  # fmt: skip
        return {**out, "timings": timings}


def _cloud_has_rgb(cloud: str | os.PathLike) -> bool:
    """Whether a PLY/LAS/LAZ file has colours, from its header (the test the tile stage's scan makes);
    True when the header cannot be read (the tile stage then reports the file)."""
    try:
        p = Path(cloud)
        if p.suffix.lower() == ".ply":
            from orchard_yield.io.ply import COLOR_NAMES, read_header

            names = {n for n, _ in read_header(p).vertex.props}
            return any(set(cn) <= names for cn in COLOR_NAMES)
        import laspy

        with laspy.open(p) as r:
            return {"red", "green", "blue"} <= set(r.header.point_format.dimension_names)
    except Exception:  # noqa: BLE001 -- unreadable here means: let run_tile say why, in one line
        return True


# ============================================================================ one tile
def segment_tile(tile: dict[str, np.ndarray], predictor: Predictor) -> dict[str, Any]:
    """Per-point predictions of one tile (pure: depends only on the tile arrays and the predictor).

    Returns ``point_index``, ``border_distance`` (copied from the tile), ``semantic`` int32,
    ``confidence`` float32, ``instance`` and ``tree`` int32 (tile-local ids, compacted to 1..k by
    first point, 0 none) and ``timings`` {phase: seconds}."""
    n = len(tile["point_index"])
    rgb = tile.get("rgb")
    if rgb is None:
        rgb = np.full((n, 3), 128, dtype=np.uint8)  # no colour: mid grey, like PointCloud.colors
    t0 = time.perf_counter()
    inten = tile.get("field_intensity")
    if inten is not None and getattr(predictor, "takes_intensity", False):
        pred = predictor(tile["xyz"], rgb, ground_z=None, intensity=inten)
    else:
        pred = predictor(tile["xyz"], rgb, ground_z=None)
    wall = time.perf_counter() - t0
    for name in ("semantic", "confidence", "instance", "tree"):
        if name not in pred or len(pred[name]) != n:
            raise ValueError(f"predictor returned no per-point '{name}' of length {n}")
    timings = _phase_timings(pred.get("timings") or {}, wall)
    return {
        "point_index": np.asarray(tile["point_index"], dtype=np.int64),
        "border_distance": np.asarray(tile["border_distance"], dtype=np.float32),
        "semantic": np.asarray(pred["semantic"], dtype=np.int32),
        "confidence": np.asarray(pred["confidence"], dtype=np.float32),
        "instance": compact_labels(pred["instance"]),
        "tree": compact_labels(pred["tree"]),
        "timings": timings,
    }


def _phase_timings(t: dict[str, Any], wall: float) -> dict[str, float]:
    """The predictor's voxelize/network/clustering seconds; time it did not account for counts as network."""
    out = {k: float(t.get(k, 0.0)) for k in ("voxelize", "network", "clustering")}
    out["network"] += max(0.0, wall - sum(out.values()))
    return out


def _unit_done(unit: Path, meta: Path) -> bool:
    return unit.exists() and meta.exists()


def _run_unit(tile_file: str, unit_file: str, meta_file: str, predictor: Predictor) -> dict[str, Any]:
    """Segment one tile file into a unit file (runs in a worker process or in-process)."""
    from orchard_yield.stages.tile import load_tile

    t0 = time.perf_counter()
    tile = load_tile(tile_file)
    t_load = time.perf_counter() - t0
    res = segment_tile(tile, predictor)
    timings = res.pop("timings")
    t1 = time.perf_counter()
    save_npz(unit_file, **res)
    meta = {"points": len(res["point_index"]), "timings": {"load": t_load, **timings,
            "write": time.perf_counter() - t1}}  # fmt: skip
    atomic_write_json(meta_file, meta)
    return meta


@contextlib.contextmanager
def _torch_threads(threads: int, uses_torch: bool) -> Iterator[None]:
    """Run the in-process tiles with ``threads`` torch threads, restoring the caller's setting."""
    if not uses_torch:
        yield
        return
    import torch

    before = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        yield
    finally:
        torch.set_num_threads(before)


def _run_unit_remote(threads: int, uses_torch: bool, tile_file: str, unit_file: str, meta_file: str,
                     predictor: Predictor) -> dict[str, Any]:  # fmt: skip
    """``_run_unit`` on an executor we did not start (Dask): fix the thread count first, since it
    changes the last bits of the network's output."""
    _init_worker(threads, uses_torch)
    return _run_unit(tile_file, unit_file, meta_file, predictor)


def _init_worker(threads: int, uses_torch: bool) -> None:
    os.environ["OMP_NUM_THREADS"] = str(threads)
    if uses_torch:  # other predictors (an oracle, a remote service) need not pay torch's import
        import torch

        torch.set_num_threads(threads)


# ============================================================================ output writers
class _PlyStream:
    """Binary little-endian PLY written chunk by chunk (``write_ply`` needs the whole cloud in memory)."""

    _PLY = {"f8": "double", "f4": "float", "i4": "int", "u1": "uchar"}

    def __init__(self, fh, n: int, desc: list[tuple[str, str]], crs: dict | None = None,
                 scale: dict | None = None) -> None:  # fmt: skip
        from orchard_yield.io.crs import ply_comments, scale_ply_comments

        self.dtype = np.dtype([(a, "<" + t) for a, t in desc])
        lines = ["ply", "format binary_little_endian 1.0", "comment orchard-yield segment"]
        lines += [f"comment {c}" for c in ply_comments(crs) + scale_ply_comments(scale)] + [f"element vertex {n}"]
        lines += [f"property {self._PLY[t]} {a}" for a, t in desc] + ["end_header"]
        fh.write(("\n".join(lines) + "\n").encode("ascii"))
        self.fh = fh

    def write(self, cols: dict[str, np.ndarray]) -> None:
        n = len(next(iter(cols.values())))
        rec = np.empty(n, dtype=self.dtype)
        for name in self.dtype.names:
            rec[name] = cols[name]
        rec.tofile(self.fh)


def instance_colors(ids: np.ndarray) -> np.ndarray:
    """A stable, well-spread colour per positive id (golden-ratio hues); 0 → light grey."""
    ids = np.asarray(ids, dtype=np.int64)
    h = (ids * 0.6180339887) % 1.0
    s = 0.55 + 0.4 * ((ids * 7919) % 3) / 2.0
    v = 0.75 + 0.25 * ((ids * 104729) % 2)
    i = np.floor(h * 6).astype(np.int64) % 6
    f = h * 6 - np.floor(h * 6)
    p, q, t = v * (1 - s), v * (1 - s * f), v * (1 - s * (1 - f))
    r = np.choose(i, [v, q, p, p, t, v])
    g = np.choose(i, [t, v, v, q, p, p])
    b = np.choose(i, [p, p, t, v, v, q])
    rgb = np.clip(np.rint(np.stack([r, g, b], axis=1) * 255), 0, 255).astype(np.uint8)
    rgb[ids <= 0] = 200
    return rgb


def _las_header(lo: np.ndarray, hi: np.ndarray, crs: dict | None = None, scale: dict | None = None):
    """The header ``io.las.write_las`` makes (0.1 mm, labels as extra bytes, the input's CRS and scale)."""
    from orchard_yield.io.las import make_header

    return make_header(lo, hi, [("semantic", np.int32), ("instance", np.int32), ("tree", np.int32),
                                ("confidence", np.float32)], crs, scale)  # fmt: skip


def _chunks(n: int, size: int) -> Iterator[tuple[int, int]]:
    for s in range(0, n, size):
        yield s, min(n, s + size)


def _fit_diameter(xyz: np.ndarray, seed: int) -> float:
    from orchard_yield.geometry.spherefit import fit_sphere

    c = xyz.mean(axis=0)
    fit = fit_sphere(xyz - c, seed=seed)
    return float(fit.diameter) if fit.ok and math.isfinite(fit.radius) else float("nan")


def instances_table(
    index: np.ndarray, inst: np.ndarray, sem: np.ndarray, tree: np.ndarray, conf: np.ndarray,
    xyz_of: Callable[[np.ndarray], np.ndarray], instance_tree: dict | None = None,
):  # fmt: skip
    """One row per instance (docs/workspace.md) from the points with an instance id.

    ``xyz_of(rows)`` returns absolute coordinates of input rows (sorted ascending); ``instance_tree``
    (id → (tree, p, border distance, other tree)) gives the delineation's assignment confidence."""
    import pandas as pd

    cols = ["id", "kind", "tree_id", "points", "cx", "cy", "cz", "xmin", "ymin", "zmin", "xmax", "ymax", "zmax",
            "diameter", "confidence", "tree_p", "tree_border_m", "tree_other"]  # fmt: skip
    types = ["int32", "str", "int32", "int32"] + ["float64"] * 10 + ["float32", "float64", "float64", "int32"]
    instance_tree = instance_tree or {}
    if len(index) == 0:
        return pd.DataFrame({c: pd.Series(dtype=t) for c, t in zip(cols, types)})
    order = np.lexsort((index, inst))
    index, inst, sem, tree, conf = index[order], inst[order], sem[order], tree[order], conf[order]
    cuts = np.r_[0, np.flatnonzero(np.diff(inst)) + 1]
    ids = inst[cuts]
    counts = np.diff(np.r_[cuts, len(inst)])
    rows: list[dict[str, Any]] = []
    # majority tree per instance (points without a tree ignored; ties → smaller tree id)
    pair, pc = np.unique(np.stack([inst[tree > 0], tree[tree > 0]], axis=1), axis=0, return_counts=True)
    tree_of: dict[int, int] = {}
    for (i, t), c in zip(pair.tolist(), pc.tolist()):
        if i not in tree_of or c > tree_of[i][1]:
            tree_of[i] = (t, c)
    for g, (s, n) in enumerate(zip(cuts.tolist(), counts.tolist())):
        rows_g = index[s : s + n]
        xyz = xyz_of(np.sort(rows_g))
        n_apple = int((sem[s : s + n] == APPLE).sum())
        n_trunk = int((sem[s : s + n] == TRUNK).sum())
        kind = "apple" if n_apple >= n_trunk else "trunk"
        iid = int(ids[g])
        c = xyz.mean(axis=0)
        lo, hi = xyz.min(axis=0), xyz.max(axis=0)
        diam = _fit_diameter(xyz, seed=iid) if kind == "apple" else float("nan")
        a = instance_tree.get(iid, (0, float("nan"), float("nan"), 0))
        rows.append({"id": iid, "kind": kind, "tree_id": int(tree_of.get(iid, (0, 0))[0]), "points": n,
                     "cx": c[0], "cy": c[1], "cz": c[2], "xmin": lo[0], "ymin": lo[1], "zmin": lo[2],
                     "xmax": hi[0], "ymax": hi[1], "zmax": hi[2], "diameter": diam,
                     "confidence": float(conf[s : s + n].mean()),
                     "tree_p": a[1], "tree_border_m": a[2], "tree_other": a[3]})  # fmt: skip
    df = pd.DataFrame(rows, columns=cols)
    for c, t in zip(cols, types):
        if t != "str":
            df[c] = df[c].astype(t)
    return df


# ============================================================================ the stage
def _tiles_of(ws: Workspace) -> tuple[dict[str, Any], list[dict[str, Any]], dict[str, Any]]:
    import pandas as pd

    m = ws.manifest("tile")
    if m is None and ws.manifest_path("tile").exists():
        ws.require("tile")  # damaged or hand-edited manifest: says so and what to do
    if m is None:
        raise InputError(f"workspace {ws.root} has no tiles (no finished 'tile' stage)",
                         "run `orchard-yield tile CLOUD -w WS` or `orchard-yield segment CLOUD -w WS`")  # fmt: skip
    index, cloud_json = ws.output("tile", "index"), ws.output("tile", "cloud")
    for p in (index, cloud_json):
        if not p.exists():
            raise InputError(f"tile output {p} is missing", "rerun `orchard-yield tile` with --force")
    rows = pd.read_parquet(index).to_dict("records")
    if not rows:
        raise InputError(
            f"workspace {ws.root} has no tiles (the tile index is empty)", "tile a non-empty cloud"
        )
    for r in rows:
        if not (index.parent / r["file"]).exists():
            raise InputError(
                f"tile file {index.parent / r['file']} is missing", "rerun `orchard-yield tile --force`"
            )
    rows.sort(key=lambda r: r["tile_id"])
    return m, rows, json.loads(cloud_json.read_text())


def run_segment(
    workspace: str | os.PathLike,
    options: SegmentOptions | None = None,
    cloud: str | os.PathLike | None = None,
    force: bool = False,
    dry_run: bool = False,
    tile_options: TileOptions | None = None,
    predictor: Predictor | None = None,
    executor: Any = None,
) -> Plan | None:
    """Segment the workspace's tiles into ``WS/segment/`` (tiling ``cloud`` first when given).

    ``predictor`` replaces the network (anything called like ``predict_tile`` without model/cfg/
    device, picklable for ``workers`` > 1); its ``key`` attribute then stands for the model.
    ``executor`` (any ``concurrent.futures.Executor``, e.g. a Dask ``Client.get_executor()``) runs the
    tiles instead of local processes; the workers must see the workspace's files. Same bytes either way."""
    from orchard_yield.runtime.progress import info

    opts = options or SegmentOptions()
    if cloud is None:
        has_rgb = bool(_tiles_of(Workspace(workspace, create=False))[2].get("has_rgb"))  # no tiles: says so
    else:
        has_rgb = _cloud_has_rgb(cloud)
    choice = _choose_predictor(opts, predictor, has_rgb, dry_run)
    if cloud is not None:
        from orchard_yield.stages.tile import TileOptions, run_tile

        plan = run_tile(cloud, workspace, tile_options or TileOptions(), force=force, dry_run=dry_run)
        if dry_run and plan.run:
            info(f"[bold]{STAGE}[/]: would run — after tiling")
            return None
    ws = Workspace(workspace, create=False)
    _, tiles, cloud_info = _tiles_of(ws)
    inputs: dict[str, Any] = {"tiles": [ws.output("tile", "index")] + [ws.root / "tile" / r["file"] for r in tiles]}
    if choice.model_path is not None:
        inputs["model"] = choice.model_path
    tree_map = None
    if opts.tree_map:
        from orchard_yield.orchard.delineation import read_tree_map

        inputs["tree_map"] = Path(opts.tree_map).absolute()
        tree_map = read_tree_map(opts.tree_map, np.array(cloud_info["min"]), np.array(cloud_info["max"]))[:2]
    has_rgb = bool(cloud_info.get("has_rgb"))
    model_info = {} if has_rgb or dry_run else _say_model_choice(choice, opts)

    def body(run: StageRun) -> dict[str, Path]:
        t_start = time.perf_counter()
        tile_files = [str(ws.root / "tile" / r["file"]) for r in tiles]
        units = [run.unit_path(r["tile_id"]) for r in tiles]
        metas = [run.unit_path(r["tile_id"], ".json") for r in tiles]
        _segment_tiles(run, tiles, tile_files, units, metas, opts, choice.predictor, executor)
        phase, unit_points = _unit_phases(metas)
        t0 = time.perf_counter()
        out, xyz_mm, rgb_mm, rep = _assemble(run, tiles, tile_files, units, int(cloud_info["points"]), has_rgb, opts)
        phase["stitching"] += time.perf_counter() - t0
        run.timings["stitching"] = time.perf_counter() - t0
        n_points = int(cloud_info["points"])
        with run.timed("delineate"):
            trees = write_delineation(run.dir, out["semantic"], out["instance"], out["tree"], xyz_mm, n_points, opts,
                                      tree_map)  # fmt: skip
        with run.timed("write"):
            t0 = time.perf_counter()
            outputs = _write_outputs(run.dir, n_points, out, xyz_mm, rgb_mm, opts, cloud_info.get("crs"),
                                     cloud_info.get("scale"), trees.instance_tree)  # fmt: skip
            phase["write"] += time.perf_counter() - t0
        outputs.update(trees=run.dir / "trees.parquet", rows=run.dir / "rows.parquet")
        df = outputs.pop("_table")
        run.counts.update(points=n_points, tiles=len(tiles), tile_points=unit_points,
                          unassigned=rep.unassigned, trees=trees.delineation.n,
                          rows=len(trees.delineation.rows.rows),
                          apples=int((df["kind"] == "apple").sum()), trunks=int((df["kind"] == "trunk").sum()),
                          merged_instances=rep.merges["instance"])  # fmt: skip
        elapsed = time.perf_counter() - t_start
        pts_s = n_points / elapsed if elapsed > 0 else float("inf")
        run.extra.update(delineation=_delineation_summary(trees.delineation))
        from orchard_yield.orchard.rows import layout_note

        note = layout_note(run.extra["delineation"])  # None with --tree-map: no rows were searched
        if note:
            from orchard_yield.runtime.progress import warn

            warn(f"segment: {note}")
        if model_info:  # clouds without colour only: which model and why
            run.extra.update(model_choice=model_info)
        run.extra.update(device=choice.device, workers=opts.workers, points_per_s=round(pts_s, 1),
                         precision=getattr(choice.predictor, "precision", None),
                         views=getattr(choice.predictor, "views", None),
                         phases={k: round(v, 4) for k, v in phase.items()})  # fmt: skip
        info(f"segment: {n_points:,} points, {len(tiles)} tiles in {elapsed:.1f} s — {pts_s:,.0f} points/s; "
             f"{run.counts['trees']} trees, {run.counts['apples']} apples, {run.counts['trunks']} trunks")  # fmt: skip
        return outputs

    return run_stage(ws, STAGE, inputs, choice.key_options, body, CODE_VERSION, force=force, dry_run=dry_run)


@dataclass
class _Choice:
    """The predictor a segment run uses, its model file and device, and the options of its stage key."""

    predictor: Any
    model_path: Path | None
    why: str | None
    device: str
    key_options: dict[str, Any]


def _choose_predictor(opts: SegmentOptions, predictor, has_rgb: bool, dry_run: bool) -> _Choice:
    """The network (the model for a cloud with or without colour) unless a predictor is given; the model
    is checked before any work, so a bad file is one line, exit 2."""
    if predictor is not None:
        return _Choice(predictor, None, None, "n/a", {
            **opts.key_options("n/a", opts.precision), "predictor": str(getattr(predictor, "key", type(predictor).__name__))})
    model_path, why = resolve.choose_model(opts.model, opts.colourless_model, has_rgb)
    device = resolve.device(opts.device)
    precision = resolve.precision(opts.precision, device)  # "auto" decided once, here, not per worker
    net = NetworkPredictor(model_path, device, precision, opts.views)
    if not dry_run:
        net.load()  # a foreign, truncated or wrong-class model raises InputError here
    return _Choice(net, model_path, why, device, {**opts.key_options(device, precision), "predictor": "network"})


def _say_model_choice(choice: _Choice, opts: SegmentOptions) -> dict[str, Any]:
    """For a cloud without colour: which model and why (one info line, or the grey warning), for the manifest."""
    from orchard_yield.runtime.progress import info, warn

    if not isinstance(choice.predictor, NetworkPredictor):
        return {}
    features = choice.predictor.load()[1].input_features
    why = choice.why
    if features == "rgb":
        warn("the cloud has no colours: the network sees uniform grey and will segment poorly")
    else:
        info(f"segment: {why or 'the cloud has no colour'}; using the colourless model {choice.model_path} "
             f"(input: {features})")  # fmt: skip
    return {"model": str(choice.model_path), "input_features": features,
            "chosen": f"{why}: colourless model" if why else "--model" if opts.model else "default"}  # fmt: skip


def _segment_tiles(run: StageRun, tiles, tile_files, units, metas, opts: SegmentOptions, predictor, executor) -> None:
    """Every tile not yet done through the predictor: here, in worker processes or on ``executor``."""
    from orchard_yield.runtime.progress import bar, info

    todo = [k for k in range(len(tiles)) if not _unit_done(units[k], metas[k])]
    if len(todo) < len(tiles):
        info(f"segment: resuming, {len(tiles) - len(todo)} of {len(tiles)} tiles already done")
    with run.timed("tiles"), bar("segment: tiles", len(tiles)) as b:
        b.advance(len(tiles) - len(todo))
        todo_set = set(todo)
        for k in range(len(tiles)):
            if k not in todo_set:
                run.log("skip_unit", unit=tiles[k]["tile_id"])

        def done(k: int, meta: dict[str, Any]) -> None:
            run.log("unit", unit=tiles[k]["tile_id"], points=meta["points"], timings=meta["timings"])
            b.advance()

        workers = min(opts.workers, max(1, len(todo)))
        if executor is not None and todo:
            _run_on(executor, opts.threads, todo, tile_files, units, metas, predictor, done)
        elif workers <= 1:
            with _torch_threads(opts.threads, isinstance(predictor, NetworkPredictor)):
                for k in todo:
                    done(k, _run_unit(tile_files[k], str(units[k]), str(metas[k]), predictor))
        else:
            _run_pool(workers, opts.threads, todo, tile_files, units, metas, predictor, done)


def _unit_phases(metas) -> tuple[dict[str, float], int]:
    """Seconds per phase summed over the tiles, and the points the tiles held (overlaps counted twice)."""
    phase = dict.fromkeys(PHASES, 0.0)
    unit_points = 0
    for mf in metas:
        meta = json.loads(Path(mf).read_text())
        unit_points += meta["points"]
        for p, v in meta["timings"].items():
            phase[p] = phase.get(p, 0.0) + float(v)
    return phase, unit_points


def _assemble(run: StageRun, tiles, tile_files, units, n_points: int, has_rgb: bool, opts: SegmentOptions):
    """The tiles' predictions stitched into per-point memmaps of N (file-backed: bounded RSS for any cloud)."""
    from orchard_yield.stages.tile import load_tile

    mm_dir = run.work / "assemble"
    mm_dir.mkdir(exist_ok=True)

    def mm(name: str, dtype, shape) -> np.ndarray:
        a = np.lib.format.open_memmap(mm_dir / f"{name}.npy", mode="w+", dtype=dtype, shape=shape)
        _reserve(mm_dir / f"{name}.npy")
        return a

    out = {"semantic": mm("semantic", np.int32, (n_points,)), "confidence": mm("confidence", np.float32, (n_points,)),
           "instance": mm("instance", np.int32, (n_points,)), "tree": mm("tree", np.int32, (n_points,)),
           "owner": mm("owner", np.int32, (n_points,)), "best": mm("best", np.float32, (n_points,))}  # fmt: skip
    xyz_mm = mm("xyz", np.float64, (n_points, 3))
    xyz_mm[:] = np.nan
    rgb_mm = mm("rgb", np.uint8, (n_points, 3)) if has_rgb else None

    def on_owned(k: int, unit: dict[str, np.ndarray], mine: np.ndarray) -> None:
        t = load_tile(tile_files[k])
        idx = unit["point_index"][mine]
        xyz_mm[idx] = t["xyz"][mine] + t["offset"]
        if rgb_mm is not None:
            rgb_mm[idx] = t["rgb"][mine]

    rep = stitch([TilePos(r["tile_id"], int(r["i"]), int(r["j"])) for r in tiles],
                 lambda k: load_npz(units[k]), n_points, out, opts.min_overlap, opts.min_shared_points,
                 on_owned=on_owned, chunk=opts.chunk_points)  # fmt: skip
    return out, xyz_mm, rgb_mm, rep


def write_delineation(d: Path, semantic, instance, tree_out, xyz, n: int, opts: SegmentOptions | None = None,
                      tree_map=None) -> Any:  # fmt: skip
    """Trees from the orchard's structure (orchard_yield.orchard.delineation) of a stitched cloud (arrays or
    memmaps of ``n``; ``xyz`` absolute): rewrites ``tree_out``, writes ``d/trees.parquet`` and
    ``d/rows.parquet``, returns the :class:`~orchard_yield.orchard.delineation.CloudTrees`."""
    from orchard_yield.orchard.delineation import delineate_cloud, write_tree_field

    opts = opts or SegmentOptions()
    ct = delineate_cloud(semantic, instance, xyz, n, opts.chunk_points, opts.tree_spacing, opts.row_spacing,
                         tree_map, learnt_tree=tree_out if opts.tree_vote else None)  # fmt: skip
    write_tree_field(tree_out, semantic, instance, n, ct.instance_tree, opts.chunk_points)
    trees_df, rows_df = ct.delineation.tables()
    trees_df.insert(4, "z", ct.base_z)
    rows_df["block_tree_spacing_m"] = ct.delineation.tree_spacing
    rows_df["max_across_m"] = ct.delineation.max_across
    for k in ("in_rows", "open_alleys"):  # block-wide: how much the tree matter stands in rows (orchard/rows.py)
        v = ct.delineation.extra.get(k)
        rows_df[k] = np.nan if v is None else float(v)
    for name, df in (("trees.parquet", trees_df), ("rows.parquet", rows_df)):
        with atomic_path(d / name) as tmp:
            df.to_parquet(tmp, index=False)
    return ct


def _delineation_summary(d) -> dict[str, Any]:
    from orchard_yield.orchard.rows import stands_in_rows

    def r(v):
        return None if v is None or not math.isfinite(v) else round(float(v), 4)

    return {"trees": d.n, "rows": len(d.rows.rows), "tree_spacing_m": r(d.tree_spacing),
            "tree_spacing_from": d.extra.get("tree_spacing_from"), "row_spacing_m": r(d.rows.row_spacing),
            "row_spacing_given": d.rows.row_spacing_given,
            "row_direction": [r(v) for v in d.rows.direction],
            "sources": {k: int((d.source == k).sum()) for k in sorted(set(d.source.tolist()))},
            "in_rows": r(d.extra.get("in_rows")), "open_alleys": r(d.extra.get("open_alleys")),
            "stands_in_rows": stands_in_rows({k: r(d.extra.get(k)) for k in ("in_rows", "open_alleys")})}  # fmt: skip


def _reserve(path: Path) -> None:
    """Allocate a (sparse) memmap file's blocks now: on a full disk this is an OSError (one line, exit 1);
    otherwise the first write to an unbacked page kills the process with SIGBUS."""
    fd = os.open(path, os.O_RDWR)
    try:
        size = os.fstat(fd).st_size
        if size:
            os.posix_fallocate(fd, 0, size)
    except OSError as exc:
        if exc.errno not in (errno.EOPNOTSUPP, errno.EINVAL, errno.ENOSYS):  # filesystems without fallocate
            raise
    finally:
        os.close(fd)


def _run_on(executor, threads, todo, tile_files, units, metas, predictor, done) -> None:
    from concurrent.futures import as_completed

    uses_torch = isinstance(predictor, NetworkPredictor)
    futs = {executor.submit(_run_unit_remote, threads, uses_torch, tile_files[k], str(units[k]), str(metas[k]),
                            predictor): k for k in todo}  # fmt: skip
    errors = []
    for f in as_completed(futs):
        k = futs[f]
        try:
            done(k, f.result())
        except Exception as exc:  # a failing tile fails alone; finished tiles are kept for the rerun
            errors.append((k, exc))
    if errors:
        from orchard_yield.errors import ProcessingError

        k, exc = errors[0]
        raise ProcessingError(f"{len(errors)} of {len(todo)} tiles failed on the cluster (first: tile file "
                              f"{Path(tile_files[k]).name}: {exc})", "rerun to retry them; finished tiles are kept")


def _run_pool(workers, threads, todo, tile_files, units, metas, predictor, done) -> None:
    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor, as_completed

    ctx = mp.get_context("spawn")  # fork after torch/OpenMP start-up can deadlock
    with ProcessPoolExecutor(
        workers,
        mp_context=ctx,
        initializer=_init_worker,
        initargs=(threads, isinstance(predictor, NetworkPredictor)),
    ) as ex:
        futs = {ex.submit(_run_unit, tile_files[k], str(units[k]), str(metas[k]), predictor): k for k in todo}
        for f in as_completed(futs):
            done(futs[f], f.result())


def _write_outputs(d: Path, n: int, out: dict[str, np.ndarray], xyz_mm: np.ndarray, rgb_mm: np.ndarray | None,
                   opts: SegmentOptions, crs: dict | None = None, scale: dict | None = None,
                   instance_tree: dict | None = None) -> dict[str, Any]:  # fmt: skip
    """labeled.ply / .laz, previews and instances.parquet, streamed from the memmaps in chunks."""
    import laspy

    chunk = opts.chunk_points
    finite = np.zeros(n, dtype=bool)
    lo, hi = np.full(3, np.inf), np.full(3, -np.inf)
    for s, e in _chunks(n, chunk):
        x = xyz_mm[s:e]
        ok = np.all(np.isfinite(x), axis=1)
        finite[s:e] = ok
        if ok.any():
            lo, hi = np.minimum(lo, x[ok].min(axis=0)), np.maximum(hi, x[ok].max(axis=0))
    if not np.isfinite(lo).all():
        lo = hi = np.zeros(3)
    n_fin = int(finite.sum())
    stride = max(1, math.ceil(n_fin / opts.preview_points))
    keep = np.zeros(n, dtype=bool)  # previews keep every stride-th point with coordinates
    seen = 0
    for s, e in _chunks(n, chunk):
        rank = seen + np.cumsum(finite[s:e]) - 1
        keep[s:e] = finite[s:e] & (rank % stride == 0)
        seen += int(finite[s:e].sum())
    n_prev = int(keep.sum())
    desc = [("x", "f8"), ("y", "f8"), ("z", "f8")] + ([("red", "u1"), ("green", "u1"), ("blue", "u1")] if rgb_mm
            is not None else []) + [("semantic", "i4"), ("instance", "i4"), ("tree", "i4"), ("confidence", "f4")]  # fmt: skip
    pdesc = [("x", "f8"), ("y", "f8"), ("z", "f8"), ("red", "u1"), ("green", "u1"), ("blue", "u1"),
             ("semantic", "i4"), ("instance", "i4"), ("tree", "i4")]  # fmt: skip
    header = _las_header(lo, hi, crs, scale)
    lut = np.ones(256, dtype=np.uint8)
    for k, v in LAS_CLASSIFICATION.items():
        lut[k] = v
    paths = {"labeled_ply": d / "labeled.ply", "labeled_laz": d / "labeled.laz",
             "preview_semantic": d / "preview_semantic.ply", "preview_instances": d / "preview_instances.ply"}  # fmt: skip
    things: dict[str, list[np.ndarray]] = {
        k: [] for k in ("index", "instance", "semantic", "tree", "confidence")
    }
    with (atomic_path(paths["labeled_ply"]) as t_ply, atomic_path(paths["labeled_laz"]) as t_laz,
          atomic_path(paths["preview_semantic"]) as t_ps, atomic_path(paths["preview_instances"]) as t_pi,
          open(t_ply, "wb") as f_ply, open(t_ps, "wb") as f_ps, open(t_pi, "wb") as f_pi,
          laspy.open(t_laz, mode="w", header=header, do_compress=True) as w_laz):  # fmt: skip
        ply = _PlyStream(f_ply, n, desc, crs, scale)
        ps, pi = _PlyStream(f_ps, n_prev, pdesc, crs), _PlyStream(f_pi, n_prev, pdesc, crs)
        for s, e in _chunks(n, chunk):
            cols = {"semantic": np.asarray(out["semantic"][s:e]), "instance": np.asarray(out["instance"][s:e]),
                    "tree": np.asarray(out["tree"][s:e]), "confidence": np.asarray(out["confidence"][s:e])}  # fmt: skip
            xyz = np.asarray(xyz_mm[s:e])
            cols.update(x=xyz[:, 0], y=xyz[:, 1], z=xyz[:, 2])
            rgb = None if rgb_mm is None else np.asarray(rgb_mm[s:e])
            if rgb is not None:
                cols.update(red=rgb[:, 0], green=rgb[:, 1], blue=rgb[:, 2])
            ply.write(cols)
            # LAZ: LAS cannot store NaN; points without coordinates (dropped by `tile`) go to the header offset
            rec = laspy.ScaleAwarePointRecord.zeros(e - s, header=header)
            ok = finite[s:e]
            rec.x = np.where(ok, xyz[:, 0], header.offsets[0])
            rec.y = np.where(ok, xyz[:, 1], header.offsets[1])
            rec.z = np.where(ok, xyz[:, 2], header.offsets[2])
            if rgb is not None:
                c16 = rgb.astype(np.uint16) * 257
                rec.red, rec.green, rec.blue = c16[:, 0], c16[:, 1], c16[:, 2]
            for name in ("semantic", "instance", "tree", "confidence"):
                rec[name] = cols[name]
            rec.classification = lut[np.clip(cols["semantic"], 0, 255)]
            w_laz.write_points(rec)
            kp = keep[s:e]
            if kp.any():
                pc = {k: v[kp] for k, v in cols.items() if k in dict(pdesc)}
                sem_rgb = CLASS_COLORS[np.clip(pc["semantic"], 0, len(CLASS_COLORS) - 1)]
                ps.write({**pc, "red": sem_rgb[:, 0], "green": sem_rgb[:, 1], "blue": sem_rgb[:, 2]})
                ins_rgb = instance_colors(pc["instance"])
                pi.write({**pc, "red": ins_rgb[:, 0], "green": ins_rgb[:, 1], "blue": ins_rgb[:, 2]})
            th = cols["instance"] > 0
            if th.any():
                things["index"].append(np.flatnonzero(th) + s)
                for k in ("instance", "semantic", "tree", "confidence"):
                    things[k].append(cols[k][th])
    cat = {k: (np.concatenate(v) if v else np.zeros(0)) for k, v in things.items()}
    df = instances_table(cat["index"].astype(np.int64), cat["instance"].astype(np.int32),
                         cat["semantic"].astype(np.int32), cat["tree"].astype(np.int32),
                         cat["confidence"].astype(np.float32), lambda rows: np.asarray(xyz_mm[rows]),
                         instance_tree)  # fmt: skip
    paths["instances"] = d / "instances.parquet"
    from orchard_yield.io.gis import write_parquet

    write_parquet(df, paths["instances"], crs)
    return {**paths, "_table": df}


def run(ws: Workspace, options: SegmentOptions, *, source: Path | None = None, force: bool = False,
        dry_run: bool = False, executor: Any = None) -> Plan:  # fmt: skip
    """The stage contract (orchard_yield.stages): reads the tile stage's outputs."""
    return run_segment(ws.root, options, force=force, dry_run=dry_run, executor=executor)
