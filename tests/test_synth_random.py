"""Randomised synthetic orchards (issue 16): draws within the ranges, reproducibility, fruitless
trees and scenes, LiDAR intensity, colourless tiles, the shifted ranges, bad ranges files, and the
default generator's bytes unchanged."""

from __future__ import annotations

import json
import re

import numpy as np
import pytest

from orchard_yield.io.hops import read_tile
from orchard_yield.labels import APPLE
from orchard_yield.synth import generate
from orchard_yield.synth.generate import generate_random_tile
from orchard_yield.synth.ranges import load_ranges

N = 4000


@pytest.fixture(scope="module")
def train_ranges():
    return load_ranges("train")[1]


def _spec(ranges: dict, path: str):
    node = ranges
    for k in path.split("."):
        node = node[k]
    return node


def _check_draw(ranges: dict, path: str, value) -> None:
    spec = _spec(ranges, path)
    values = value if isinstance(value, list) and not (isinstance(spec, list) and isinstance(spec[0], list)) else [value]
    if isinstance(spec, list) and isinstance(spec[0], list):  # RGB: one interval per channel
        for v in (value if isinstance(value[0], list) else [value]):
            assert all(lo <= x <= hi for x, (lo, hi) in zip(v, spec)), (path, v, spec)
    elif isinstance(spec, list):
        assert all(spec[0] <= v <= spec[1] for v in values), (path, value, spec)
    elif isinstance(spec, dict):  # a category
        assert all(v in spec and spec[v]["weight"] > 0 for v in values), (path, value)
    else:  # a probability: the draw is a yes/no
        assert all(isinstance(v, bool) for v in values), (path, value)


def test_random_draws_within_ranges(tmp_path, train_ranges):
    paths = generate(tmp_path, "TLS", tiles=3, seed=5, split="train", n_points=N, ranges="train")
    forms = set()
    for p in paths:
        prm = json.loads(p.with_suffix(".params.json").read_text())
        assert prm["ranges"] == "train" and prm["intensity"] and prm["color"]
        draws = prm["draws"]
        for key in ("scene.row_spacing", "scene.forms", "scene.ages", "scene.seasons", "fruit.varieties",
                    "fruit.diameter_mm", "ground.types", "ground.slope_deg", "light.sun_elevation",
                    "sensor.density", "sensor.range_noise", "intensity.range_exponent"):  # fmt: skip
            assert key in draws, key
        for path, v in draws.items():
            _check_draw(train_ranges, path, v)
        form = draws["scene.forms"]
        forms.add(form)
        assert train_ranges["scene"]["forms"][form]["tree_spacing"][0] <= prm["tree_spacing"]
        c = read_tile(p)
        assert c.fields["intensity"].dtype == np.float32 and 0 <= c.fields["intensity"].min()
        assert c.fields["intensity"].max() <= 1
        # the tile's width across the row follows the drawn row spacing
        assert np.ptp(c.xyz[:, 1]) <= prm["row_spacing"] + 0.1  # + noise and drift
        df = __import__("pandas").read_csv(p.with_suffix(".trees.csv"))
        assert len(df) == prm["n_trees"] == len(prm["trees"])
        d = df.mean_apple_diameter_m[df.apples_total > 0]
        assert np.all(np.abs(1000 * d - draws["fruit.diameter_mm"]) < 8)  # per-tree mean near the orchard's
    assert len(forms) >= 2  # several forms from a few seeds


def test_random_same_seed_same_bytes(tmp_path):
    a = generate(tmp_path / "a", "UGV", tiles=1, seed=2, n_points=N, ranges="train")[0]
    b = generate(tmp_path / "b", "UGV", tiles=1, seed=2, n_points=N, ranges="train")[0]
    assert a.read_bytes() == b.read_bytes()
    assert a.with_suffix(".params.json").read_bytes() == b.with_suffix(".params.json").read_bytes()
    c = generate(tmp_path / "c", "UGV", tiles=1, seed=3, n_points=N, ranges="train")[0]
    assert c.read_bytes() != a.read_bytes()


