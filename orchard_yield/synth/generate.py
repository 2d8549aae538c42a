"""Top level of the simulator: tiles in the HOPS layout with per-tile ground-truth counts."""

from __future__ import annotations

import io
import json
import os
import zlib
from pathlib import Path

import numpy as np
import pandas as pd

from orchard_yield.cloud import PointCloud
from orchard_yield.errors import InputError
from orchard_yield.io.hops import SPLITS, write_tile
from orchard_yield.labels import APPLE
from orchard_yield.runtime.files import atomic_write_text
from orchard_yield.synth.scene import Scene, build_scene
from orchard_yield.synth.sensors import SENSOR_NAMES, simulate

VISIBLE_MIN_POINTS = 5
TREES_COLUMNS = ["tree_id", "trunk_instance", "trunk_base_x", "trunk_base_y", "trunk_base_z", "apples_total",
                 "apples_visible", "mean_apple_diameter_m"]  # fmt: skip


def _seeds(seed: int, split: str, index: int, sensor: str) -> tuple[np.random.SeedSequence, np.random.SeedSequence]:
    """(scene seed, sensor seed): the scene depends on seed, split and tile index only, so every
    sensor sees the same orchard for the same tile."""
    split_code = zlib.crc32(split.encode())
    scene_ss = np.random.SeedSequence([seed, split_code, index])
    sensor_ss = np.random.SeedSequence([seed, split_code, index, zlib.crc32(sensor.encode())])
    return scene_ss, sensor_ss


def tile_scene(seed: int, split: str = "train", index: int = 0, sensor: str = "TLS", n_trees: int | None = None,
               context_rows: int | None = None, ground_margin: float = 1.0, tree_spacing: float | None = None) -> Scene:
    """The scene of one tile (context rows by default for the UAV, whose obliques they occlude)."""
    scene_ss, _ = _seeds(seed, split, index, sensor)
    if context_rows is None:
        context_rows = 1 if sensor.upper() == "UAV" else 0
    return build_scene(scene_ss, n_trees=n_trees, context_rows=context_rows, ground_margin=ground_margin,
                       tree_spacing=tree_spacing)


def trees_table(scene: Scene, cloud: PointCloud) -> pd.DataFrame:
    """Per-tree truth: trunk base, apples generated, apples with >= 5 points in the cloud, mean diameter."""
    sem = cloud.fields["semantic"]
    inst = cloud.fields["instance"]
    counts = np.bincount(inst[sem == APPLE], minlength=int(scene.apples[:, 0].max(initial=0)) + 1)
    rows = []
    for tr in scene.trees:
        ap = scene.apples[scene.apples[:, 1] == tr.tree_id]
        ids = ap[:, 0].astype(int)
        vis = int(np.sum(counts[ids] >= VISIBLE_MIN_POINTS)) if len(ids) else 0
        rows.append({
            "tree_id": tr.tree_id, "trunk_instance": tr.trunk_instance,
            "trunk_base_x": round(float(tr.base[0]), 4), "trunk_base_y": round(float(tr.base[1]), 4),
            "trunk_base_z": round(float(tr.base[2]), 4), "apples_total": len(ids), "apples_visible": vis,
            "mean_apple_diameter_m": round(float(2 * ap[:, 5].mean()), 4) if len(ids) else 0.0,
        })  # fmt: skip
    return pd.DataFrame(rows, columns=TREES_COLUMNS)


def generate_tile(seed: int, sensor: str = "TLS", n_points: int = 300_000, split: str = "train", index: int = 0,
                  randomize: bool = False, n_trees: int | None = None,
                  tree_spacing: float | None = None) -> tuple[PointCloud, pd.DataFrame]:
    """One synthetic tile: (cloud with training-id fields semantic/instance/tree, trees table)."""
    sensor = sensor.upper()
    if sensor not in SENSOR_NAMES:
        raise InputError(f"unknown sensor '{sensor}'", f"use one of {', '.join(SENSOR_NAMES)}")
    scene = tile_scene(seed, split, index, sensor, n_trees=n_trees, tree_spacing=tree_spacing)
    _, sensor_ss = _seeds(seed, split, index, sensor)
    rng = np.random.default_rng(sensor_ss)
    if randomize:
        n_points = int(n_points * rng.uniform(0.6, 1.4))
    cloud = simulate(scene, sensor, n_points, rng, randomize=randomize)
    return cloud, trees_table(scene, cloud)


