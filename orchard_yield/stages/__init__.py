"""The pipeline's stages, each one module with the same contract (docs/architecture.md):

    STAGE             its name (the workspace folder and manifest)
    CODE_VERSION      bumped whenever its output bytes change (an older workspace reruns)
    Options           its pydantic options model (orchard_yield.config: the defaults live there)
    SOURCE            what it takes from outside the workspace: "images", "cloud" or None
    ONLY_WITH_SOURCE  True when the stage is skipped without such a source (reconstruct)
    run(ws, options, *, source=None, force=False, dry_run=False, executor=None) -> Plan

A stage reads only documented files of earlier stages in the workspace (``ws.output(stage, key)``)
and writes its own folder and manifest through ``orchard_yield.runtime.workspace.run_stage``."""

from __future__ import annotations

import importlib
from types import ModuleType

STAGES = ("reconstruct", "tile", "segment", "count", "report")  # the order a pipeline runs them in


def stage_module(name: str) -> ModuleType:
    """The module of stage ``name`` (imported on first use: torch and pycolmap load only when needed)."""
    if name not in STAGES:
        raise KeyError(name)
    return importlib.import_module(f"orchard_yield.stages.{name}")
