"""Declarative runs: a pipeline YAML chains the stages for one workspace, a batch YAML runs many.

A pipeline file (``pipelines/uav_flight.yaml``)::

    name: uav-flight
    stages:
      reconstruct: {sensor: uav}
      tile: {tile_size: 16.0, overlap: 4.0, voxel_size: 0.02}
      segment: {workers: 1}
      count: {density: 0.808}
      report: {title: "Block A"}

Stages run in the fixed order reconstruct → tile → segment → count → report; reconstruct only
when the input is a folder of images. Each stage skips itself when up to date, so a rerun
continues where the last one stopped. ``rerun_from`` forces a stage and all after it;
``end_with`` stops after a stage; ``dry_run`` says for each stage whether it would run and why.
"""

from __future__ import annotations

import contextlib
import os
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml
from pydantic import BaseModel, ConfigDict, ValidationError, field_validator

from orchard_yield.errors import InputError, OrchardError
from orchard_yield.runtime.workspace import Workspace

STAGES = ("reconstruct", "tile", "segment", "count", "report")
IMAGE_SUFFIXES = {".jpg", ".jpeg", ".png", ".tif", ".tiff"}


class StageSettings(BaseModel):
    model_config = ConfigDict(extra="forbid")

    reconstruct: dict[str, Any] | None = None
    tile: dict[str, Any] | None = None
    segment: dict[str, Any] | None = None
    count: dict[str, Any] | None = None
    report: dict[str, Any] | None = None


class PipelineSpec(BaseModel):
    """A pipeline file: a name, an optional description and per-stage options."""

    model_config = ConfigDict(extra="forbid")

    name: str
    description: str | None = None
    input: str | None = None  # "images" or "cloud": what the pipeline expects (checked when given)
    stages: StageSettings = StageSettings()


class BatchUnit(BaseModel):
    model_config = ConfigDict(extra="forbid")

    block: str
    date: str
    input: str
    workspace: str
    rows: list[int] | None = None
    pipeline: str | None = None

    @field_validator("date", mode="before")
    @classmethod
    def _iso(cls, v: Any) -> Any:
        import datetime as _dt

        if isinstance(v, _dt.date):
            return v.isoformat()
        if isinstance(v, str):
            _dt.date.fromisoformat(v)  # YYYY-MM-DD, or a clear error
        return v


class BatchSpec(BaseModel):
    """A batch file: units (block, date, input, workspace) run with one pipeline, then one report."""

    model_config = ConfigDict(extra="forbid")

    name: str
    pipeline: str
    title: str | None = None
    out: str = "report"
    units: list[BatchUnit]


# ============================================================================ YAML with line numbers
def _line_of(node: yaml.Node | None, loc: tuple) -> int | None:
    """The YAML line of the value at a pydantic error location."""
    line = node.start_mark.line + 1 if node is not None else None
    for key in loc:
        if isinstance(node, yaml.MappingNode):
            nxt = None
            for k, v in node.value:
                if k.value == key:
                    nxt, line = v, k.start_mark.line + 1
                    break
            if nxt is None:
                break
            node = nxt
        elif isinstance(node, yaml.SequenceNode) and isinstance(key, int) and key < len(node.value):
            node = node.value[key]
            line = node.start_mark.line + 1
        else:
            break
    return line


def load_yaml_model(path: str | os.PathLike, model: type[BaseModel]) -> BaseModel:
    """Parse ``path`` into ``model``; errors name the bad key and its line."""
    path = Path(path)
    if not path.is_file():
        raise InputError(f"pipeline file {path} does not exist", "see pipelines/ for ready files")
    text = path.read_text(encoding="utf-8", errors="replace")
    try:
        node = yaml.compose(text)
        data = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f" line {mark.line + 1}" if mark else ""
        raise InputError(f"{path}{where}: not valid YAML ({getattr(exc, 'problem', exc)})") from None
    if not isinstance(data, dict):
        raise InputError(f"{path}: expected a mapping of keys at the top level")
    try:
        return model.model_validate(data)
    except ValidationError as exc:
        err = exc.errors()[0]
        loc = tuple(err["loc"])
        key = ".".join(str(k) for k in loc) or "(top level)"
        line = _line_of(node, loc)
        what = "unknown key" if err["type"] == "extra_forbidden" else err["msg"].lower()
        raise InputError(f"{path} line {line}: '{key}': {what}", "fix the key or its value") from None


def load_pipeline(path: str | os.PathLike) -> PipelineSpec:
    spec = load_yaml_model(path, PipelineSpec)
    assert isinstance(spec, PipelineSpec)
    _validate_stage_options(spec, Path(path))
    return spec


