"""Parameter ranges of randomised synthetic orchards (``synth --random``): one YAML file, validated
with pydantic (unknown keys, reversed intervals, negative weights are errors), and a ``Drawer`` that
draws every value from its range and records it under the range's path (``<tile>.params.json``).

Shipped files: ``ranges.yaml`` (training) and ``ranges_shifted.yaml`` (held-out test ranges, disjoint
from the training ones); ``--ranges`` takes either name or a path."""

from __future__ import annotations

import hashlib
import os
from pathlib import Path
from typing import Annotated

import numpy as np
from pydantic import AfterValidator, BaseModel, ConfigDict, Field, ValidationError

from orchard_yield.errors import InputError

HERE = Path(__file__).parent
SHIPPED = {"train": HERE / "ranges.yaml", "default": HERE / "ranges.yaml", "shifted": HERE / "ranges_shifted.yaml"}
FORMS = ("spindle", "wall", "v_trellis", "vase")
GROUND_TYPES = ("grass", "bare", "mulch")
MATERIALS = ("leaf", "apple", "bark", "soil", "grass", "pole", "net")


def _interval(v: tuple[float, float]) -> tuple[float, float]:
    if not (np.isfinite(v[0]) and np.isfinite(v[1])) or v[0] > v[1]:
        raise ValueError(f"interval [{v[0]}, {v[1]}] must be finite with lo <= hi")
    return v


def _unit(v: tuple[float, float]) -> tuple[float, float]:
    if v[0] < 0 or v[1] > 1:
        raise ValueError(f"[{v[0]}, {v[1]}] must lie in [0, 1]")
    return v


def _positive(v: tuple[float, float]) -> tuple[float, float]:
    if v[0] <= 0:
        raise ValueError(f"[{v[0]}, {v[1]}] must be > 0")
    return v


Interval = Annotated[tuple[float, float], AfterValidator(_interval)]
Unit = Annotated[tuple[float, float], AfterValidator(_interval), AfterValidator(_unit)]
Positive = Annotated[tuple[float, float], AfterValidator(_interval), AfterValidator(_positive)]
RGB = tuple[Unit, Unit, Unit]
Prob = Annotated[float, Field(ge=0, le=1)]
Weight = Annotated[float, Field(ge=0)]


class _M(BaseModel):
    model_config = ConfigDict(extra="forbid")


class Form(_M):
    weight: Weight
    tree_spacing: Positive
    height: Positive
    thickness: Positive | None = None  # wall: canopy depth across the row (m)
    v_angle: Interval | None = None  # v_trellis: lean of each arm from vertical (deg)
    scaffold_angle: Interval | None = None  # vase: scaffold limbs from vertical (deg)


class Age(_M):
    weight: Weight
    height_scale: Positive
    trunk_diameter: Positive
    leaf_density: Positive
    fruit_load: Interval
    gnarl: Interval


class Season(_M):
    weight: Weight
    leaf_rgb: RGB
    leaf_density: Positive
    grass_rgb: RGB


class SceneR(_M):
    tile_length: Positive
    row_spacing: Positive
    forms: dict[str, Form]
    ages: dict[str, Age]
    seasons: dict[str, Season]


class Variety(_M):
    weight: Weight
    base_rgb: RGB
    blush_rgb: RGB
    blush: Unit


class FruitR(_M):
    varieties: dict[str, Variety]
    diameter_mm: Positive
    diameter_spread: Interval
    apples_per_tree: Interval
    p_fruitless_scene: Prob
    p_fruitless_tree: Prob
    cluster: Unit


class GroundType(_M):
    weight: Weight
    strip: Interval
    tuft_density: Interval


class GroundR(_M):
    types: dict[str, GroundType]
    soil_rgb: RGB
    mulch_rgb: RGB
    slope_deg: Interval


class StructureR(_M):
    p_poles: Prob
    pole_spacing: Positive
    pole_height: Positive
    pole_radius: Positive
    wires: Interval
    p_hail_net: Prob
    net_cover: Unit
    net_height: Interval


class LightR(_M):
    sun_elevation: Interval
    sun_azimuth: Interval
    ambient: Interval
    direct: Interval
    shadow: Unit
    tint: Positive


class SensorR(_M):
    density: Positive
    range_noise: Positive
    mixed_pixels: Unit
    beam_divergence: Positive
    drift: Interval
    sfm_smear: Interval
    sfm_holes: Unit