# The default (non-random) generator's tile for seed 7, val, 3000 points, as issue 16 found it: points per
# class (unknown, ground, canopy, apple, trunk, pole), instances, xyz mean and spread (m), mean colour.
# Not the bytes: Open3D's ray casting and NumPy's floating point differ in the last bits between library
# versions (the bytes recorded on 2026-12-16 no longer come out on 2026-12-18's packages, same code), and
# a test that fails on a library update says nothing about the generator. A change of the scenes moves
# these by far more than the tolerances.
DEFAULT_TILE = {
    "TLS": ([0, 1514, 1386, 63, 22, 15], 63, [1.9737, 0.1107, 0.892], [1.2191, 0.6332, 0.944], [58.01, 80.2, 34.28]),
    "UGV": ([0, 609, 2079, 137, 109, 66], 69, [2.0863, 0.1094, 0.8672], [1.2051, 0.4439, 0.4732], [44.41, 75.89, 28.85]),
}


@pytest.mark.parametrize("sensor", ["TLS", "UGV"])
def test_default_generation_unchanged(tmp_path, sensor):
    p = generate(tmp_path, sensor, tiles=1, seed=7, split="val", n_points=3000)[0]
    c = read_tile(p)
    per_class, instances, mean, spread, rgb = DEFAULT_TILE[sensor]
    assert len(c.xyz) == 3000
    assert np.abs(np.bincount(c.fields["semantic"].astype(int), minlength=6) - per_class).max() <= 15
    assert abs(len(np.unique(c.fields["instance"])) - instances) <= 1
    assert np.allclose(c.xyz.mean(axis=0), mean, atol=0.01) and np.allclose(c.xyz.std(axis=0), spread, atol=0.01)
    assert np.allclose(c.colors.astype(float).mean(axis=0), rgb, atol=1.0)
    assert not p.with_suffix(".params.json").exists()


def _find_seed(ranges: dict, want, sensor="TLS", tries=40):
    from orchard_yield.synth.generate import random_tile_scene

    for seed in range(tries):
        scene = random_tile_scene(seed, ranges, "train", 0, sensor)
        if want(scene):
            return seed, scene
    raise AssertionError("no seed found")


def test_fruitless_trees_and_scene(train_ranges):
    r = json.loads(json.dumps(train_ranges))
    r["fruit"]["p_fruitless_tree"] = 0.5
    r["fruit"]["apples_per_tree"] = [60.0, 100.0]
    r["scene"]["ages"] = {"mature": r["scene"]["ages"]["mature"]}
    seed, scene = _find_seed(r, lambda s: any(t["fruitless"] for t in s.params["trees"])
                             and not all(t["fruitless"] for t in s.params["trees"]))  # fmt: skip
    cloud, df, prm = generate_random_tile(seed, r, "TLS", N)
    bare = {t["tree_id"] for t in prm["trees"] if t["fruitless"]}
    sem, tree = cloud.fields["semantic"], cloud.fields["tree"]
    assert bare and not np.any(np.isin(tree[sem == APPLE], list(bare)))
    assert np.any(sem == APPLE)  # the others carry fruit
    assert all(row.apples_total == 0 for row in df.itertuples() if row.tree_id in bare)
    r["fruit"]["p_fruitless_scene"] = 1.0
    cloud, df, prm = generate_random_tile(0, r, "UAV", N)
    assert prm["fruitless_scene"] and not np.any(cloud.fields["semantic"] == APPLE)
    assert (df.apples_total == 0).all()