def default_pipeline() -> PipelineSpec:
    """Every stage with its own defaults."""
    return PipelineSpec(name="default", stages=StageSettings())


# ============================================================================ stage options
def _yaml_line(path: Path | None, loc: tuple) -> str:
    if path is None or not Path(path).is_file():
        return ""
    try:
        node = yaml.compose(Path(path).read_text(encoding="utf-8", errors="replace"))
    except yaml.YAMLError:
        return ""
    line = _line_of(node, loc)
    return f" line {line}" if line else ""


def _stage_error(path: Path | None, stage: str, exc: Exception) -> InputError:
    import re

    key, what = "", str(exc)
    if isinstance(exc, ValidationError):
        e = exc.errors()[0]
        key = ".".join(str(k) for k in e["loc"])
        what = "unknown key" if e["type"] == "extra_forbidden" else e["msg"].lower()
    elif isinstance(exc, TypeError):
        m = re.search(r"unexpected keyword argument '(\w+)'", str(exc))
        if m:
            key, what = m.group(1), "unknown key"
    loc = ("stages", stage, key) if key else ("stages", stage)
    where = f"{path}{_yaml_line(path, loc)}: " if path else ""
    name = f"stages.{stage}.{key}" if key else f"stages.{stage}"
    return InputError(f"{where}'{name}': {what}", "fix the key or its value")


def _tile_options(d: dict[str, Any]):
    from orchard_yield.stages.tile import TileOptions

    return TileOptions.checked(**d)


def _reconstruct_options(d: dict[str, Any]):
    from orchard_yield.stages.reconstruct import ReconstructOptions

    return ReconstructOptions.from_config(**d)  # orchard_yield/configs/reconstruct.yaml, then the pipeline's keys


def _segment_options(d: dict[str, Any]):
    from orchard_yield.stages.segment import SegmentOptions

    return SegmentOptions(**d)


def _count_options(d: dict[str, Any]):
    from orchard_yield.stages.count import CountOptions

    return CountOptions.checked(**d)


def _report_options(d: dict[str, Any]):
    from orchard_yield.stages.report import ReportOptions

    return ReportOptions(**d)


_OPTION_BUILDERS = {
    "reconstruct": _reconstruct_options,
    "tile": _tile_options,
    "segment": _segment_options,
    "count": _count_options,
    "report": _report_options,
}


def stage_options(spec: PipelineSpec, stage: str, path: Path | None = None):
    d = getattr(spec.stages, stage) or {}
    try:
        return _OPTION_BUILDERS[stage](dict(d))
    except OrchardError as exc:
        where = f"{path}{_yaml_line(path, ('stages', stage))}: " if path else ""
        raise InputError(f"{where}stages.{stage}: {exc}") from None
    except (ValidationError, TypeError, ValueError) as exc:
        raise _stage_error(path, stage, exc) from None


def _validate_stage_options(spec: PipelineSpec, path: Path | None) -> None:
    for stage in STAGES:
        if getattr(spec.stages, stage) is not None:
            stage_options(spec, stage, path)


# ============================================================================ running
def input_kind(path: Path) -> str:
    """'images' for a folder of photos or a video file (frames for `reconstruct`), 'cloud' for a point-cloud file."""
    from orchard_yield.io import SUPPORTED
    from orchard_yield.photogrammetry.video import is_video

    if not path.exists():
        raise InputError(f"input {path} does not exist", "pass a folder of images or a .ply/.las/.laz cloud")
    if is_video(path):
        return "images"
    if path.is_dir():
        if not any(p.suffix.lower() in IMAGE_SUFFIXES for p in path.iterdir()):
            raise InputError(f"{path} is a folder without images (.jpg/.png/.tif)", "pass a folder of photos")
        return "images"
    if path.suffix.lower() in SUPPORTED:
        return "cloud"
    raise InputError(f"input {path} is neither a folder of images, a video nor a .ply/.las/.laz cloud")


@dataclass
class StageOutcome:
    stage: str
    action: str  # "ran", "skipped", "would run", "would skip", "not needed"
    reason: str


@dataclass
class RunResult:
    workspace: Path
    outcomes: list[StageOutcome] = field(default_factory=list)
    report: Path | None = None


def _check_stage(name: str | None, what: str) -> None:
    if name is not None and name not in STAGES:
        raise InputError(f"{what} '{name}' is not a stage", f"use one of {', '.join(STAGES)}")


