"""Declarative runs: a pipeline YAML chains the stages for one workspace, a batch YAML runs many.

A pipeline file (``pipelines/uav_flight.yaml``)::

    name: uav-flight
    stages:
      reconstruct: {sensor: uav}
      tile: {tile_size: 16.0, overlap: 4.0}
      segment: {workers: 1}
      count: {density: 0.808}
      report: {title: "Block A"}

Stages run in the fixed order of ``orchard_yield.stages.STAGES``; each has the same contract
(``run(ws, options, source=..., force=..., dry_run=..., executor=...)``, docs/architecture.md), so this
module only loops over them: reconstruct takes images, tile a cloud (or reconstruct's), the rest
read the workspace. Each stage skips itself when up to date, so a rerun
continues where the last one stopped. ``rerun_from`` forces a stage and all after it;
``end_with`` stops after a stage; ``dry_run`` says for each stage whether it would run and why.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from orchard_yield.config import BatchSpec, BatchUnit, PipelineSpec, load_batch, load_pipeline
from orchard_yield.errors import InputError, OrchardError
from orchard_yield.runtime.workspace import Workspace
from orchard_yield.stages import STAGES, stage_module

IMAGE_SUFFIXES = {".jpg", ".jpeg", ".png", ".tif", ".tiff"}
__all__ = ["BatchSpec", "PipelineSpec", "load_pipeline", "run_batch", "run_pipeline"]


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
    from orchard_yield.runtime.executors import dask_client
    from orchard_yield.runtime.progress import info

    _check_stage(rerun_from, "--rerun-from")
    _check_stage(end_with, "--end-with")
    ws = Workspace(workspace)
    result = RunResult(ws.root)
    kind = None
    if input_path is not None:
        input_path = Path(input_path)
        kind = input_kind(input_path)
    elif ws.manifest("tile") is None and ws.manifest("reconstruct") is None:
        raise InputError("no INPUT given and the workspace has no earlier stage", "pass images or a cloud")
    spec = spec or PipelineSpec()
    if spec.input and kind and spec.input != kind:
        raise InputError(f"pipeline '{spec.name}' expects {spec.input} but {input_path} is {kind}")
    forced = set(STAGES[STAGES.index(rerun_from):]) if rerun_from else set()
    last = STAGES.index(end_with) if end_with else len(STAGES) - 1

    with ws.lock("orchard-yield run"), dask_client(dask if client is None else None) as dclient:
        cluster = client or dclient
        executor = cluster.get_executor() if cluster is not None else None
        upstream_runs = False
        for name in STAGES[: last + 1]:
            stage = stage_module(name)
            if stage.ONLY_WITH_SOURCE and stage.SOURCE != kind:
                why = "input is a point cloud" if kind == "cloud" else "no images given"
                result.outcomes.append(StageOutcome(name, "not needed", why))
                continue
            if dry_run and upstream_runs:
                result.outcomes.append(StageOutcome(name, "would run", "after an earlier stage reruns"))
                info(f"[bold]{name}[/]: would run — after an earlier stage reruns")
                continue
            force = name in forced
            source = input_path if stage.SOURCE is not None and stage.SOURCE == kind else None
            plan = stage.run(ws, getattr(spec.stages, name), source=source, force=force, dry_run=dry_run,
                             executor=executor)  # fmt: skip
            if force and plan.run:
                plan.reason = f"rerun requested (--rerun-from {rerun_from})"
            if dry_run:
                result.outcomes.append(StageOutcome(name, "would run" if plan.run else "would skip", plan.reason))
                upstream_runs |= plan.run
            else:
                result.outcomes.append(StageOutcome(name, "ran" if plan.run else "skipped", plan.reason))
            if name == "report" and not dry_run:
                result.report = stage.report_path(ws)
    return result


# ============================================================================ batches
@dataclass
class BatchResult:
    units: list[tuple[BatchUnit, str]]  # (unit, "ok" or the error line)
    report: Path | None


def _run_unit(unit: BatchUnit, base: Path, default_pipeline_path: Path | None, rerun_from, end_with, dry_run) -> str:
    """Run one batch unit; returns "ok" or the one-line error (a failing unit fails alone)."""
    from orchard_yield.runtime.progress import silenced

    ppath = (base / unit.pipeline) if unit.pipeline else default_pipeline_path
    try:
        spec = load_pipeline(ppath) if ppath else PipelineSpec()
        with silenced():
            run_pipeline(base / unit.input, base / unit.workspace, spec, ppath, rerun_from,
                         "count" if end_with in (None, "report") else end_with, dry_run)  # fmt: skip
    except OrchardError as exc:
        return str(exc)
    except Exception as exc:  # a bug in one unit must not take the batch down
        return f"{type(exc).__name__}: {exc}"
    return "ok"


def run_batch(
    batch_file: str | os.PathLike, rerun_from: str | None = None, end_with: str | None = None,
    dry_run: bool = False, dask: str | None = None, out: str | os.PathLike | None = None,
) -> BatchResult:  # fmt: skip
    """Run every unit of a batch file (in parallel on Dask when given), then one report of all
    (the units run up to count; the batch's report is the one report)."""
    from orchard_yield.runtime.executors import dask_client
    from orchard_yield.runtime.progress import info, warn

    batch_file = Path(batch_file)
    spec = load_batch(batch_file)
    base = batch_file.parent
    for i, u in enumerate(spec.units):
        if u.input is None:
            raise InputError(f"batch file {batch_file}: units[{i}] ({u.block} {u.date}) has no 'input:'",
                             "`run --batch` needs each unit's images or cloud; `report --batch` does not")  # fmt: skip
        if not (u.pipeline or spec.pipeline):
            raise InputError(f"batch file {batch_file}: units[{i}] has no pipeline and the file sets none",
                             "add 'pipeline: FILE.yaml' at the top")  # fmt: skip
    ppath = base / spec.pipeline if spec.pipeline else None
    for p in {ppath, *(base / u.pipeline for u in spec.units if u.pipeline)} - {None}:
        load_pipeline(p)  # validate before starting anything
    results: list[tuple[BatchUnit, str]] = []
    with dask_client(dask) as client:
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
        from orchard_yield.config import ReportOptions
        from orchard_yield.stages.report import run_report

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
