"""Synthetic orchard generator (issue 3): reproducibility, labels by construction, ground-truth
counts, sensor signatures and rendered images against their COLMAP truth."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from orchard_yield.io.hops import read_tile
from orchard_yield.labels import APPLE, CANOPY, GROUND, POLE, TRUNK, VOID
from orchard_yield.synth import generate, generate_tile, tile_scene

N = 15_000
SEED = 11


@pytest.fixture(scope="module")
def tiles():
    return {s: generate_tile(SEED, s, N) for s in ("TLS", "UAV", "UGV", "SFM")}


@pytest.fixture(scope="module")
def written(tmp_path_factory):
    out = tmp_path_factory.mktemp("synth")
    paths = generate(out, "TLS", tiles=2, seed=SEED, split="val", n_points=N)
    return out, paths


def test_same_seed_same_bytes(tmp_path, written):
    out, paths = written
    again = generate(tmp_path, "TLS", tiles=2, seed=SEED, split="val", n_points=N)
    assert [p.name for p in again] == [p.name for p in paths]
    for a, b in zip(paths, again):
        assert a.read_bytes() == b.read_bytes()
        ca, cb = a.with_suffix(".trees.csv"), b.with_suffix(".trees.csv")
        assert ca.read_bytes() == cb.read_bytes()
    assert paths[0].read_bytes() != paths[1].read_bytes()  # tiles differ
    other = generate(tmp_path / "o", "TLS", tiles=1, seed=SEED + 1, split="val", n_points=N)
    assert other[0].read_bytes() != paths[0].read_bytes()


def test_hops_layout_and_labels(written):
    out, paths = written
    assert all(p.parent == out / "val" / "TLS" for p in paths)
    c = read_tile(paths[0])
    assert len(c) == N
    sem, inst, tree = c.fields["semantic"], c.fields["instance"], c.fields["tree"]
    assert set(np.unique(sem)) <= {GROUND, CANOPY, APPLE, TRUNK, POLE}
    assert {GROUND, CANOPY, APPLE, TRUNK} <= set(np.unique(sem))
    thing = np.isin(sem, (APPLE, TRUNK))
    assert np.all(inst[thing] > 0) and np.all(tree[thing] > 0)
    assert np.all(inst[~thing] == 0) and np.all(tree[~thing] == 0)
    # every instance id has one class and one tree; one trunk per tree; an apple's tree is its trunk's
    df = pd.DataFrame({"cls": sem[thing], "inst": inst[thing], "tree": tree[thing]})
    g = df.groupby("inst").nunique()
    assert (g["cls"] == 1).all() and (g["tree"] == 1).all()
    trunks = df[df.cls == TRUNK].groupby("inst")["tree"].first()
    assert trunks.is_unique
    assert set(df[df.cls == APPLE]["tree"]) <= set(trunks.values)
    assert np.abs(c.xyz).max() < 10  # local metres


def test_no_apple_point_is_canopy(tiles):
    """Apple points lie on their apple's sphere; no canopy point lies inside an apple."""
    scene = tile_scene(SEED, "train", 0, "TLS")
    cloud, _ = tiles["TLS"]
    from scipy.spatial import cKDTree

    ap = scene.apples
    kd = cKDTree(ap[:, 2:5])
    d, j = kd.query(cloud.xyz)
    inside = d < ap[j, 5] - 0.008
    sem = cloud.fields["semantic"]
    assert not np.any(inside & (sem == CANOPY))
    is_apple = sem == APPLE
    row = np.searchsorted(ap[:, 0], cloud.fields["instance"][is_apple])
    assert np.all(ap[row, 0] == cloud.fields["instance"][is_apple])
    assert np.all(ap[row, 1] == cloud.fields["tree"][is_apple])
    r = np.linalg.norm(cloud.xyz[is_apple] - ap[row, 2:5], axis=1)
    assert np.median(np.abs(r - ap[row, 5])) < 0.003  # TLS: millimetre noise