def random_tile_scene(seed: int, ranges: dict, split: str = "train", index: int = 0, sensor: str = "TLS",
                      context_rows: int | None = None, ground_margin: float = 1.0) -> Scene:
    """The randomised scene of one tile: drawn from ``ranges`` (a ``load_ranges`` dict); the seed mixes
    in the ranges' name, so training and shifted tiles of one seed differ."""
    from orchard_yield.synth.orchards import build_random_scene

    scene_ss, _ = _seeds(seed, split, index, sensor)
    ss = np.random.SeedSequence([*scene_ss.entropy, zlib.crc32(ranges["name"].encode())])
    if context_rows is None:
        context_rows = 1 if sensor.upper() == "UAV" else 0
    return build_random_scene(ss, ranges, context_rows=context_rows, ground_margin=ground_margin)


LIDAR = ("TLS", "UGV", "UAV")  # profiles that get an intensity field (the UAV as a LiDAR flight)


def generate_random_tile(seed: int, ranges: dict, sensor: str = "TLS", n_points: int = 300_000,
                         split: str = "train", index: int = 0, intensity: bool = True) -> tuple[PointCloud, pd.DataFrame, dict]:
    """One tile with scene and sensor effects drawn from ``ranges``: (cloud, trees table, params).
    ``params`` holds every drawn value under its ranges path (``draws``) and the per-tree truth."""
    from orchard_yield.synth.ranges import Drawer

    sensor = sensor.upper()
    if sensor not in SENSOR_NAMES:
        raise InputError(f"unknown sensor '{sensor}'", f"use one of {', '.join(SENSOR_NAMES)}")
    scene = random_tile_scene(seed, ranges, split, index, sensor)
    _, sensor_ss = _seeds(seed, split, index, sensor)
    sensor_ss = np.random.SeedSequence([*sensor_ss.entropy, zlib.crc32(ranges["name"].encode())])
    s_rng, s_eff, s_int = sensor_ss.spawn(3)
    rng = np.random.default_rng(s_rng)
    d = Drawer(np.random.default_rng(s_eff), ranges)
    effects = {k: float(d.uniform(f"sensor.{k}")) for k in ("density", "range_noise", "mixed_pixels",
                                                           "beam_divergence", "drift", "sfm_smear", "sfm_holes")}  # fmt: skip
    effects["rng"] = d.rng
    inten = None
    if intensity and sensor in LIDAR:
        di = Drawer(np.random.default_rng(s_int), ranges)
        inten = {"reflectance": {m: float(di.uniform(f"intensity.reflectance.{m}")) for m in ranges["intensity"]["reflectance"]},
                 **{k: float(di.uniform(f"intensity.{k}")) for k in ("range_exponent", "incidence_exponent", "noise")}}  # fmt: skip
        d.record.update(di.record)
        inten["rng"] = di.rng
    n = max(100, int(round(n_points * effects["density"])))
    cloud = simulate(scene, sensor, n, rng, randomize="ranges", effects=effects, intensity=inten)
    draws = {**scene.params["draws"], **d.record}
    p = scene.params
    params = {"ranges": ranges["name"], "seed": seed, "split": split, "index": index, "sensor": sensor,
              "points": len(cloud), "form": p["form"], "age": p["age"], "season": p["season"],
              "variety": p["variety"], "ground": p["ground"]["type"], "row_spacing": round(p["row_spacing"], 4),
              "tree_spacing": round(p["spacing"], 4), "n_trees": p["n_trees"], "fruitless_scene": p["fruitless_scene"],
              "intensity": inten is not None, "trees": p["trees"], "draws": _rounded(draws)}  # fmt: skip
    return cloud, trees_table(scene, cloud), params