class IntensityR(_M):
    reflectance: dict[str, Unit]
    range_exponent: Interval
    incidence_exponent: Interval
    noise: Interval


class Ranges(_M):
    name: str
    scene: SceneR
    fruit: FruitR
    ground: GroundR
    structure: StructureR
    light: LightR
    sensor: SensorR
    intensity: IntensityR


def _check(r: Ranges) -> None:
    def weights(what: str, d: dict, known: tuple[str, ...] | None = None) -> None:
        if known is not None and set(d) - set(known):
            raise ValueError(f"{what}: unknown {', '.join(sorted(set(d) - set(known)))} (known: {', '.join(known)})")
        if not d or sum(v.weight for v in d.values()) <= 0:
            raise ValueError(f"{what}: needs at least one entry with a positive weight")

    weights("scene.forms", r.scene.forms, FORMS)
    weights("scene.ages", r.scene.ages)
    weights("scene.seasons", r.scene.seasons)
    weights("fruit.varieties", r.fruit.varieties)
    weights("ground.types", r.ground.types, GROUND_TYPES)
    need = {"wall": "thickness", "v_trellis": "v_angle", "vase": "scaffold_angle"}
    for f, spec in r.scene.forms.items():
        if f in need and getattr(spec, need[f]) is None:
            raise ValueError(f"scene.forms.{f}: needs '{need[f]}'")
    missing = set(MATERIALS) - set(r.intensity.reflectance)
    if missing:
        raise ValueError(f"intensity.reflectance: missing {', '.join(sorted(missing))}")


def load_ranges(spec: str | os.PathLike | None = None) -> tuple[Ranges, dict, str]:
    """(validated ranges, their plain dict, sha256) for a shipped name or a YAML path.

    A file may start from another with ``extends: NAME_OR_PATH`` (a shipped name, or a path relative to
    the file; runtime.yamlfiles.read_yaml_extending; the merged chain must be a complete ranges file)
    and give only what differs: mappings merge key by key, any other value replaces the base's; without
    ``name:`` it keeps the base's name, hence its seeds and tile names. The sha256 is of the file's
    bytes, and for an extending file of those followed by its base's sha256 (a change of the base
    changes it)."""
    spec = "train" if spec is None else spec
    path = SHIPPED.get(str(spec), Path(spec))
    if not path.is_file():
        raise InputError(f"ranges file {spec} not found", f"pass a YAML path or one of {', '.join(SHIPPED)}")
    from orchard_yield.runtime.yamlfiles import read_yaml_extending

    raw, files = read_yaml_extending(path, "ranges file", "start from orchard_yield/synth/ranges.yaml", SHIPPED)
    sha = ""
    for f in reversed(files):  # a file's bytes, then its base's sha256 (a change of the base changes it)
        sha = hashlib.sha256(f.read_bytes() + sha.encode()).hexdigest()
    r = _validated(raw, str(path))
    return r, r.model_dump(mode="json"), sha


def _validated(raw: dict, where: str) -> Ranges:
    """``raw`` as Ranges (pydantic and the cross-field checks); one InputError line naming ``where``."""
    try:
        r = Ranges.model_validate(raw)
        _check(r)
    except ValidationError as exc:
        e = exc.errors()[0]
        loc = ".".join(str(p) for p in e["loc"])
        more = f" (+{len(exc.errors()) - 1} more)" if len(exc.errors()) > 1 else ""
        raise InputError(f"{where}: {loc}: {e['msg']}{more}", "fix the ranges file (see docs/synth.md)") from None
    except ValueError as exc:
        raise InputError(f"{where}: {exc}", "fix the ranges file (see docs/synth.md)") from None
    return r