def test_intensity_falls_with_range_on_a_flat_target():
    """A flat wall seen square-on from 1..12 m: intensity decreases with range (noise off)."""
    from orchard_yield.synth.scene import MAT_LEAF, Scene
    from orchard_yield.synth.sensors import cast, lidar_intensity

    v = np.array([[0, -20, -20], [0, 20, -20], [0, 20, 20], [0, -20, 20]], dtype=np.float32)
    t = np.array([[0, 1, 2], [0, 2, 3]], dtype=np.uint32)
    scene = Scene(v, t, np.full((4, 3), 0.5, np.float32), np.full(2, 3), np.zeros(2, int), np.zeros(2, int),
                  np.full(2, MAT_LEAF), np.zeros((0, 6)), [], np.array([-50, 50, -50, 50, -50, 50.0]), 1, {})  # fmt: skip
    ranges = np.arange(1.0, 13.0)
    h = cast(scene, np.column_stack([-ranges, np.zeros_like(ranges), np.zeros_like(ranges)]),
             np.tile([1.0, 0.0, 0.0], (len(ranges), 1)), in_box=False)  # fmt: skip
    assert np.allclose(h.t, ranges, atol=1e-4)
    par = {"reflectance": dict.fromkeys(("leaf", "apple", "bark", "soil", "grass", "pole", "net"), 0.5), "range_exponent": 1.5, "incidence_exponent": 1.0, "noise": 0.0}
    i = lidar_intensity(scene, h, par, "TLS", np.random.default_rng(0))
    assert np.all(np.diff(i) < 0)
    # texture modulates the reflectance by at most +-15 % (leaf amplitude 0.3): hand-computed model
    model = 0.5 * (1 + ranges / 5.0) ** -1.5
    assert np.all(np.abs(i / model - 1) <= 0.151)
    # and a grazing view returns less than a square-on one at the same range
    h2 = cast(scene, np.array([[-5.0, -5.0, 0.0]]), np.array([[1.0, 1.0, 0.0]]), in_box=False)
    assert lidar_intensity(scene, h2, par, "TLS", np.random.default_rng(0))[0] < model[np.argmin(np.abs(ranges - h2.t[0]))]


def test_no_color_tiles(tmp_path):
    p = generate(tmp_path, "TLS", tiles=1, seed=1, n_points=N, ranges="train", color=False)[0]
    head = p.read_bytes()[:600].decode("ascii", errors="replace")
    assert "red" not in head and "property float intensity" in head
    c = read_tile(p)
    assert c.rgb is None and len(c) > 0 and "intensity" in c.fields
    # the default generator too: the same points and labels as its coloured tile
    a = read_tile(generate(tmp_path / "a", "UGV", tiles=1, seed=1, n_points=3000, color=False)[0])
    b = read_tile(generate(tmp_path / "b", "UGV", tiles=1, seed=1, n_points=3000)[0])
    assert a.rgb is None and b.rgb is not None and np.array_equal(a.xyz, b.xyz)
    assert np.array_equal(a.fields["semantic"], b.fields["semantic"]) and "intensity" not in a.fields


def test_shifted_ranges_disjoint_from_training():
    _, tr, _ = load_ranges("train")
    _, sh, _ = load_ranges("shifted")
    shared = {"light.sun_azimuth"}

    def intervals(d, prefix=""):
        for k, v in d.items():
            p = f"{prefix}{k}"
            if isinstance(v, dict):
                yield from intervals(v, p + ".")
            elif isinstance(v, list) and len(v) == 2 and all(isinstance(x, float | int) for x in v):
                yield p, v
            elif isinstance(v, list) and all(isinstance(x, list) for x in v):
                for j, x in enumerate(v):
                    yield f"{p}.{j}", x

    ti = dict(intervals(tr))
    n = 0
    for p, (lo, hi) in intervals(sh):
        if p in ti and p not in shared:
            a, b = ti[p]
            assert hi <= a or lo >= b, f"{p}: shifted [{lo}, {hi}] overlaps train [{a}, {b}]"
            n += 1
    assert n > 60
    assert not set(sh["scene"]["seasons"]) & set(tr["scene"]["seasons"])
    assert not set(sh["fruit"]["varieties"]) & set(tr["fruit"]["varieties"])


def test_cli_random_and_bad_ranges(tmp_path):
    from typer.testing import CliRunner

    from orchard_yield.cli import app

    r = CliRunner().invoke(app, ["synth", str(tmp_path), "--random", "--ranges", "shifted", "--split", "test",
                                 "--sensor", "sfm", "--points", "3000", "--seed", "4"])  # fmt: skip
    assert r.exit_code == 0, r.output
    prm = json.loads((tmp_path / "test" / "SFM" / "synth_r-shifted_sfm_s4_0000.params.json").read_text())
    assert prm["ranges"] == "shifted" and not prm["intensity"]  # SfM has no intensity
    assert 4.2 <= prm["row_spacing"] <= 5.0
    bad = tmp_path / "bad.yaml"
    text = (load_ranges.__globals__["SHIPPED"]["train"]).read_text()
    for broken, what in ((text.replace("row_spacing: [2.5, 4.2]", "row_spacing: [4.2, 2.5]"), "scene.row_spacing"),
                         (text.replace("  p_hail_net: 0.25", "  p_hail_nets: 0.25"), "p_hail_net"),
                         (text.replace("spindle:   {weight", "cone:   {weight"), "cone"),
                         ("scene: [1, 2", "not valid YAML")):  # fmt: skip
        bad.write_text(broken)
        r = CliRunner().invoke(app, ["synth", str(tmp_path / "o"), "--random", "--ranges", str(bad)])
        assert r.exit_code == 2, r.output
        lines = r.output.strip().splitlines()
        assert len(lines) == 1 and what in lines[0] and "Traceback" not in r.output, r.output
    assert not (tmp_path / "o").exists()
    r = CliRunner().invoke(app, ["synth", str(tmp_path / "o"), "--ranges", "shifted"])
    assert r.exit_code == 2 and "--random" in r.output


