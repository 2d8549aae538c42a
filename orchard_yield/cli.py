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


def _h(model: str, name: str, text: str | None = None) -> str:
    """Help text of an option with its default, both from orchard_yield.config (the one place of defaults)."""
    from orchard_yield import config

    f = getattr(config, model).model_fields[name]
    text = text or (f.description or name)
    return f"{text[0].upper()}{text[1:]} [default: {f.default}]."


def _fail(message: str, code: int) -> None:
    from rich.console import Console

    Console(stderr=True).print(f"[bold red]error:[/] {message}", highlight=False, soft_wrap=True)
    raise typer.Exit(code)


def run_cli(fn, *args, **kwargs):
    """Call a library function and turn our errors into one line and an exit code."""
    from orchard_yield.errors import OrchardError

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
        # numpy's tofile reports a short write ("N requested and M written") without an errno: a full disk
        full = exc.errno == 28 or (exc.errno is None and "requested and" in str(exc) and "written" in str(exc))
        hint = "free disk space and rerun" if full else "check the path and permissions"
        text = "No space left on device" if full and exc.errno is None else (exc.strerror or exc)
        _fail(f"{text}{where} — {hint}", 1)
    except typer.Exit:
        raise
    except Exception as exc:  # a bug: still one line, the traceback only with --debug
        if _STATE["debug"]:
            raise
        _fail(f"internal error: {type(exc).__name__}: {str(exc).splitlines()[0][:200] if str(exc) else ''} — "
              "rerun with --debug for the traceback and please report it", 1)


@app.callback()
def _main(
    debug: Annotated[bool, typer.Option("--debug", help="Show full tracebacks on errors.")] = False,
) -> None:
    _STATE["debug"] = debug


@app.command()
def version() -> None:
    """Print the version."""
    from orchard_yield import __version__

    typer.echo(__version__)


# ----------------------------------------------------------------------------- tile
@app.command()
def tile(
    cloud: Annotated[Path, typer.Argument(help="Input cloud (.ply, .las, .laz).")],
    workspace: Workspace,
    tile_size: Annotated[float | None, typer.Option(help=_h("TileOptions", "tile_size"))] = None,
    overlap: Annotated[float | None, typer.Option(help=_h("TileOptions", "overlap"))] = None,
    chunk_points: Annotated[int | None, typer.Option(help=_h("TileOptions", "chunk_points"))] = None,
    force: Force = False,
    dry_run: DryRun = False,
) -> None:
    """Split a big cloud into overlapping tiles (the network voxelizes them at its model's voxel size)."""
    from orchard_yield.config import TileOptions
    from orchard_yield.stages.tile import run_tile

    opts = run_cli(TileOptions.build, tile_size=tile_size, overlap=overlap, chunk_points=chunk_points)
    run_cli(run_tile, cloud, workspace, opts, force=force, dry_run=dry_run)


# ----------------------------------------------------------------------------- synth
@app.command()
def synth(
    out: Annotated[Path, typer.Argument(help="Output root (HOPS layout <out>/<split>/<SENSOR>/*.ply).")],
    sensor: Annotated[str, typer.Option(help="Sensor profile: TLS, UAV, UGV or SFM.")] = "TLS",
    tiles: Annotated[int, typer.Option(help="Number of tiles (row segments of 3-5 trees).")] = 1,
    seed: Annotated[int, typer.Option(help="Random seed; same seed, same bytes.")] = 0,
    split: Annotated[str, typer.Option(help="Split folder: train, val or test.")] = "train",
    points: Annotated[int, typer.Option(help="Points per tile.")] = 300_000,
    random: Annotated[
        bool, typer.Option("--random", help="Draw every scene and sensor effect from --ranges (docs/synth.md).")
    ] = False,
    ranges: Annotated[
        str | None, typer.Option(help="Ranges for --random: train (default), shifted, or a YAML path.")
    ] = None,
    random_sensor: Annotated[
        bool, typer.Option("--random-sensor", help="Default scenes, widened sensor noise/density (the 0.1.0 --random).")
    ] = False,
    no_color: Annotated[bool, typer.Option("--no-color", help="Write tiles without red/green/blue.")] = False,
    images: Annotated[
        bool, typer.Option("--images", help="Also render UAV and UGV images of tile 0 with COLMAP truth.")
    ] = False,
    n_images: Annotated[int, typer.Option(help="Images per flight/drive with --images.")] = 20,
    image_width: Annotated[int, typer.Option(help="Rendered image width (px).")] = 960,
    image_height: Annotated[int, typer.Option(help="Rendered image height (px).")] = 720,
    image_altitude: Annotated[
        float, typer.Option(min=2.0, max=200.0, help="UAV flight altitude of the rendered images (m).")
    ] = 20.0,
    preview: Annotated[bool, typer.Option("--preview", help="Write a PNG top/side view per tile.")] = False,
) -> None:
    """Generate labeled synthetic orchards in the HOPS layout (plus *.trees.csv ground truth)."""
    from orchard_yield.synth.generate import generate

    if ranges is not None and not random:
        _fail("--ranges needs --random", 2)

    def _progress(done: int, total: int) -> None:
        typer.echo(f"tile {done}/{total} written", err=True)

    paths = run_cli(
        generate, out, sensor=sensor, tiles=tiles, seed=seed, split=split, n_points=points, randomize=random_sensor,
        images=images, preview=preview, n_images=n_images, image_size=(image_width, image_height),
        progress=_progress, ranges=(ranges or "train") if random else None, color=not no_color,
        image_altitude=image_altitude,
    )  # fmt: skip
    typer.echo(f"{len(paths)} tile(s) in {out / split / sensor.upper()}")