class Drawer:
    """Draws from the ranges dict by dotted path and records every draw under that path."""

    def __init__(self, rng: np.random.Generator, ranges: dict) -> None:
        self.rng = rng
        self.ranges = ranges
        self.record: dict[str, object] = {}

    def spec(self, path: str):
        node = self.ranges
        for k in path.split("."):
            node = node[k]
        return node

    def _keep(self, path: str, value) -> None:
        if path in self.record:
            prev = self.record[path]
            self.record[path] = (prev if isinstance(prev, list) else [prev]) + [value]
        else:
            self.record[path] = value

    def uniform(self, path: str, size: int | None = None, record: bool = True):
        lo, hi = self.spec(path)
        v = self.rng.uniform(lo, hi, size)
        if record:
            self._keep(path, [float(x) for x in v] if size is not None else float(v))
        return v

    def rgb(self, path: str) -> np.ndarray:
        lim = np.array(self.spec(path), dtype=np.float64)
        v = self.rng.uniform(lim[:, 0], lim[:, 1])
        self._keep(path, [float(x) for x in v])
        return v

    def choice(self, path: str) -> str:
        d = self.spec(path)
        keys = list(d)
        w = np.array([d[k]["weight"] for k in keys], dtype=np.float64)
        k = keys[int(self.rng.choice(len(keys), p=w / w.sum()))]
        self._keep(path, k)
        return k

    def chance(self, path: str) -> bool:
        v = bool(self.rng.uniform() < float(self.spec(path)))
        self._keep(path, v)
        return v


# Parameter groups of the ranges files, for attributing a generalisation gap to one kind of change
# (benchmarks/bench_gap.py): each is a list of dotted paths whose values move together.
GROUPS: dict[str, tuple[str, ...]] = {
    "light": ("light",),
    "colour": ("scene.seasons", "fruit.varieties", "ground.soil_rgb", "ground.mulch_rgb"),
    "sensor": ("sensor", "intensity"),
    "geometry": ("scene.tile_length", "scene.row_spacing", "scene.forms", "scene.ages", "fruit.diameter_mm",
                 "fruit.diameter_spread", "fruit.apples_per_tree", "fruit.cluster", "ground.types",
                 "ground.slope_deg", "structure"),
}


def mix_ranges(base: str | os.PathLike, other: str | os.PathLike, paths: tuple[str, ...] | list[str],
               name: str | None = None) -> dict:
    """The ranges of ``base`` with the values under each dotted path of ``paths`` taken from ``other``
    (a whole sub-tree when the path names one), validated. ``name`` defaults to the base's name, so that
    (seeds mixing in the name) a tile of the mixed ranges is the base's tile with only those values
    changed, as far as the draws stay in step."""
    import copy

    _, a, _ = load_ranges(base)
    _, b, _ = load_ranges(other)
    out = copy.deepcopy(a)
    for path in paths:
        keys = path.split(".")
        src, dst = b, out
        for k in keys[:-1]:
            if k not in src or k not in dst:
                raise InputError(f"mix_ranges: no '{path}' in both ranges files")
            src, dst = src[k], dst[k]
        if keys[-1] not in src or keys[-1] not in dst:
            raise InputError(f"mix_ranges: no '{path}' in both ranges files")
        dst[keys[-1]] = copy.deepcopy(src[keys[-1]])
    out["name"] = name or a["name"]
    return _validated(out, f"ranges {base} mixed with {other}").model_dump(mode="json")


def _flat(d: dict, prefix: str = "") -> dict[str, object]:
    out: dict[str, object] = {}
    for k, v in d.items():
        p = f"{prefix}{k}"
        if isinstance(v, dict):
            out.update(_flat(v, p + "."))
        else:
            out[p] = v
    return out


def _fmt(v) -> str:
    if v is None:
        return "–"
    if isinstance(v, list) and v and isinstance(v[0], list):
        return " ".join(f"{lo:g}–{hi:g}" for lo, hi in v)
    if isinstance(v, list):
        return f"{v[0]:g}–{v[1]:g}"
    return f"{v:g}" if isinstance(v, float | int) else str(v)


def ranges_table(a: str = "train", b: str = "shifted") -> str:
    """Markdown table of two ranges files side by side (docs/synth.md is made from it)."""
    fa, fb = _flat(load_ranges(a)[1]), _flat(load_ranges(b)[1])
    fa.pop("name"), fb.pop("name")
    keys = [k for k in list(fa) + [k for k in fb if k not in fa] if fa.get(k) is not None or fb.get(k) is not None]
    rows = [f"| parameter | {a} | {b} |", "|---|---|---|"]
    rows += [f"| `{k}` | {_fmt(fa.get(k))} | {_fmt(fb.get(k))} |" for k in keys]
    return "\n".join(rows) + "\n"


if __name__ == "__main__":
    print(ranges_table(), end="")
