"""The one configuration tree: every stage's options, the pipeline and batch files, and their loader.

Each default lives here and nowhere else. The command line passes only the options a user gave
(``Options.build`` drops ``None``), a pipeline YAML fills ``PipelineSpec.stages``, and each stage
records the options that decide its bytes in its manifest. ``orchard-yield defaults`` prints the
whole tree as YAML. Errors become one line: ``--name: what is wrong`` on the command line,
``FILE line N: 'stages.count.density': what is wrong`` in a YAML file.

Importing this module is cheap (pydantic and yaml only), so ``--help`` stays fast.
"""

from __future__ import annotations

import datetime as _dt
import math
import os
import re
from pathlib import Path
from typing import Any, Literal, TypeVar

from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from orchard_yield.errors import InputError, OrchardError

T = TypeVar("T", bound="Options")

DEFAULT_DENSITY = 0.808  # g/cm³, apple flesh
DEFAULT_MIN_P = 0.3  # fruit verifier files that record no operating point (the 0.1.0 file's F1-best on its val tiles)


def describe_error(exc: ValidationError, prefix: str = "--") -> tuple[str, str]:
    """(key, what) of the first error of a pydantic validation; ``--key-name`` for the command line."""
    from orchard_yield.runtime.yamlfiles import error_text

    loc, what = error_text(exc)
    key = ".".join(str(k) for k in loc)
    return (f"{prefix}{key.replace('_', '-')}" if prefix == "--" else key), what