# ----------------------------------------------------------------------------- train
@app.command()
def train(
    data: Annotated[Path, typer.Option("--data", help="HOPS-layout root: train split to learn, val to select.")],
    config: Annotated[Path, typer.Option("--config", help="Training recipe, e.g. configs/train/cpu_short.yaml.")],
    out: Annotated[Path, typer.Option("--out", help="Run folder (checkpoints, metrics.csv).")],
    resume: Annotated[bool, typer.Option("--resume", help="Continue the run in --out from last.pt.")] = False,
    skip: Annotated[
        str | None, typer.Option("--skip", help="Skip-connection scheme A, B, C or D (paper Table IV).")
    ] = None,
    epochs: Annotated[int | None, typer.Option("--epochs", min=1, help="Override the recipe's epochs.")] = None,
    max_tiles: Annotated[
        int | None, typer.Option("--max-tiles", min=1, help="Use at most N train and N val tiles.")
    ] = None,
) -> None:
    """Train a HAPT3D model on a HOPS-layout data root."""
    from orchard_yield.training.train import run_train

    if skip is not None and skip.upper() not in ("A", "B", "C", "D"):
        _fail(f"--skip must be A, B, C or D (got '{skip}')", 2)
    run_cli(run_train, data, config, out, resume=resume, skip=skip.upper() if skip else None,
            epochs=epochs, max_tiles=max_tiles)


# ----------------------------------------------------------------------------- evaluate
@app.command()
def evaluate(
    data: Annotated[Path, typer.Option("--data", help="HOPS-layout root (<root>/<split>/<SENSOR>/*.ply).")],
    split: Annotated[str, typer.Option(help="Split to evaluate: train, val or test.")] = "test",
    sensor: Annotated[
        list[str] | None, typer.Option("--sensor", help="Sensor folder(s) to score (repeatable); default all.")
    ] = None,
    model: Annotated[
        Path | None, typer.Option("--model", help="Model file (.pt) or a shipped model by name (default, wide, colourless); default: default.")
    ] = None,
    out: Annotated[Path | None, typer.Option("--out", help="Folder for evaluation.json and .csv.")] = None,
    max_tiles: Annotated[
        int | None, typer.Option("--max-tiles", min=1, help="Score at most N tiles per sensor.")
    ] = None,
    device: Annotated[str, typer.Option("--device", help="auto, cpu or cuda.")] = "auto",
    through_stages: Annotated[bool, typer.Option(
        "--through-stages", help="Run tile → segment → count --per-tree on each cloud, score trees and fruits.")] = False,
    work: Annotated[Path | None, typer.Option(
        "--work", help="Workspaces of --through-stages (default OUT/stages, else a temporary folder).")] = None,
    fruit_verifier: Annotated[Path | None, typer.Option(
        "--fruit-verifier", help="--through-stages: the count stage's verifier file (default the shipped one).")] = None,
    views: Annotated[int, typer.Option("--views", min=1, max=16, help=_h("SegmentOptions", "views"))] = 1,
) -> None:
    """Evaluate a model (mIoU, PQ, PQ_T, mPQ) on a HOPS-layout split; --through-stages: per tree and per fruit."""
    from orchard_yield.training.evaluate import run_evaluate, run_evaluate_stages

    if split not in ("train", "val", "test"):
        _fail(f"--split must be train, val or test (got '{split}')", 2)
    if device not in ("auto", "cpu", "cuda"):
        _fail(f"--device must be auto, cpu or cuda (got '{device}')", 2)
    if fruit_verifier is not None and not through_stages:
        _fail("--fruit-verifier is used by --through-stages only (the count stage's verifier)", 2)
    if through_stages:
        run_cli(run_evaluate_stages, data, split, sensor or None, model_path=model, out_dir=out, work_dir=work,
                max_tiles=max_tiles, device=device, fruit_verifier=fruit_verifier, views=views)
        return
    run_cli(run_evaluate, data, split, sensor or None, model_path=model, out_dir=out, max_tiles=max_tiles,
            device=device, views=views)