def test_ranges_file_extends_another(tmp_path):
    """``extends:`` lays a partial file on a shipped one (or a relative path); the shipped fruitless
    recipe (configs/synth/fruitless.yaml) is the training ranges without fruit; bad bases are one line."""
    from pathlib import Path

    from orchard_yield.errors import InputError

    _, train, h_train = load_ranges("train")
    (tmp_path / "a.yaml").write_text("extends: train\nname: a\nscene:\n  row_spacing: [3.0, 3.5]\n")
    (tmp_path / "b.yaml").write_text("extends: a.yaml\nfruit:\n  p_fruitless_tree: 0.5\n")
    _, b, h_b = load_ranges(tmp_path / "b.yaml")
    assert b["name"] == "a" and b["scene"]["row_spacing"] == [3.0, 3.5] and b["fruit"]["p_fruitless_tree"] == 0.5
    assert b["scene"]["forms"] == train["scene"]["forms"] and b["fruit"]["varieties"] == train["fruit"]["varieties"]
    assert h_b != load_ranges(tmp_path / "a.yaml")[2] != h_train
    fl = Path(__file__).resolve().parents[1] / "configs" / "synth" / "fruitless.yaml"
    _, f, _ = load_ranges(fl)
    assert f["fruit"]["p_fruitless_scene"] == 1.0 and f["name"] == "fruitless"
    assert {k: v for k, v in f.items() if k not in ("name", "fruit")} == {k: v for k, v in train.items()
                                                                         if k not in ("name", "fruit")}
    cloud, df, prm = generate_random_tile(3, f, "TLS", N)
    assert prm["fruitless_scene"] and not np.any(cloud.fields["semantic"] == APPLE) and (df.apples_total == 0).all()
    (tmp_path / "a.yaml").write_text("extends: train\nname: a\nscene:\n  row_spacing: [3.0, 3.6]\n")
    assert load_ranges(tmp_path / "b.yaml")[2] != h_b  # a change of the base changes the hash
    (tmp_path / "d.yaml").write_text("extends: c.yaml\n")
    for text, what in (("extends: nosuch.yaml\n", "'nosuch.yaml' is neither"), ("extends: [1]\n", "not a name"),
                       ("extends: c.yaml\n", "loop (c.yaml -> c.yaml)"),
                       ("extends: d.yaml\n", "loop (c.yaml -> d.yaml -> c.yaml)"),
                       ("extends: train\nscene:\n  row_spacing: [5, 1]\n", "c.yaml: scene.row_spacing")):  # fmt: skip
        (tmp_path / "c.yaml").write_text(text)
        with pytest.raises(InputError, match=re.escape(what)):
            load_ranges(tmp_path / "c.yaml")
    from typer.testing import CliRunner

    from orchard_yield.cli import app

    (tmp_path / "c.yaml").write_text("extends: nosuch.yaml\n")
    r = CliRunner().invoke(app, ["synth", str(tmp_path / "o"), "--random", "--ranges", str(tmp_path / "c.yaml")])
    lines = r.output.strip().splitlines()
    assert r.exit_code == 2 and len(lines) == 1 and "nosuch.yaml" in lines[0] and "Traceback" not in r.output
    assert not (tmp_path / "o").exists()