class Options(BaseModel):
    """A stage's options: immutable, unknown keys refused, checked when built."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    @classmethod
    def build(cls: type[T], **given: Any) -> T:
        """The options with every value the user left out (``None``) at its default; one-line errors."""
        try:
            return cls(**{k: v for k, v in given.items() if v is not None})
        except ValidationError as exc:
            key, what = describe_error(exc)
            raise InputError(f"{key}: {what}") from None


def _positive(name: str, v: float, hi: float = math.inf, unit: str = "m") -> None:
    if not (isinstance(v, int | float) and math.isfinite(v) and 0 < v <= hi):
        rng = f"number in (0, {hi}] {unit}" if math.isfinite(hi) else f"positive number of {unit}"
        raise InputError(f"--{name.replace('_', '-')} must be a {rng} (got {v})")


# ============================================================================ reconstruct
CAMERA_MODELS = {"SIMPLE_PINHOLE": 3, "PINHOLE": 4, "SIMPLE_RADIAL": 4, "RADIAL": 5, "OPENCV": 8,
                 "OPENCV_FISHEYE": 8, "FULL_OPENCV": 12, "SIMPLE_RADIAL_FISHEYE": 4, "RADIAL_FISHEYE": 5}  # fmt: skip
_BY_COUNT = {3: "SIMPLE_PINHOLE", 4: "PINHOLE", 5: "RADIAL", 8: "OPENCV", 12: "FULL_OPENCV"}


class ReconstructOptions(Options):
    """Photos (or a video) → metric, coloured cloud (orchard_yield.stages.reconstruct)."""

    model_config = ConfigDict(extra="forbid", frozen=False)  # the validator fills camera_model

    sensor: Literal["uav", "ugv"] = Field("uav", description="uav (flight) or ugv (ground robot sequence)")
    camera_model: str | None = Field(None, description="COLMAP camera model; None: SIMPLE_RADIAL or from the params")
    camera_params: list[float] | None = Field(None, description="calibrated intrinsics in image pixels (kept fixed)")
    refine_intrinsics: bool | None = Field(None, description="None: refine unless camera_params are given")
    matcher: Literal["auto", "exhaustive", "sequential", "spatial"] = Field(
        "auto", description="auto: UGV sequential, ≤ exhaustive_max_images exhaustive, GPS spatial")
    exhaustive_max_images: int = Field(80, ge=2)
    sequential_overlap: int = Field(10, ge=1, description="neighbours matched in a sequence (plus quadratic steps)")
    max_ratio: float = Field(0.8, gt=0, le=1, description="SIFT ratio test")
    mapper: Literal["incremental", "global"] = "incremental"
    join_models: bool = Field(True, description="incremental: frames left out of the largest model (a gap in a "
                              "drive) are registered into it with relaxed thresholds")
    max_image_size: int = Field(1600, ge=64, description="SIFT works on images scaled to this longest side (px)")
    max_num_features: int = Field(8192, ge=100)
    use_gps: bool = Field(True, description="EXIF GPS (or IMAGES/gps.csv) → similarity to local metric coordinates")
    crs: Literal["enu", "utm"] = Field("enu", description="enu (local, origin recorded) or utm (offset recorded)")
    gps_max_error: float = Field(5.0, gt=0, description="metres, RANSAC threshold of the GPS alignment")
    gps_max_scale_error: float = Field(0.05, gt=0, description="GPS fixes the scale only when this sure of it")
    scale_from: str | None = Field(None, description="without GPS: height:H (camera height, m) or distance:A,B,D")
    video_fps: float | Literal["motion"] = Field(
        2.0, description="a video: frames kept per second (the sharpest of each slot), or motion")
    video_motion: float = Field(0.08, gt=0, lt=1, description="video_fps motion: keep a frame once the median "
                                "optical flow since the last kept one reaches this × the image size")
    video_min_sharpness: float = Field(0.5, ge=0, description="a video: drop frames below this × the median sharpness")
    dense: bool = Field(True, description="compute the dense cloud")
    dense_max_image_size: int = Field(640, ge=64)
    dense_neighbours: int = Field(2, ge=1, le=6)
    dense_voxel: float | None = Field(None, description="metres; None: about 1.5 dense pixels on the ground")
    min_images: int = Field(3, ge=2)
    min_registered_fraction: float = Field(0.5, ge=0, le=1)
    seed: int = 0
    threads: int | None = Field(None, description="CPU threads; None: all cores. 1 gives the closest clouds run "
                                "to run (pycolmap's parallel steps are not deterministic; docs/benchmarks.md)")
    step_timeout_s: float | None = None

    @field_validator("camera_model")
    @classmethod
    def _model(cls, v: str | None) -> str | None:
        if v is None:
            return v
        v = v.upper()
        if v not in CAMERA_MODELS:
            raise ValueError(f"unknown camera model {v}; use one of {', '.join(CAMERA_MODELS)}")
        return v

    @model_validator(mode="after")
    def _params(self) -> ReconstructOptions:
        if self.camera_params is not None:
            n = len(self.camera_params)
            if not all(math.isfinite(x) for x in self.camera_params) or self.camera_params[0] <= 0:
                raise ValueError("camera params must be finite numbers with a positive focal length")
            if self.camera_model is None:
                if n not in _BY_COUNT:
                    raise ValueError(f"{n} camera params match no camera model; give --camera-model too")
                self.camera_model = _BY_COUNT[n]
            elif CAMERA_MODELS[self.camera_model] != n:
                raise ValueError(f"camera model {self.camera_model} takes {CAMERA_MODELS[self.camera_model]} "
                                 f"params, got {n}")  # fmt: skip
        if self.camera_model is None:
            self.camera_model = "SIMPLE_RADIAL"
        if self.video_fps != "motion" and not self.video_fps > 0:
            raise ValueError("video_fps must be a positive number of frames per second, or motion")
        from orchard_yield.photogrammetry.georef import parse_scale_from

        try:
            parse_scale_from(self.scale_from)
        except InputError as exc:
            raise ValueError(exc.message) from None
        return self

    @classmethod
    def from_config(cls, path: str | os.PathLike | None = None, **overrides: Any) -> ReconstructOptions:
        """A YAML file of options (``reconstruct:`` mapping or top level) when given, then ``overrides``."""
        data: dict[str, Any] = {}
        if path:
            doc = read_yaml(path, "config")
            data = dict(doc.get("reconstruct", doc))
        data.update({k: v for k, v in overrides.items() if v is not None})
        try:
            return cls(**data)
        except ValidationError as exc:
            key, what = describe_error(exc, prefix="")
            raise InputError(f"reconstruct option {key or 'options'}: {what}") from None


# ============================================================================ tile
class TileOptions(Options):
    """A big cloud → overlapping XY tiles (orchard_yield.stages.tile). The network voxelizes each tile
    at its model's voxel size (``model.voxel_size``): there is no second voxel size here."""

    tile_size: float = Field(16.0, description="tile core edge in metres (XY)")
    # 2 m of buffer each side holds a whole crown around every core point, so objects cut by a core
    # border are seen whole by the tiles on both sides (docs/workspace.md)
    overlap: float = Field(4.0, description="overlap between neighbouring tiles in metres, half on each side")
    chunk_points: int = Field(2_000_000, ge=1000, description="points read per chunk (bounds memory, not the result)")

    @model_validator(mode="after")
    def _check(self) -> TileOptions:
        _positive("tile_size", self.tile_size, unit="metres")
        if not (math.isfinite(self.overlap) and 0 <= self.overlap < 2 * self.tile_size):  # a buffer reaches one tile
            raise InputError(f"--overlap must be ≥ 0 and smaller than twice --tile-size "
                             f"(got overlap {self.overlap}, tile {self.tile_size})")  # fmt: skip
        return self


