"""HDBSCAN post-processing: semantic consistency, noise handling, density-derived minimum sizes."""

from __future__ import annotations

import numpy as np

from orchard_yield.labels import APPLE, CANOPY, GROUND, TRUNK
from orchard_yield.nn.config import PostprocessConfig
from orchard_yield.nn.postprocess import cluster_instances, density_min_size, min_cluster_sizes


def _sphere(rng, centre, r, n):
    v = rng.normal(size=(n, 3))
    return np.asarray(centre) + r * v / np.linalg.norm(v, axis=1, keepdims=True)


def _scene(seed=0):
    """Two trees (trunk + 4 apples each) in metres; 'perfect' embeddings = instance / tree centres + noise."""
    rng = np.random.default_rng(seed)
    xyz, sem, inst, tree = [], [], [], []
    iid = 1
    for t, x0 in enumerate((0.0, 1.5), start=1):
        h = rng.uniform(0, 1.0, 150)
        xyz.append(np.c_[x0 + rng.normal(0, 0.03, 150), rng.normal(0, 0.03, 150), h])
        sem.append(np.full(150, TRUNK)), inst.append(np.full(150, iid)), tree.append(np.full(150, t))
        iid += 1
        for k in range(4):
            xyz.append(_sphere(rng, [x0 + 0.3 * (k - 1.5), 0.3, 1.2 + 0.1 * k], 0.035, 60))
            sem.append(np.full(60, APPLE)), inst.append(np.full(60, iid)), tree.append(np.full(60, t))
            iid += 1
    xyz.append(rng.uniform([-0.5, -0.5, 0], [2, 0.5, 0.02], (300, 3)))
    sem.append(np.full(300, GROUND)), inst.append(np.zeros(300)), tree.append(np.zeros(300))
    xyz.append(rng.normal([0.7, 0, 1.4], 0.3, (300, 3)))
    sem.append(np.full(300, CANOPY)), inst.append(np.zeros(300)), tree.append(np.zeros(300))
    xyz, sem = np.concatenate(xyz), np.concatenate(sem).astype(np.int32)
    inst, tree = np.concatenate(inst).astype(np.int32), np.concatenate(tree).astype(np.int32)
    scale = 3.0
    ie = xyz / scale
    te = xyz / scale
    for ids, emb, noise in ((inst, ie, 0.002), (tree, te, 0.02)):
        for j in np.unique(ids[ids > 0]):
            m = ids == j
            emb[m] = xyz[m].mean(0) / scale + rng.normal(0, noise, (m.sum(), 3))
    return xyz, sem, inst, tree, ie, te


def _same_partition(pred, gt):
    """Every GT instance maps to exactly one predicted id and vice versa (ignoring 0s in pred)."""
    pairs = {(int(a), int(b)) for a, b in zip(gt, pred)}
    return len({a for a, _ in pairs}) == len({b for _, b in pairs}) == len(pairs)


def test_recovers_instances_and_trees_with_semantic_consistency():
    xyz, sem, inst, tree, ie, te = _scene()
    cfg = PostprocessConfig(min_fruit=20, min_trunk=40, min_tree=100)
    pi, pt, info = cluster_instances(sem, ie, te, xyz, cfg)
    thing = (sem == APPLE) | (sem == TRUNK)
    assert (pi[~thing] == 0).all() and (pt[~thing] == 0).all()
    assert _same_partition(pi[thing], inst[thing]) and len(np.unique(pi[thing])) == 10
    assert _same_partition(pt[thing], tree[thing]) and len(np.unique(pt[thing])) == 2
    # fruit and trunk ids never shared: clustered separately per predicted class
    assert not set(np.unique(pi[sem == APPLE])) & set(np.unique(pi[sem == TRUNK]))
    assert info["min_sizes"] == {"fruit": 20, "trunk": 40, "tree": 100}
    assert pi.dtype == np.int32 and pt.dtype == np.int32


def test_semantic_consistency_splits_mixed_cluster():
    """A trunk point whose embedding sits inside an apple's cluster must not join that apple."""
    xyz, sem, inst, tree, ie, te = _scene(1)
    ap = np.flatnonzero(sem == APPLE)[:5]
    sem2 = sem.copy()
    sem2[ap] = TRUNK  # predicted trunk, embedded with the apple
    pi, _, _ = cluster_instances(
        sem2, ie, te, xyz, PostprocessConfig(min_fruit=20, min_trunk=40, min_tree=100)
    )
    assert not set(pi[ap]) & set(pi[sem2 == APPLE])


def test_noise_is_zero_and_small_sets_unclustered():
    rng = np.random.default_rng(3)
    n = 200
    sem = np.full(n, APPLE, np.int32)
    e = rng.uniform(0, 1, (n, 3))  # uniform noise: no dense cluster
    xyz = e * 3
    pi, pt, _ = cluster_instances(sem, e, e, xyz, PostprocessConfig(min_fruit=50, min_tree=150))
    assert pi.min() >= 0 and pt.min() >= 0
    pi2, pt2, _ = cluster_instances(sem[:10], e[:10], e[:10], xyz[:10], PostprocessConfig(min_fruit=50))
    assert (pi2 == 0).all() and (pt2 == 0).all()


def test_min_sizes_follow_density():
    rng = np.random.default_rng(0)
    sparse = _sphere(rng, [0, 0, 0], 0.035, 100)
    dense = _sphere(rng, [0, 0, 0], 0.035, 400)
    a = density_min_size(sparse, 0.035, 0.5, 5)
    b = density_min_size(dense, 0.035, 0.5, 5)
    assert 5 <= a < b and 3 < b / a < 5
    xyz, sem, *_ = _scene()
    sizes = min_cluster_sizes(sem, xyz, PostprocessConfig())
    assert set(sizes) == {"fruit", "trunk", "tree"} and all(v >= 5 for v in sizes.values())
    assert sizes["tree"] > sizes["fruit"]