@pytest.mark.slow
def test_build_script_data_part(tmp_path):
    """scripts/build_models.sh data at SIZE=tiny for one sensor: every data set, fixed seeds, the
    colourless copy equal to its colour tile but for the colour, and a rerun skips everything."""
    import os
    import subprocess
    import sys
    from pathlib import Path

    repo = Path(__file__).resolve().parents[1]
    env = {**os.environ, "SIZE": "tiny", "SENSORS": "UGV", "ROOT": str(tmp_path), "PY": sys.executable,
           "PYTHONPATH": str(repo)}  # fmt: skip
    subprocess.run(["bash", str(repo / "scripts" / "build_models.sh"), "data"], env=env, check=True,
                   capture_output=True)  # fmt: skip
    names = sorted(str(p.relative_to(tmp_path)) for p in tmp_path.rglob("*.ply"))
    assert "random/train/UGV/synth_r-train_ugv_s1600_0000.ply" in names
    assert "shifted/test/UGV/synth_r-shifted_ugv_s1630_0000.ply" in names
    assert "shipped/train/UGV/synth_rand_ugv_s200_0000.ply" in names
    assert "fruitless/test/UGV/synth_r-fruitless_ugv_s1720_0000.ply" in names
    assert "fruitless/train/UGV/synth_r-fruitless_ugv_s1700_0000.ply" in names
    assert "fruitless/val/UGV/synth_r-fruitless_ugv_s1710_0000.ply" in names
    a = read_tile(tmp_path / "nocolor/test/UGV/synth_r-train_ugv_s1620_0000.ply")
    b = read_tile(tmp_path / "random/test/UGV/synth_r-train_ugv_s1620_0000.ply")
    assert a.rgb is None and b.rgb is not None and np.array_equal(a.xyz, b.xyz)
    again = subprocess.run(["bash", str(repo / "scripts" / "build_models.sh"), "data"], env=env, check=True,
                           capture_output=True, text=True)  # fmt: skip
    assert "tile(s) in" not in again.stdout and again.stdout.count("up to date") == len(names)


def test_docs_table_current():
    from pathlib import Path

    from orchard_yield.synth.ranges import ranges_table

    doc = (Path(__file__).resolve().parents[1] / "docs" / "synth.md").read_text()
    assert ranges_table() in doc, "docs/synth.md: paste `python -m orchard_yield.synth.ranges`"


def test_mixed_pixels_between_surfaces_at_edges():
    """A wall edge 1 m in front of a back wall: with p = 1 the returns within a footprint of the
    edge land between the two ranges and take the nearer surface's labels; away from it none moves."""
    from orchard_yield.synth.scene import MAT_LEAF, Scene
    from orchard_yield.synth.sensors import cast, mixed_pixels

    v = np.array([[0, -5, -5], [0, 0, -5], [0, 0, 5], [0, -5, 5],  # front: y < 0 at x = 0, class 2
                  [1, -5, -5], [1, 5, -5], [1, 5, 5], [1, -5, 5]], dtype=np.float32)  # back at x = 1, class 3
    t = np.array([[0, 1, 2], [0, 2, 3], [4, 5, 6], [4, 6, 7]], dtype=np.uint32)
    scene = Scene(v, t, np.full((8, 3), 0.5, np.float32), np.array([2, 2, 3, 3]), np.zeros(4, int),
                  np.zeros(4, int), np.full(4, MAT_LEAF), np.zeros((0, 6)), [], np.array([-9, 9, -9, 9, -9, 9.0]), 1, {})  # fmt: skip
    y = np.linspace(-0.5, 0.5, 201)
    dirs = np.column_stack([np.full_like(y, 2.0), y, np.zeros_like(y)])
    h = cast(scene, np.array([-2.0, 0.0, 0.0]), dirs, in_box=False)
    m = mixed_pixels(scene, h, np.random.default_rng(0), 1.0, 0.02)  # 4-6 cm footprint at 2-3 m
    moved = np.abs(m.t - h.t) > 1e-6
    assert moved.sum() >= 3
    assert np.all((m.t[moved] > 2.0) & (m.t[moved] < 3.05))
    yy = h.xyz[:, 1] / h.t * 2.0  # y where the ray crosses the front plane
    assert np.all(np.abs(yy[moved]) < 0.07)  # only near the edge
    sem = scene.tri_sem[m.tri]
    front_nearer = np.abs(m.xyz[:, 0]) < np.abs(m.xyz[:, 0] - 1.0)  # planes across x: range order = x order
    assert np.array_equal(sem[moved], np.where(front_nearer[moved], 2, 3))