def _rounded(v):
    if isinstance(v, float):
        return round(v, 6)
    if isinstance(v, list):
        return [_rounded(x) for x in v]
    if isinstance(v, dict):
        return {k: _rounded(x) for k, x in v.items()}
    if isinstance(v, np.floating | np.integer):
        return _rounded(v.item())
    return v


def tile_name(seed: int, sensor: str, index: int, randomize: bool = False, ranges: str | None = None) -> str:
    if ranges is not None:
        return f"synth_r-{ranges}_{sensor.lower()}_s{seed}_{index:04d}"
    return f"synth_{'rand_' if randomize else ''}{sensor.lower()}_s{seed}_{index:04d}"


def write_trees_csv(path: str | os.PathLike, df: pd.DataFrame) -> None:
    buf = io.StringIO()
    df.to_csv(buf, index=False, lineterminator="\n")
    atomic_write_text(path, buf.getvalue())


def generate(out: str | os.PathLike, sensor: str = "TLS", tiles: int = 1, seed: int = 0, split: str = "train",
             n_points: int = 300_000, randomize: bool = False, images: bool = False, preview: bool = False,
             n_images: int = 24, image_size: tuple[int, int] = (1024, 768), progress=None,
             ranges: str | os.PathLike | None = None, color: bool = True, intensity: bool = True,
             image_altitude: float = 20.0) -> list[Path]:
    """Write ``tiles`` tiles to ``out/<split>/<SENSOR>/<name>.ply`` (+ ``<name>.trees.csv``, and with
    ``preview`` ``<name>.preview.png``); with ``images`` also render UAV and UGV images of tile 0's
    scene to ``out/images/<uav|ugv>/`` with the COLMAP truth model in ``truth/`` (the UAV flying at
    ``image_altitude`` metres). Returns the tile paths.

    ``ranges`` (a shipped name such as ``train``/``shifted`` or a YAML path) draws every scene from
    those ranges (docs/synth.md), with an ``intensity`` field for the LiDAR profiles and the drawn
    values in ``<name>.params.json``; ``color=False`` writes the tiles without red/green/blue."""
    sensor = sensor.upper()
    if sensor not in SENSOR_NAMES:
        raise InputError(f"unknown sensor '{sensor}'", f"use one of {', '.join(SENSOR_NAMES)}")
    if split not in SPLITS:
        raise InputError(f"unknown split '{split}'", f"use one of {', '.join(SPLITS)}")
    if tiles < 1:
        raise InputError("--tiles must be at least 1")
    rdict = None
    if ranges is not None:
        from orchard_yield.synth.ranges import load_ranges

        _, rdict, rhash = load_ranges(ranges)
    out = Path(out)
    d = out / split / sensor
    paths = []
    for i in range(tiles):
        if rdict is not None:
            name = tile_name(seed, sensor, i, ranges=rdict["name"])
            cloud, df, params = generate_random_tile(seed, rdict, sensor, n_points, split, i, intensity=intensity)
            params["ranges_sha256"] = rhash
            params["color"] = color
            atomic_write_text(d / f"{name}.params.json", json.dumps(params, indent=1, sort_keys=True) + "\n")
        else:
            name = tile_name(seed, sensor, i, randomize)
            cloud, df = generate_tile(seed, sensor, n_points, split, i, randomize)
        p = d / f"{name}.ply"
        write_tile(p, cloud, color=color)
        write_trees_csv(d / f"{name}.trees.csv", df)
        if preview:
            from orchard_yield.synth.preview import write_preview

            write_preview(d / f"{name}.preview.png", cloud, title=f"{name} ({len(cloud):,} points)")
        paths.append(p)
        if progress is not None:
            progress(i + 1, tiles)
    if images:
        from orchard_yield.synth.images import render_views

        scene = tile_scene(seed, split, 0, "UAV", context_rows=2, ground_margin=30.0)
        w, h = image_size
        for kind in ("uav", "ugv"):
            render_views(scene, kind=kind, n_images=n_images, width=w, height=h, seed=seed,
                         out=out / "images" / kind, altitude=image_altitude)
    return paths