def test_default_density_sizes_recover_fruits():
    xyz, sem, inst, tree, ie, te = _scene(2)
    pi, pt, info = cluster_instances(sem, ie, te, xyz)
    fruit = sem == APPLE
    assert len(np.unique(pi[fruit][pi[fruit] > 0])) == 8, info


# ----------------------------------------------------------------------------- fruit instances from points
def _touching(rng, n_apples, n_points=150, noise=0.001, r=0.035):
    """``n_apples`` touching apples (centres one diameter apart in a compact cluster), seen from one side
    (-y, caps up to 75 degrees off the view) as a scanner sees them; ids 1..n."""
    layout = [(0, 0), (1, 0), (0.5, 0.87), (1.5, 0.87), (-0.5, 0.87), (0.5, -0.87)]
    xyz, ids = [], []
    for k in range(n_apples):
        c = np.array([layout[k][0] * 2 * r, rng.uniform(-0.004, 0.004), 1.5 + layout[k][1] * 2 * r])
        v = rng.normal(size=(20 * n_points, 3))
        v /= np.linalg.norm(v, axis=1, keepdims=True)
        v = v[v @ np.array([0.0, -1.0, 0.0]) > np.cos(np.radians(75))][:n_points]
        xyz.append(c + r * v + rng.normal(0, noise, v.shape))
        ids.append(np.full(len(v), k + 1))
    return np.concatenate(xyz), np.concatenate(ids)


def test_touching_apples_are_separated_by_their_sphere_votes():
    from orchard_yield.nn.postprocess import hdbscan_labels, refine_fruit_instances
    from orchard_yield.training.metrics import score_fruits

    rng = np.random.default_rng(3)
    for n in range(2, 7):
        xyz, ids = _touching(rng, n)
        sem = np.full(len(ids), APPLE)
        lab = refine_fruit_instances(xyz, sem, np.zeros(len(ids), np.int32), PostprocessConfig())
        r = score_fruits(ids, sem, lab).result()
        assert lab.max() == n and r["f1"] == 1.0, (n, lab.max(), r)
        # clustering the positions, as the embedding does where the offsets are small, merges them
        pos = hdbscan_labels(xyz, density_min_size(xyz, 0.035, 0.5, 5))
        assert score_fruits(ids, sem, pos).result()["tp"] < n


def test_votes_and_embedding_split_where_either_splits_and_join_small_pieces():
    from orchard_yield.nn.postprocess import intersect_instances

    votes = np.array([1, 1, 1, 1, 2, 2, 2, 2, 0, 0, 3, 1, 4])
    emb = np.array([5, 5, 5, 5, 5, 5, 5, 6, 7, 7, 0, 8, 8])
    # pieces (vote, embedding): (1,5) 4 pts and (2,5) 3 pts: the votes split embedding 5; (2,6) 1 pt is all
    # of embedding 6: kept; (0,7) 2 pts; (3,0) 1 pt, no partner: alone; (1,8) and (4,8) 1 pt each: small
    # pieces of embedding 8 with no big piece in it: each alone
    lab = intersect_instances(votes, emb, min_size=2)
    assert lab.tolist() == [1, 1, 1, 1, 2, 2, 2, 3, 4, 4, 5, 6, 7]
    # with min_size 4, (2,5) joins (1,5), the largest big piece of its embedding instance
    assert intersect_instances(votes, emb, min_size=4).tolist()[:8] == [1] * 7 + [2]
    trunk_kept = np.array([TRUNK, APPLE, APPLE])
    from orchard_yield.nn.postprocess import refine_fruit_instances

    out = refine_fruit_instances(np.zeros((3, 3)), trunk_kept, np.array([9, 0, 0]), PostprocessConfig())
    assert out.tolist() == [1, 0, 0]  # too few apple points for a fruit; the trunk renumbered after the fruits
    emb_only = PostprocessConfig(fruit_clustering="embedding")
    assert refine_fruit_instances(np.zeros((3, 3)), trunk_kept, np.array([9, 4, 4]), emb_only).tolist() == [9, 4, 4]


def test_real_fuji_apples_counted_as_separate_instances():
    """215 annotated real apples (Fuji-SfM, touching in places), given as apple points to the instance
    step alone (no canopy, no network): 215 +- 5 % instances, most matching one apple at IoU > 0.5."""
    from conftest import shared_path

    from orchard_yield.nn.postprocess import refine_fruit_instances
    from orchard_yield.training.metrics import score_fruits

    d = np.load(shared_path("data", "clouds", "fuji_sfm_apples_instances_vox1cm.npz"))
    xyz, truth = d["xyz"].astype(np.float64), d["apple_id"].astype(np.int64) + 1
    assert len(np.unique(truth)) == 215
    sem = np.full(len(xyz), APPLE)
    lab = refine_fruit_instances(xyz, sem, np.zeros(len(xyz), np.int32), PostprocessConfig())
    n = len(np.unique(lab[lab > 0]))
    r = score_fruits(truth, sem, lab).result()
    print(f"Fuji-SfM: {n} instances for 215 apples, F1 {r['f1']:.3f}, {r['false_by_cause']}, {r['missed_by_cause']}")
    assert abs(n - 215) <= 0.05 * 215
    assert r["f1"] >= 0.9