# ============================================================================ segment
class SegmentOptions(Options):
    """Tiles → one labelled cloud, trees and rows (orchard_yield.stages.segment); ``workers`` and
    ``chunk_points`` do not change the results."""

    model: str | None = Field(None, description="model file (.pt) or a shipped model by name (default, wide, "
                              "colourless); default: the shipped model, or for a cloud without colour the "
                              "colourless model (colourless_model)")
    colourless_model: str | None = Field(
        None, description="model for clouds without colour when `model` is not given; default: the shipped "
        "orchard_yield/models/colourless.pt when it exists (else the colour model on uniform grey)")
    device: Literal["auto", "cpu", "cuda"] = Field("auto", description="auto, cpu or cuda")
    precision: Literal["float32", "bfloat16", "auto"] = Field(
        "float32", description="the network's convolutions: float32, bfloat16 (~1.5x faster on CPU, metrics "
        "within 0.5 points in docs/model-card.md) or auto (bfloat16 where a probe finds it faster)")
    views: int = Field(1, ge=1, le=16, description="test-time augmentation: class probabilities and tree/fruit "
                       "offsets averaged over this many copies of each tile turned about the vertical; about this "
                       "many times the network time (docs/model-card.md, 'Test-time augmentation')")
    workers: int = Field(1, ge=1, le=256, description="tiles segmented in parallel processes")
    threads: int = Field(1, ge=1, le=256, description="torch CPU threads per tile (part of the result key)")
    min_overlap: float = Field(0.5, gt=0, le=1, description="overlap coefficient that merges two tiles' instances")
    min_shared_points: int = Field(3, ge=1, description="shared points needed to merge two tiles' instances")
    preview_points: int = Field(2_000_000, ge=1000, description="at most this many points per preview cloud")
    tree_spacing: float | None = Field(None, gt=0.2, le=20, description="in-row tree spacing (m); estimated when None")
    row_spacing: float | None = Field(None, gt=0.5, le=50, description="distance between rows (m); estimated when None")
    tree_map: str | None = Field(None, description="grower's tree map (CSV x,y[,tree_id] or GeoJSON), hashed as an input")
    tree_vote: bool = Field(True, description="the network's tree clusters vote for fruit near a tree border")
    chunk_points: int = Field(2_000_000, ge=1000, description="rows per chunk when writing outputs")

    def key_options(self, device: str, precision: str) -> dict[str, Any]:
        """The options that decide the output bytes (the model file is an input, hashed); ``device`` and
        ``precision`` as resolved for the run (not "auto")."""
        return {"device": device, "threads": self.threads, "min_overlap": self.min_overlap,
                "min_shared_points": self.min_shared_points, "preview_points": self.preview_points,
                "tree_spacing": self.tree_spacing, "row_spacing": self.row_spacing,
                "tree_vote": self.tree_vote,
                # float32 and one view (the defaults) stay out of the key: older workspaces stay valid
                **({"precision": precision} if precision != "float32" else {}),
                **({"views": self.views} if self.views != 1 else {})}  # fmt: skip