@contextlib.contextmanager
def _dask_executor(dask: str | None) -> Iterator[Any]:
    """A concurrent.futures-compatible executor on a Dask cluster (``local:N`` or a scheduler address)."""
    if not dask:
        yield None
        return
    try:
        from distributed import Client, LocalCluster
    except ImportError:
        raise InputError("--dask needs the 'distributed' package", "pip install 'dask[distributed]'") from None
    cluster = None
    if dask.startswith("local:"):
        try:
            n = int(dask.split(":", 1)[1])
        except ValueError:
            raise InputError(f"--dask {dask}: expected local:N with N workers") from None
        if not 1 <= n <= 256:
            raise InputError(f"--dask {dask}: N must be between 1 and 256")
        cluster = LocalCluster(n_workers=n, threads_per_worker=1, processes=True, host="127.0.0.1",
                               dashboard_address=None)  # fmt: skip
        client = Client(cluster)
    else:
        try:
            client = Client(dask, timeout="10s")
        except OSError as exc:
            raise InputError(f"cannot reach the Dask scheduler at {dask} ({exc})", "check --dask ADDRESS") from None
    try:
        yield client
    finally:
        client.close()
        if cluster is not None:
            cluster.close()


def run_pipeline(
    input_path: str | os.PathLike | None,
    workspace: str | os.PathLike,
    spec: PipelineSpec | None = None,
    spec_path: Path | None = None,
    rerun_from: str | None = None,
    end_with: str | None = None,
    dry_run: bool = False,
    dask: str | None = None,
    client: Any = None,
) -> RunResult:
    """Run the stages of ``spec`` on one workspace (see the module docstring)."""
    from orchard_yield.runtime.progress import info

    _check_stage(rerun_from, "--rerun-from")
    _check_stage(end_with, "--end-with")
    ws = Workspace(workspace)
    result = RunResult(ws.root)
    kind = None
    if input_path is not None:
        input_path = Path(input_path)
        kind = input_kind(input_path)
    else:
        if ws.manifest("tile") is None and ws.manifest("reconstruct") is None:
            raise InputError("no INPUT given and the workspace has no earlier stage", "pass images or a cloud")
    spec = spec or default_pipeline()
    if spec.input and kind and spec.input != kind:
        raise InputError(f"pipeline '{spec.name}' expects {spec.input} but {input_path} is {kind}")
    _validate_stage_options(spec, spec_path)
    forced = set(STAGES[STAGES.index(rerun_from):]) if rerun_from else set()
    last = STAGES.index(end_with) if end_with else len(STAGES) - 1

    with ws.lock("orchard-yield run"), _dask_executor(dask if client is None else None) as dclient:
        dclient = client or dclient
        upstream_runs = False
        for stage in STAGES[: last + 1]:
            if stage == "reconstruct" and kind != "images":
                result.outcomes.append(StageOutcome(stage, "not needed", "input is a point cloud"
                                                    if kind == "cloud" else "no images given"))  # fmt: skip
                continue
            force = stage in forced
            if dry_run and upstream_runs:
                result.outcomes.append(StageOutcome(stage, "would run", "after an earlier stage reruns"))
                info(f"[bold]{stage}[/]: would run — after an earlier stage reruns")
                continue
            plan = _run_one(stage, ws, spec, spec_path, input_path, kind, force, dry_run, dclient, result)
            if plan is None:
                if stage == "report":
                    action = ("would run" if upstream_runs else "would skip") if dry_run else "ran"
                    why = "after an earlier stage reruns" if upstream_runs else "rebuilt only when counts change"
                    result.outcomes.append(StageOutcome(stage, action, why if dry_run else str(result.report)))
                continue
            if force and plan.run:
                plan.reason = f"rerun requested (--rerun-from {rerun_from})"
            if dry_run:
                result.outcomes.append(StageOutcome(stage, "would run" if plan.run else "would skip", plan.reason))
                upstream_runs |= plan.run
            else:
                result.outcomes.append(StageOutcome(stage, "ran" if plan.run else "skipped", plan.reason))
    return result