# ----------------------------------------------------------------------------- tune
@app.command()
def tune(
    data: Annotated[Path, typer.Option("--data", help="HOPS-layout root with labelled tiles.")],
    out: Annotated[Path, typer.Option("--out", help="Where to write the tuned model (.pt).")],
    model: Annotated[
        Path | None, typer.Option("--model", help="Model to tune (.pt file or a shipped model by name); default: default.")
    ] = None,
    split: Annotated[str, typer.Option(help="Split to tune on (normally val).")] = "val",
    sensor: Annotated[
        list[str] | None, typer.Option("--sensor", help="Sensor folder(s) to use (repeatable); default all.")
    ] = None,
    max_tiles: Annotated[int | None, typer.Option("--max-tiles", min=1, help="Use at most N tiles.")] = None,
    tau: Annotated[
        list[float] | None, typer.Option("--tau", help="Prior-correction strengths to try (repeatable).")
    ] = None,
    scale: Annotated[
        list[float] | None, typer.Option("--scale", help="Offset scales to try (repeatable).")
    ] = None,
    bn_tiles: Annotated[
        int, typer.Option("--bn-tiles", min=0, help="First recompute BatchNorm statistics over N train tiles.")
    ] = 0,
    batchnorm: Annotated[
        str | None, typer.Option("--batchnorm", help="BatchNorm statistics of the tuned model at inference: running "
                                 "(from training), tile (each tile's own) or tile-encoder (the tile's in the "
                                 "encoder only); default: the model's.")
    ] = None,
) -> None:
    """Calibrate a trained model on labelled tiles: class prior correction and offset scales (no retraining)."""
    from orchard_yield.training.tune import SCALES, TAUS, tune_model

    if split not in ("train", "val", "test"):
        _fail(f"--split must be train, val or test (got '{split}')", 2)
    run_cli(tune_model, model, data, out, split=split, sensors=sensor or None, max_tiles=max_tiles,
            taus=tuple(tau) if tau else TAUS, scales=tuple(scale) if scale else SCALES, bn_tiles=bn_tiles,
            batchnorm=batchnorm)


# ----------------------------------------------------------------------------- segment
@app.command()
def segment(
    workspace: Workspace,
    cloud: Annotated[
        Path | None, typer.Argument(help="Cloud to tile first (.ply, .las, .laz); default: the workspace's tiles.")
    ] = None,
    model: Annotated[Path | None, typer.Option(help=_h("SegmentOptions", "model"))] = None,
    colourless_model: Annotated[Path | None, typer.Option(help=_h("SegmentOptions", "colourless_model"))] = None,
    workers: Annotated[int | None, typer.Option(help=_h("SegmentOptions", "workers"))] = None,
    threads: Annotated[int | None, typer.Option(help=_h("SegmentOptions", "threads"))] = None,
    device: Annotated[str | None, typer.Option(help=_h("SegmentOptions", "device"))] = None,
    precision: Annotated[str | None, typer.Option(help=_h("SegmentOptions", "precision"))] = None,
    views: Annotated[int | None, typer.Option(help=_h("SegmentOptions", "views"))] = None,
    tree_spacing: Annotated[
        float | None, typer.Option(help="Tree spacing along the rows (m); estimated when not given.")
    ] = None,
    row_spacing: Annotated[float | None, typer.Option(help="Distance between rows (m); estimated when not given.")] = None,
    tree_map: Annotated[
        Path | None, typer.Option(help="Grower's tree map: CSV x,y[,tree_id] or GeoJSON points (cloud coordinates).")
    ] = None,
    tree_vote: Annotated[
        bool | None, typer.Option("--tree-vote/--no-tree-vote", help=_h("SegmentOptions", "tree_vote"))
    ] = None,
    force: Force = False,
    dry_run: DryRun = False,
) -> None:
    """Hierarchical panoptic segmentation of the workspace's tiles, stitched into one cloud; trees
    delineated along the orchard's rows (or fixed by --tree-map)."""
    from orchard_yield.config import SegmentOptions
    from orchard_yield.stages.segment import run_segment

    opts = run_cli(SegmentOptions.build, model=str(model) if model else None,
                   colourless_model=str(colourless_model) if colourless_model else None, workers=workers, threads=threads,
                   device=device, precision=precision, views=views, tree_spacing=tree_spacing, row_spacing=row_spacing,
                   tree_map=str(tree_map) if tree_map else None, tree_vote=tree_vote)  # fmt: skip
    run_cli(run_segment, workspace, opts, cloud=cloud, force=force, dry_run=dry_run)