# ============================================================================ count
class CountOptions(Options):
    """Labelled cloud → fruits per tree, sizes, kilograms (orchard_yield.stages.count)."""

    per_tree: bool = Field(True, description="write per_tree.parquet|csv")
    density: float = Field(DEFAULT_DENSITY, description="fruit density in g/cm³ (mass = density × sphere volume)")
    min_diameter: float = Field(0.05, description="smallest plausible fruit diameter (m), sphere-fit prior")
    max_diameter: float = Field(0.10, description="largest plausible fruit diameter (m)")
    fit_tolerance: float = 0.004  # m, RANSAC inlier distance (floor; the noise scale inflates it)
    noise: float | None = None  # m, point noise scale; None = estimated from the apple points (sizing.py)
    noise_model: str = "line_of_sight"  # noise along the sensor's rays (radial on a fruit's cap) or "isotropic"
    max_diameter_sd: float = 0.006  # m, a fruit whose diameter is less certain than this is not sized
    min_cap_deg: float = 60.0  # degrees, a fruit seen over a smaller cap is not sized
    size_min_points: int = 8  # fewer points: not sized
    merge_extent: float = 1.35  # × the diameter range's middle: a wider instance is tested for merged fruit
    max_merged: int = 3  # most fruits one instance may hold (1 = never split)
    oversized: bool = True  # sizes far above the block's (merged or smeared instances) are not measurements (sizing.py)
    bootstrap: int = 8  # parametric-bootstrap refits per fruit that correct a one-sided view's noise bias (0 = off)
    size_classes: tuple[float, ...] = (60.0, 65.0, 70.0, 75.0, 80.0, 85.0, 90.0)  # mm, class edges
    min_points: int = Field(5, description="apple instances with fewer points are not counted")
    min_fruit_points: int = Field(30, description="fruits with fewer points are flagged low-point")
    low_point_fraction: float = 0.3  # a tree with more low-point fruits than this is flagged
    canopy_voxel: float = Field(0.05, description="voxel edge for canopy volume (m)")
    base_band: float = 0.05  # m
    border_margin: float = Field(0.75, description="a trunk closer to the scan border is flagged (m)")
    orphan_radius: float = 2.0  # m, orphans counted around each tree
    orphan_fraction: float = 0.2  # more orphans nearby than this × n_fruits (and ≥ 3) → flagged
    low_confidence: float = 0.5
    uncertain_p: float = 0.8  # fruit whose tree assignment confidence is below this widen the count interval
    min_p_fruit: float | None = Field(None, description="apple instances the fruit verifier gives a lower "
                                      "p_fruit are not counted (0 counts all; default: the verifier file's "
                                      "operating point, chosen on its val tiles)")
    fruit_verifier: str | None = Field(None, description="fruit verifier file (.json, training.fruit_verifier); "
                                       "default: the shipped orchard_yield/models/fruit_verifier.json; a relative "
                                       "path is from the current folder (as model and calibration); hashed as "
                                       "an input, not an option")
    tree_prior: float | None = Field(None, ge=0, allow_inf_nan=False, description="adapt the verifier's p to "
                                     "each tree's estimated share of real fruit, with this many pseudo-candidates "
                                     "pulling a tree's share to its cloud's and the cloud's to the verifier's prior "
                                     "(0 = off; default: the verifier file's, 20 for the shipped one, "
                                     "docs/model-card.md)")
    calibration_radius: float = 1.0  # m, hand-count position → nearest trunk
    seed: int = Field(0, description="random seed (sphere fits, bootstrap)")
    calibration: str | None = Field(None, description="hand counts CSV (tree_id,hand_count or x,y,hand_count); "
                                    "hashed as an input, not an option")
    chunk_points: int = Field(2_000_000, ge=1000)

    @field_validator("size_classes", mode="before")
    @classmethod
    def _classes(cls, edges: Any) -> tuple[float, ...]:
        """Strictly increasing finite edges in mm (at least one)."""
        try:
            e = tuple(float(v) for v in edges)
        except (TypeError, ValueError):
            raise InputError(f"size classes must be numbers in mm (got {edges!r})") from None
        if not e or not all(math.isfinite(v) and 0 < v < 500 for v in e) or any(b <= a for a, b in zip(e, e[1:])):
            raise InputError(f"size class edges must increase strictly, in (0, 500) mm (got {list(e)})",
                             "e.g. 60,65,70,75,80,85,90")  # fmt: skip
        return e

    @model_validator(mode="after")
    def _check(self) -> CountOptions:  # noqa: C901 (one check per option, in the order of the fields)
        o = self
        _positive("density", o.density, 2.0, "g/cm³")
        for name, hi in (("canopy_voxel", 1), ("base_band", 2), ("border_margin", 20), ("orphan_radius", 20),
                         ("fit_tolerance", 0.05), ("calibration_radius", 10), ("max_diameter_sd", 0.1)):  # fmt: skip
            _positive(name, getattr(o, name), hi)
        if not (0.005 <= o.min_diameter < o.max_diameter <= 0.5):
            raise InputError(f"fruit diameter prior must satisfy 0.005 ≤ min < max ≤ 0.5 m "
                             f"(got --min-diameter {o.min_diameter}, --max-diameter {o.max_diameter})",
                             "apples are about 0.05–0.10 m")  # fmt: skip
        for name in ("low_point_fraction", "orphan_fraction", "low_confidence", "uncertain_p", "min_p_fruit"):
            v = getattr(o, name)
            if v is None:  # min_p_fruit: the verifier file's
                continue
            if not (math.isfinite(v) and 0 <= v <= 1):
                raise InputError(f"--{name.replace('_', '-')} must be between 0 and 1 (got {v})")
        if not 1 <= o.min_points <= 10_000:
            raise InputError(f"--min-points must be between 1 and 10000 (got {o.min_points})")
        if o.min_fruit_points < 0:
            raise InputError(f"--min-fruit-points must be ≥ 0 (got {o.min_fruit_points})")
        if o.noise is not None and not (isinstance(o.noise, int | float) and 0 < o.noise <= 0.1):
            raise InputError(f"--noise must be a number in (0, 0.1] m or unset (got {o.noise})")
        if o.noise_model not in ("line_of_sight", "isotropic"):
            raise InputError(f"noise model must be line_of_sight or isotropic (got {o.noise_model!r})")
        if not (math.isfinite(o.min_cap_deg) and 0 <= o.min_cap_deg <= 360):
            raise InputError(f"--min-cap-deg must be between 0 and 360 (got {o.min_cap_deg})")
        if not 0 <= o.bootstrap <= 200:
            raise InputError(f"bootstrap refits must be between 0 and 200 (got {o.bootstrap})")
        if not 6 <= o.size_min_points <= 10_000:
            raise InputError(f"--size-min-points must be between 6 and 10000 (got {o.size_min_points})")
        if not (math.isfinite(o.merge_extent) and 1 < o.merge_extent <= 10) or not 1 <= o.max_merged <= 10:
            raise InputError(f"merged fruit: need 1 < merge_extent ≤ 10 and 1 ≤ max_merged ≤ 10 "
                             f"(got {o.merge_extent}, {o.max_merged})")  # fmt: skip
        return o


