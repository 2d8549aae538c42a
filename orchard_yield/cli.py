"""The `orchard-yield` command line: thin typer commands that parse, validate and call the library.

Heavy modules (torch, open3d, pycolmap) are imported inside the commands so `--help` stays fast."""

from __future__ import annotations

import os
import sys
from pathlib import Path
from typing import Annotated

import typer

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")  # torch's OpenMP spinning is 7-70x slower on shared cores

app = typer.Typer(
    name="orchard-yield",
    help="Orchard images and point clouds to per-tree apple counts and yield reports (HAPT3D).",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)

_STATE = {"debug": False}

Workspace = Annotated[Path, typer.Option("--workspace", "-w", help="Workspace folder of one orchard block.")]
Force = Annotated[bool, typer.Option("--force", help="Rerun even when the stage is up to date.")]
DryRun = Annotated[bool, typer.Option("--dry-run", help="Print what would run and why; change nothing.")]


def _fail(message: str, code: int) -> None:
    from rich.console import Console

    Console(stderr=True).print(f"[bold red]error:[/] {message}", highlight=False, soft_wrap=True)
    raise typer.Exit(code)


def run_cli(fn, *args, **kwargs):
    """Call a library function and turn our errors into one line and an exit code."""
    from .errors import OrchardError

    try:
        return fn(*args, **kwargs)
    except OrchardError as exc:
        if _STATE["debug"]:
            raise
        _fail(str(exc), exc.exit_code)
    except KeyboardInterrupt:
        _fail("interrupted; rerun the same command to continue where it stopped", 130)
    except MemoryError:
        if _STATE["debug"]:
            raise
        _fail("out of memory; use smaller tiles (--tile-size) or a machine with more memory", 1)
    except OSError as exc:
        if _STATE["debug"]:
            raise
        where = f" ({exc.filename})" if getattr(exc, "filename", None) else ""
        hint = "free disk space and rerun" if exc.errno == 28 else "check the path and permissions"
        _fail(f"{exc.strerror or exc}{where} — {hint}", 1)


@app.callback()
def _main(
    debug: Annotated[bool, typer.Option("--debug", help="Show full tracebacks on errors.")] = False,
) -> None:
    _STATE["debug"] = debug


@app.command()
def version() -> None:
    """Print the version."""
    from . import __version__

    typer.echo(__version__)


# ----------------------------------------------------------------------------- tile
@app.command()
def tile(
    cloud: Annotated[Path, typer.Argument(help="Input cloud (.ply, .las, .laz).")],
    workspace: Workspace,
    tile_size: Annotated[float, typer.Option(help="Tile edge in metres (XY).")] = 8.0,
    overlap: Annotated[float, typer.Option(help="Overlap between neighbouring tiles in metres.")] = 1.0,
    voxel_size: Annotated[float, typer.Option(help="Voxel edge in metres.")] = 0.02,
    chunk_points: Annotated[int, typer.Option(help="Points read per chunk (bounds memory).")] = 2_000_000,
    force: Force = False,
    dry_run: DryRun = False,
) -> None:
    """Split a big cloud into overlapping tiles and voxelize each."""
    from .tiling import TileOptions, run_tile

    opts = run_cli(
        TileOptions.checked, tile_size=tile_size, overlap=overlap, voxel_size=voxel_size, chunk_points=chunk_points
    )
    run_cli(run_tile, cloud, workspace, opts, force=force, dry_run=dry_run)


# ----------------------------------------------------------------------------- synth
@app.command()
def synth(
    out: Annotated[Path, typer.Argument(help="Output root (HOPS layout <out>/<split>/<SENSOR>/*.ply).")],
) -> None:
    """Generate labeled synthetic orchards in the HOPS layout."""
    _fail("synth is not built yet", 1)


# ----------------------------------------------------------------------------- train
@app.command()
def train() -> None:
    """Train a HAPT3D model on a HOPS-layout data root."""
    _fail("train is not built yet", 1)


# ----------------------------------------------------------------------------- evaluate
@app.command()
def evaluate(
    data: Annotated[Path, typer.Option("--data", help="HOPS-layout root (<root>/<split>/<SENSOR>/*.ply).")],
    split: Annotated[str, typer.Option(help="Split to evaluate: train, val or test.")] = "test",
    sensor: Annotated[
        list[str] | None, typer.Option("--sensor", help="Sensor folder(s) to score (repeatable); default all.")
    ] = None,
    model: Annotated[
        Path | None, typer.Option("--model", help="Model weights (.pt); default the shipped model.")
    ] = None,
    out: Annotated[Path | None, typer.Option("--out", help="Folder for evaluation.json and .csv.")] = None,
    max_tiles: Annotated[
        int | None, typer.Option("--max-tiles", min=1, help="Score at most N tiles per sensor.")
    ] = None,
) -> None:
    """Evaluate a model (mIoU, PQ, PQ_T, mPQ) on a HOPS-layout split."""
    from .evaluate import run_evaluate

    if split not in ("train", "val", "test"):
        _fail(f"--split must be train, val or test (got '{split}')", 2)
    run_cli(run_evaluate, data, split, sensor or None, model_path=model, out_dir=out, max_tiles=max_tiles)


# ----------------------------------------------------------------------------- segment
@app.command()
def segment() -> None:
    """Hierarchical panoptic segmentation of the workspace's tiles, stitched into one cloud."""
    _fail("segment is not built yet", 1)


# ----------------------------------------------------------------------------- count
@app.command()
def count() -> None:
    """Fruits per tree, sizes and estimated yield."""
    _fail("count is not built yet", 1)


# ----------------------------------------------------------------------------- report
@app.command()
def report() -> None:
    """Batch reports (Parquet dataset, CSV, HTML) for many blocks, rows and dates."""
    _fail("report is not built yet", 1)


# ----------------------------------------------------------------------------- reconstruct
@app.command()
def reconstruct() -> None:
    """Images to a metric, coloured point cloud with pycolmap Structure-from-Motion."""
    _fail("reconstruct is not built yet", 1)


# ----------------------------------------------------------------------------- run
@app.command()
def run() -> None:
    """The whole flow: reconstruct or a cloud, then tile, segment, count and report."""
    _fail("run is not built yet", 1)


def main() -> None:
    try:
        app()
    except BrokenPipeError:
        sys.exit(1)


if __name__ == "__main__":
    main()