# ----------------------------------------------------------------------------- count
@app.command()
def count(
    workspace: Workspace,
    per_tree: Annotated[
        bool | None, typer.Option("--per-tree/--no-per-tree", help=_h("CountOptions", "per_tree"))
    ] = None,
    calibration: Annotated[Path | None, typer.Option(help=_h("CountOptions", "calibration"))] = None,
    density: Annotated[float | None, typer.Option(help=_h("CountOptions", "density"))] = None,
    min_diameter: Annotated[float | None, typer.Option(help=_h("CountOptions", "min_diameter"))] = None,
    max_diameter: Annotated[float | None, typer.Option(help=_h("CountOptions", "max_diameter"))] = None,
    min_points: Annotated[int | None, typer.Option(help=_h("CountOptions", "min_points"))] = None,
    min_fruit_points: Annotated[int | None, typer.Option(help=_h("CountOptions", "min_fruit_points"))] = None,
    min_p_fruit: Annotated[float | None, typer.Option(help=_h("CountOptions", "min_p_fruit"))] = None,
    fruit_verifier: Annotated[Path | None, typer.Option(help=_h("CountOptions", "fruit_verifier"))] = None,
    tree_prior: Annotated[float | None, typer.Option(help=_h("CountOptions", "tree_prior"))] = None,
    canopy_voxel: Annotated[float | None, typer.Option(help=_h("CountOptions", "canopy_voxel"))] = None,
    border_margin: Annotated[float | None, typer.Option(help=_h("CountOptions", "border_margin"))] = None,
    seed: Annotated[int | None, typer.Option(help=_h("CountOptions", "seed"))] = None,
    force: Force = False,
    dry_run: DryRun = False,
) -> None:
    """Fruits per tree, sizes and estimated yield."""
    from orchard_yield.config import CountOptions
    from orchard_yield.stages.count import run_count

    opts = run_cli(
        CountOptions.build, per_tree=per_tree, density=density,
        min_diameter=min_diameter, max_diameter=max_diameter, min_points=min_points, min_fruit_points=min_fruit_points,
        min_p_fruit=min_p_fruit, canopy_voxel=canopy_voxel, border_margin=border_margin,
        seed=seed, calibration=str(calibration) if calibration else None,
        fruit_verifier=str(fruit_verifier) if fruit_verifier else None, tree_prior=tree_prior,
    )  # fmt: skip
    run_cli(run_count, workspace, opts, force=force, dry_run=dry_run)


# ----------------------------------------------------------------------------- report
@app.command()
def report(
    workspaces: Annotated[list[Path] | None, typer.Argument(help="Workspaces with a finished count stage.")] = None,
    out: Annotated[Path | None, typer.Option("--out", "-o", help="Output folder (default: WS/report for one WS).")] = None,
    batch: Annotated[Path | None, typer.Option(
        help="Batch file of units (block, date, workspace[, rows]), e.g. pipelines/batch_blocks.yaml.")] = None,
    title: Annotated[str | None, typer.Option(help="Report title.")] = None,
    force: Force = False,
) -> None:
    """Batch reports (Parquet dataset, CSV, HTML) for many blocks, rows and dates."""
    from orchard_yield.config import ReportOptions
    from orchard_yield.stages.report import run_report

    opts = run_cli(ReportOptions.build, title=title, force=force)
    run_cli(run_report, workspaces or None, out, opts, batch=batch)