def _run_one(stage, ws, spec, spec_path, input_path, kind, force, dry_run, client, result):
    opts = stage_options(spec, stage, spec_path)
    if stage == "reconstruct":
        from orchard_yield.stages.reconstruct import run_reconstruct

        return run_reconstruct(input_path, ws.root, opts, force=force, dry_run=dry_run)
    if stage == "tile":
        from orchard_yield.stages.tile import run_tile

        cloud = input_path if kind == "cloud" else None
        if cloud is None:
            m = ws.manifest("reconstruct")
            if m is None:
                if dry_run:
                    return None
                ws.require("reconstruct")
            cloud = ws.output("reconstruct", "cloud_ply") if "cloud_ply" in m["outputs"] else _first_cloud(ws, m)
        return run_tile(cloud, ws.root, opts, force=force, dry_run=dry_run)
    if stage == "segment":
        from orchard_yield.stages.segment import run_segment

        kwargs = {}
        if client is not None:
            kwargs["executor"] = client.get_executor()
        return run_segment(ws.root, opts, force=force, dry_run=dry_run, **kwargs)
    if stage == "count":
        from orchard_yield.stages.count import run_count

        return run_count(ws.root, opts, force=force, dry_run=dry_run)
    if stage == "report":
        from orchard_yield.stages.report import run_report

        if dry_run:
            return None
        if force:
            import dataclasses

            opts = dataclasses.replace(opts, force=True)
        result.report = run_report([ws.root], None, opts)  # out=None: the workspace's own report stage
        return None
    raise AssertionError(stage)


def _first_cloud(ws: Workspace, m: dict[str, Any]) -> Path:
    for rec in m["outputs"].values():
        if rec["path"].endswith(".ply"):
            return ws.root / rec["path"]
    raise InputError(f"the reconstruct stage in {ws.root} has no cloud output", "rerun reconstruct")


# ============================================================================ batches
@dataclass
class BatchResult:
    units: list[tuple[BatchUnit, str]]  # (unit, "ok" or the error line)
    report: Path | None


def _run_unit(unit: BatchUnit, base: Path, default_pipeline_path: Path, rerun_from, end_with, dry_run) -> str:
    """Run one batch unit; returns "ok" or the one-line error (a failing unit fails alone)."""
    os.environ.setdefault("ORCHARD_YIELD_QUIET", "1")
    ppath = (base / unit.pipeline) if unit.pipeline else default_pipeline_path
    try:
        spec = load_pipeline(ppath)
        spec.stages.report = None  # one report of the whole batch comes after all units
        run_pipeline(base / unit.input, base / unit.workspace, spec, ppath, rerun_from,
                     end_with if end_with != "report" else None, dry_run)  # fmt: skip
    except OrchardError as exc:
        return str(exc)
    except Exception as exc:  # a bug in one unit must not take the batch down
        return f"{type(exc).__name__}: {exc}"
    return "ok"


def run_batch(
    batch_file: str | os.PathLike, rerun_from: str | None = None, end_with: str | None = None,
    dry_run: bool = False, dask: str | None = None, out: str | os.PathLike | None = None,
) -> BatchResult:  # fmt: skip
    """Run every unit of a batch file (in parallel on Dask when given), then one report of all."""
    from orchard_yield.runtime.progress import info, warn

    batch_file = Path(batch_file)
    spec = load_yaml_model(batch_file, BatchSpec)
    assert isinstance(spec, BatchSpec)
    base = batch_file.parent
    ppath = base / spec.pipeline
    load_pipeline(ppath)  # validate before starting anything
    for u in spec.units:
        if u.pipeline:
            load_pipeline(base / u.pipeline)
    results: list[tuple[BatchUnit, str]] = []
    with _dask_executor(dask) as client:
        if client is not None:
            futs = [client.submit(_run_unit, u, base, ppath, rerun_from, end_with, dry_run, pure=False)
                    for u in spec.units]  # fmt: skip
            results = list(zip(spec.units, client.gather(futs)))
        else:
            for u in spec.units:
                info(f"[bold]batch[/]: {u.block} {u.date} ({u.workspace})")
                results.append((u, _run_unit(u, base, ppath, rerun_from, end_with, dry_run)))
    failed = [(u, r) for u, r in results if r != "ok"]
    for u, r in failed:
        warn(f"{u.block} {u.date}: {r}")
    report = None
    ok = [u for u, r in results if r == "ok"]
    if ok and not dry_run and end_with in (None, "report"):
        from orchard_yield.stages.report import ReportOptions, run_report

        entries = [{"block": u.block, "date": u.date, "workspace": base / u.workspace, "rows": u.rows} for u in ok]
        out_dir = Path(out) if out else base / spec.out
        report = run_report(entries, out_dir, ReportOptions(title=spec.title))
    if failed:
        raise BatchFailed(len(failed), len(results), report)
    return BatchResult(results, report)


class BatchFailed(OrchardError):
    def __init__(self, n_failed: int, n_total: int, report: Path | None) -> None:
        extra = f"; the report of the others is at {report}" if report else ""
        super().__init__(f"{n_failed} of {n_total} batch units failed (listed above){extra}",
                         "fix them and rerun: finished units are kept")  # fmt: skip