def test_trees_csv_agrees_with_labels(written):
    out, paths = written
    for p in paths:
        c = read_tile(p)
        df = pd.read_csv(p.with_suffix(".trees.csv"))
        assert list(df.columns)[:7] == ["tree_id", "trunk_instance", "trunk_base_x", "trunk_base_y",
                                        "trunk_base_z", "apples_total", "apples_visible"]  # fmt: skip
        assert 3 <= len(df) <= 5 and df.tree_id.is_unique
        sem, inst, tree = c.fields["semantic"], c.fields["instance"], c.fields["tree"]
        apple = sem == APPLE
        ids, counts = np.unique(inst[apple], return_counts=True)
        owner = {i: tree[apple][inst[apple] == i][0] for i in ids}
        for row in df.itertuples():
            vis = sum(1 for i, n in zip(ids, counts) if owner[i] == row.tree_id and n >= 5)
            assert row.apples_visible == vis
            assert 10 <= row.apples_total <= 120 and row.apples_total >= vis
            assert 0.06 <= row.mean_apple_diameter_m <= 0.09
            t = (sem == TRUNK) & (inst == row.trunk_instance)
            assert t.any() and np.all(tree[t] == row.tree_id)
            low = c.xyz[t][c.xyz[t][:, 2] < row.trunk_base_z + 0.3]
            assert np.linalg.norm(low[:, :2].mean(0) - [row.trunk_base_x, row.trunk_base_y]) < 0.08


def _canopy_layers(scene, cloud):
    sem = cloud.fields["semantic"]
    sel = np.isin(sem, (CANOPY, APPLE))
    z = cloud.xyz[sel, 2] - scene.ground_z(cloud.xyz[sel, 0], cloud.xyz[sel, 1])
    top = np.percentile(z, 99)
    return np.sum((z > 0.4) & (z < 0.4 + (top - 0.4) / 3)), np.sum(z > top - (top - 0.4) / 3)


def test_uav_lower_canopy_sparse(tiles):
    low, high = _canopy_layers(tile_scene(SEED, "train", 0, "UAV"), tiles["UAV"][0])
    assert low < 0.5 * high  # far fewer points low in the canopy than at the top
    tlow, thigh = _canopy_layers(tile_scene(SEED, "train", 0, "TLS"), tiles["TLS"][0])
    assert tlow / thigh > 2.5 * low / high  # the TLS sees the lower canopy much better


def _far_hemisphere_fraction(scene, cloud):
    """Per axis y side: the fraction of apple points on the +y and -y halves of their apples."""
    sem = cloud.fields["semantic"]
    a = sem == APPLE
    row = np.searchsorted(scene.apples[:, 0], cloud.fields["instance"][a])
    dy = cloud.xyz[a, 1] - scene.apples[row, 3]
    return np.mean(dy > 0.01), np.mean(dy < -0.01)


def test_ugv_sees_one_side(tiles):
    pos, neg = _far_hemisphere_fraction(tile_scene(SEED, "train", 0, "UGV"), tiles["UGV"][0])
    assert min(pos, neg) < 0.05 and max(pos, neg) > 0.5
    pos, neg = _far_hemisphere_fraction(tile_scene(SEED, "train", 0, "TLS"), tiles["TLS"][0])
    assert min(pos, neg) > 0.2  # TLS scans from both sides


def test_sensor_noise_and_artefacts(tiles):
    def apple_residual(sensor):
        scene = tile_scene(SEED, "train", 0, sensor)
        c = tiles[sensor][0]
        a = c.fields["semantic"] == APPLE
        row = np.searchsorted(scene.apples[:, 0], c.fields["instance"][a])
        r = np.linalg.norm(c.xyz[a] - scene.apples[row, 2:5], axis=1)
        return np.median(np.abs(r - scene.apples[row, 5]))

    assert apple_residual("TLS") < 0.003 < 0.006 < apple_residual("UAV")
    sfm = tiles["SFM"][0]
    void = np.mean(sfm.fields["semantic"] == VOID)
    assert 0.003 < void < 0.05  # floating outliers
    for s in ("TLS", "UAV", "UGV"):
        assert not np.any(tiles[s][0].fields["semantic"] == VOID)
    for s, (c, _) in tiles.items():
        assert len(c) == N, s


def test_randomized_mode_differs_and_is_reproducible():
    a, _ = generate_tile(3, "TLS", 4000, randomize=True)
    b, _ = generate_tile(3, "TLS", 4000, randomize=True)
    c, _ = generate_tile(3, "TLS", 4000)
    assert np.array_equal(a.xyz, b.xyz) and np.array_equal(a.rgb, b.rgb)
    assert len(a) != len(c) or not np.array_equal(a.xyz, c.xyz)