# ============================================================================ report
class ReportOptions(Options):
    """Counts of one or many workspaces → Parquet dataset, CSV, HTML (orchard_yield.stages.report)."""

    title: str | None = Field(None, description="report title")
    force: bool = Field(False, description="per-workspace report: rerun even when up to date")


# ============================================================================ pipeline and batch files
class StageOptions(BaseModel):
    """The options of every stage, each at its defaults unless a pipeline file sets them."""

    model_config = ConfigDict(extra="forbid")

    reconstruct: ReconstructOptions = Field(default_factory=ReconstructOptions)
    tile: TileOptions = Field(default_factory=TileOptions)
    segment: SegmentOptions = Field(default_factory=SegmentOptions)
    count: CountOptions = Field(default_factory=CountOptions)
    report: ReportOptions = Field(default_factory=ReportOptions)

    @model_validator(mode="before")
    @classmethod
    def _empty_sections(cls, d: Any) -> Any:  # `count:` with nothing under it: the defaults
        return {k: ({} if v is None else v) for k, v in d.items()} if isinstance(d, dict) else d


class PipelineSpec(BaseModel):
    """A pipeline file (pipelines/*.yaml): a name, what input it expects, per-stage options."""

    model_config = ConfigDict(extra="forbid")

    name: str = "default"
    description: str | None = None
    input: Literal["images", "cloud"] | None = None  # checked against the input when given
    stages: StageOptions = Field(default_factory=StageOptions)


_SAFE_BLOCK = re.compile(r"^[A-Za-z0-9][A-Za-z0-9 ._+-]{0,63}$")