@pytest.mark.parametrize("form", ["spindle", "wall", "v_trellis", "vase"])
def test_every_form_has_consistent_labels(train_ranges, form):
    """Per form: every trunk/apple instance has one class and one tree, one trunk per tree, each
    apple's tree has a trunk; the trees table matches; fruit and trunk points exist; V-trellis
    leaders lean to alternate sides, fruiting walls stay thin."""
    import pandas as pd

    from orchard_yield.labels import CANOPY, TRUNK

    r = json.loads(json.dumps(train_ranges))
    r["scene"]["forms"] = {form: r["scene"]["forms"][form]}
    r["scene"]["ages"] = {"mature": r["scene"]["ages"]["mature"]}
    r["fruit"]["p_fruitless_scene"] = 0.0
    r["fruit"]["apples_per_tree"] = [80.0, 120.0]
    r["sensor"]["density"] = [1.0, 1.0]
    r["sensor"]["drift"] = [0.0, 0.0]
    cloud, df, prm = generate_random_tile(8, r, "TLS", 8000)
    assert prm["form"] == form
    sem, inst, tree = cloud.fields["semantic"], cloud.fields["instance"], cloud.fields["tree"]
    assert {APPLE, TRUNK, CANOPY} <= set(np.unique(sem))
    thing = np.isin(sem, (APPLE, TRUNK))
    assert np.all(inst[thing] > 0) and np.all(tree[thing] > 0) and np.all(inst[~thing] == 0)
    d = pd.DataFrame({"cls": sem[thing], "inst": inst[thing], "tree": tree[thing]})
    g = d.groupby("inst").nunique()
    assert (g["cls"] == 1).all() and (g["tree"] == 1).all()
    trunks = d[d.cls == TRUNK].groupby("inst")["tree"].first()
    assert trunks.is_unique and set(d[d.cls == APPLE]["tree"]) <= set(trunks.values)
    assert list(df.tree_id) == [t["tree_id"] for t in prm["trees"]]
    assert all(row.apples_total == t["apples_placed"] for row, t in zip(df.itertuples(), prm["trees"]))
    if form == "v_trellis":  # trunk tops lean across the row, alternately
        tops = [np.median(cloud.xyz[(sem == TRUNK) & (tree == t) & (cloud.xyz[:, 2] > cloud.xyz[(sem == TRUNK) & (tree == t), 2].max() - 0.4), 1])
                for t in sorted(set(trunks.values))]  # fmt: skip
        signs = np.sign(tops)
        assert np.all(signs[1:] != signs[:-1]) and np.median(np.abs(tops)) > 0.2
    if form == "wall":
        can = cloud.xyz[sem == CANOPY]
        half = max(prm["draws"]["scene.forms.wall.thickness"]) / 2
        assert np.percentile(np.abs(can[:, 1]), 99) < half + 0.25


def test_mixed_ranges_move_one_group_and_keep_the_scene(train_ranges):
    """mix_ranges (benchmarks/bench_gap.py): only the named group takes the shifted values, and the tile's
    scene is the training tile's as long as the draws stay in step."""
    from orchard_yield.errors import InputError
    from orchard_yield.synth.ranges import GROUPS, mix_ranges

    shifted = load_ranges("shifted")[1]
    light = mix_ranges("train", "shifted", GROUPS["light"])
    assert light["name"] == "train"
    assert light["light"] == shifted["light"]
    assert light["sensor"] == train_ranges["sensor"] and light["scene"] == train_ranges["scene"]
    c0, _, p0 = generate_random_tile(1620, train_ranges, "TLS", N, "test", 0)
    c1, _, p1 = generate_random_tile(1620, light, "TLS", N, "test", 0)
    np.testing.assert_array_equal(c0.xyz, c1.xyz)  # same scene, same rays: light changes colour only
    assert not np.array_equal(c0.rgb, c1.rgb)
    assert p1["draws"]["light.ambient"] != p0["draws"]["light.ambient"]
    lo, hi = shifted["light"]["ambient"]
    assert lo <= p1["draws"]["light.ambient"] <= hi
    _, _, p2 = generate_random_tile(1620, mix_ranges("train", "shifted", ()), "TLS", N, "test", 0)
    assert p2["draws"] == p0["draws"]
    with pytest.raises(InputError, match="no 'light.moon'"):
        mix_ranges("train", "shifted", ("light.moon",))