# ----------------------------------------------------------------------------- reconstruct
@app.command()
def reconstruct(
    images: Annotated[Path, typer.Argument(help="Folder of overlapping photos (JPG/PNG/TIFF) of one block, or a video.")],
    workspace: Workspace,
    sensor: Annotated[str | None, typer.Option(help="uav (flight) or ugv (ground robot sequence).")] = None,
    camera_params: Annotated[
        str | None, typer.Option(help="Calibrated intrinsics in image pixels, e.g. 'fx,fy,cx,cy' (kept fixed).")
    ] = None,
    camera_model: Annotated[str | None, typer.Option(help="COLMAP camera model (default: from the params).")] = None,
    scale_from: Annotated[
        str | None, typer.Option(help="Without GPS: 'height:1.5' (camera height, m) or 'distance:A.jpg,B.jpg,2.0'.")
    ] = None,
    matcher: Annotated[str | None, typer.Option(help="auto, exhaustive, sequential or spatial.")] = None,
    mapper: Annotated[str | None, typer.Option(help="incremental or global.")] = None,
    max_image_size: Annotated[int | None, typer.Option(help="SIFT works on images scaled to this longest side.")] = None,
    dense: Annotated[bool | None, typer.Option("--dense/--no-dense", help="Compute the dense cloud.")] = None,
    gps: Annotated[bool | None, typer.Option("--gps/--no-gps", help="Georeference with EXIF GPS (or IMAGES/gps.csv: name,lat,lon,alt).")] = None,
    crs: Annotated[str | None, typer.Option(help="enu (local, origin recorded) or utm.")] = None,
    config: Annotated[Path | None, typer.Option(
        help="YAML with reconstruct options (a `reconstruct:` mapping; `orchard-yield defaults` lists them).")] = None,
    threads: Annotated[int | None, typer.Option(help="CPU threads (default: all cores).")] = None,
    fps: Annotated[
        str | None, typer.Option(help="A video: frames kept per second (the sharpest of each), or 'motion'.")
    ] = None,
    force: Force = False,
    dry_run: DryRun = False,
) -> None:
    """Images to a metric, coloured point cloud with pycolmap Structure-from-Motion."""
    from orchard_yield.config import ReconstructOptions
    from orchard_yield.stages.reconstruct import parse_camera_params, run_reconstruct

    params = run_cli(parse_camera_params, camera_params)
    opts = run_cli(ReconstructOptions.from_config, config, sensor=sensor, camera_params=params,
                   camera_model=camera_model, scale_from=scale_from, matcher=matcher, mapper=mapper,
                   max_image_size=max_image_size, dense=dense, use_gps=gps, crs=crs, threads=threads,
                   video_fps=fps)  # fmt: skip
    run_cli(run_reconstruct, images, workspace, opts, force=force, dry_run=dry_run)


# ----------------------------------------------------------------------------- run
@app.command()
def run(
    input: Annotated[Path | None, typer.Argument(help="Folder of images, or a .ply/.las/.laz cloud.")] = None,
    workspace: Annotated[Path | None, typer.Option("--workspace", "-w", help="Workspace folder.")] = None,
    pipeline: Annotated[Path | None, typer.Option(help="Pipeline YAML (pipelines/*.yaml).")] = None,
    batch: Annotated[Path | None, typer.Option(help="Batch YAML: many blocks and dates, one report.")] = None,
    rerun_from: Annotated[str | None, typer.Option(help="Rerun this stage and every later one.")] = None,
    end_with: Annotated[str | None, typer.Option(help="Stop after this stage.")] = None,
    dask: Annotated[
        str | None, typer.Option(help="Dask scheduler ADDRESS, or local:N for N local worker processes.")
    ] = None,
    out: Annotated[Path | None, typer.Option(help="Report folder of a batch (default: from the batch file).")] = None,
    dry_run: DryRun = False,
) -> None:
    """The whole flow: reconstruct (images) or a cloud, then tile, segment, count and report."""
    from orchard_yield.config import load_pipeline
    from orchard_yield.pipeline import run_batch, run_pipeline
    from orchard_yield.runtime.progress import info

    if batch is not None:
        if input is not None or workspace is not None:
            _fail("--batch takes its inputs and workspaces from the batch file; drop INPUT and -w", 2)
        res = run_cli(run_batch, batch, rerun_from, end_with, dry_run, dask, out)
        if res.report:
            info(f"report: {res.report}")
        return
    if workspace is None:
        _fail("missing option -w/--workspace (the workspace folder of this block)", 2)
    spec = run_cli(load_pipeline, pipeline) if pipeline else None
    res = run_cli(run_pipeline, input, workspace, spec, pipeline, rerun_from, end_with, dry_run, dask)
    for o in res.outcomes:
        info(f"  {o.stage:<12} {o.action:<11} {o.reason}")
    if res.report:
        info(f"[bold green]report:[/] {res.report}")


# ----------------------------------------------------------------------------- defaults
@app.command()
def defaults() -> None:
    """Print every stage's options at their defaults, as a pipeline file (edit a copy, pass --pipeline)."""
    from orchard_yield.config import defaults_yaml

    typer.echo(defaults_yaml(), nl=False)


def main() -> None:
    try:
        app()
    except BrokenPipeError:
        sys.exit(1)


if __name__ == "__main__":
    main()