class BatchUnit(BaseModel):
    """One block on one date: its workspace, and for ``run --batch`` its input (images or a cloud)."""

    model_config = ConfigDict(extra="forbid")

    block: str
    date: str
    workspace: str
    input: str | None = None
    rows: list[int] | None = None
    pipeline: str | None = None

    @field_validator("block", mode="before")
    @classmethod
    def _block(cls, v: Any) -> str:
        b = str(v).strip()
        if not _SAFE_BLOCK.match(b):
            raise ValueError(f"block name {v!r} is not usable in file names (letters, digits, space, . _ + -)")
        return b

    @field_validator("date", mode="before")
    @classmethod
    def _iso(cls, v: Any) -> str:
        if isinstance(v, _dt.datetime):
            return v.date().isoformat()
        if isinstance(v, _dt.date):
            return v.isoformat()
        try:
            return _dt.date.fromisoformat(str(v).strip()).isoformat()
        except ValueError:
            raise ValueError(f"date {v!r} is not a date; write YYYY-MM-DD") from None

    @field_validator("rows", mode="before")
    @classmethod
    def _rows(cls, v: Any) -> list[int] | None:
        if v is None:
            return None
        v = [v] if isinstance(v, int) and not isinstance(v, bool) else v
        if not isinstance(v, list) or not v or not all(isinstance(r, int) and not isinstance(r, bool) and r >= 1
                                                       for r in v):  # fmt: skip
            raise ValueError(f"rows must be a list of row numbers ≥ 1 (got {v!r})")
        return sorted(set(v))


class BatchSpec(BaseModel):
    """A batch file (pipelines/batch_blocks.yaml): blocks and dates, each one workspace; ``run --batch`` runs
    the pipeline on each unit's input, ``report --batch`` reports the finished ones. Paths are relative to
    the file."""

    model_config = ConfigDict(extra="forbid")

    name: str = "batch"
    pipeline: str | None = None  # needed by run --batch (a unit may name its own)
    title: str | None = None
    out: str = "report"
    units: list[BatchUnit] = Field(min_length=1)


# ============================================================================ YAML with line numbers
M = TypeVar("M", bound=BaseModel)


def read_yaml(path: str | os.PathLike, what: str = "file") -> dict[str, Any]:
    from orchard_yield.runtime.yamlfiles import read_yaml as read

    return read(path, what, "see pipelines/ for ready files")


def load_yaml_model(path: str | os.PathLike, model: type[M], what: str = "file") -> M:
    """Parse ``path`` into ``model``; an error names the bad key and its line (a stage's own check, e.g.
    overlap against tile size, names the stage)."""
    from orchard_yield.runtime import yamlfiles

    path = Path(path)
    data, node = yamlfiles.read_yaml_node(path, what, "see pipelines/ for ready files")
    try:
        return model.model_validate(data)
    except ValidationError as exc:
        raise yamlfiles.validation_error(path, node, exc) from None
    except OrchardError as exc:  # raised by a stage's own check
        stage = next((s for s in StageOptions.model_fields if isinstance(data.get("stages"), dict)
                      and s in data["stages"] and _fails(s, data["stages"][s])), None)  # fmt: skip
        line = yamlfiles.line_of(node, ("stages", stage)) if stage else None
        where = f"{path} line {line}: stages.{stage}: " if stage else f"{path}: "
        raise InputError(f"{where}{exc.message}", exc.hint or "fix the key or its value") from None


def _fails(stage: str, d: Any) -> bool:
    try:
        StageOptions.model_fields[stage].annotation(**(d or {}))
    except Exception:  # noqa: BLE001 (any failure marks the stage to blame)
        return True
    return False


def load_pipeline(path: str | os.PathLike) -> PipelineSpec:
    return load_yaml_model(path, PipelineSpec, "pipeline file")


def load_batch(path: str | os.PathLike) -> BatchSpec:
    return load_yaml_model(path, BatchSpec, "batch file")


def defaults_yaml() -> str:
    """Every option of every stage at its default, as a pipeline file."""
    import yaml

    tree = PipelineSpec().model_dump(mode="json")
    tree["stages"]["reconstruct"]["camera_model"] = None  # the validator fills it; unset, it follows camera_params
    return yaml.safe_dump(tree, sort_keys=False, allow_unicode=True)