def test_images_reproject_with_written_cameras(tmp_path):
    import cv2
    import pycolmap

    from orchard_yield.synth.images import _visible, render_views

    scene = tile_scene(SEED, "train", 0, "UAV", context_rows=1, ground_margin=6.0)
    for kind in ("uav", "ugv"):
        out = tmp_path / kind
        render_views(scene, kind=kind, n_images=4, width=200, height=150, seed=1, out=out, points_per_image=150)
        rec = pycolmap.Reconstruction(str(out / "truth"))
        assert len(rec.images) == 4 and len(rec.points3D) > 20
        hits = total = 0
        for im in rec.images.values():
            inst_img = cv2.imread(str(out / "truth" / "labels" / im.name.replace(".jpg", ".instance.png")),
                                  cv2.IMREAD_UNCHANGED)  # fmt: skip
            rgb = cv2.imread(str(out / im.name))[..., ::-1].astype(float)
            assert inst_img.shape == (150, 200) and rgb.shape == (150, 200, 3)
            # the front point of each visible apple lands on a pixel labelled with that apple
            cc = im.projection_center()
            for a in scene.apples:
                p = a[2:5] + a[5] * (cc - a[2:5]) / np.linalg.norm(cc - a[2:5])
                xy = im.project_point(p)
                if xy is None or not (0 <= xy[0] < 200 and 0 <= xy[1] < 150):
                    continue
                from orchard_yield.synth.images import View

                R = np.asarray(im.cam_from_world().rotation.matrix())
                if not _visible(scene, View("v", R, np.asarray(cc)), p[None])[0]:
                    continue
                total += 1
                hits += int(inst_img[int(xy[1]), int(xy[0])] == a[0])
            # stored 2D observations are the projections of their 3D points; the label images and
            # the pixel colours at those projections agree with the points' truth labels and colours
            labels = pd.read_csv(out / "truth" / "points3D_labels.csv").set_index("point3D_id")
            sem_img = cv2.imread(str(out / "truth" / "labels" / im.name.replace(".jpg", ".semantic.png")),
                                 cv2.IMREAD_UNCHANGED)  # fmt: skip
            err, diff, same = [], [], []
            for p2 in im.points2D:
                if p2.has_point3D():
                    X = rec.points3D[p2.point3D_id]
                    xy = im.project_point(X.xyz)
                    err.append(np.linalg.norm(xy - p2.xy))
                    px = int(xy[1]), int(xy[0])
                    diff.append(np.abs(rgb[px] - X.color).mean())
                    ok = sem_img[px] == labels.loc[p2.point3D_id, "semantic"]
                    same.append(ok)
                    if np.all(np.abs(np.mod(xy, 1) - 0.5) < 1e-3):  # the image the point was sampled in
                        assert ok
            assert err and max(err) < 0.01
            # elsewhere the pixel centre ray may pass a thin leaf beside the point (9 cm pixels at 20 m)
            assert np.median(diff) < 20 and np.mean(same) > 0.8
        if kind == "ugv":  # apples are tens of pixels wide here (sub-pixel from 20 m)
            assert total >= 5 and hits >= 0.8 * total, (kind, hits, total)  # leaf edges may cover pixel centres


def test_cli_synth(tmp_path):
    from typer.testing import CliRunner

    from orchard_yield.cli import app

    r = CliRunner().invoke(app, ["synth", str(tmp_path), "--sensor", "ugv", "--points", "3000", "--preview",
                                 "--split", "test", "--seed", "2"])  # fmt: skip
    assert r.exit_code == 0, r.output
    d = tmp_path / "test" / "UGV"
    assert (d / "synth_ugv_s2_0000.ply").is_file() and (d / "synth_ugv_s2_0000.trees.csv").is_file()
    assert (d / "synth_ugv_s2_0000.preview.png").stat().st_size > 10_000
    bad = CliRunner().invoke(app, ["synth", str(tmp_path), "--sensor", "lidar"])
    assert bad.exit_code == 2 and "unknown sensor" in bad.output


def test_image_altitude_reaches_the_rendered_flight(tmp_path):
    """render_views(altitude=8): the UAV photos' GPS altitudes are the flight's (about 8 m above the site's
    origin, not the 20 m default); `synth --image-altitude` passes it through generate()."""
    import inspect

    from typer.testing import CliRunner

    from orchard_yield.cli import app
    from orchard_yield.synth.generate import generate
    from orchard_yield.synth.images import GPS_ORIGIN, render_views

    scene = tile_scene(SEED, "test", 0, "UAV", context_rows=1, ground_margin=6.0)
    render_views(scene, kind="uav", n_images=3, width=48, height=36, seed=7, out=tmp_path, altitude=8.0)
    alt = pd.read_csv(tmp_path / "gps.csv")["alt"].to_numpy() - GPS_ORIGIN[2]
    assert len(alt) == 3 and np.all(np.abs(alt - 8.0) < 1.5)
    assert inspect.signature(generate).parameters["image_altitude"].default == 20.0
    r = CliRunner().invoke(app, ["synth", str(tmp_path / "x"), "--images", "--image-altitude", "1"])
    assert r.exit_code == 2 and "image-altitude" in r.output  # below the 2 m minimum: one line, nothing made
    assert not (tmp_path / "x").exists()
