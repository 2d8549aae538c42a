"""The `count` stage: labeled orchard cloud → fruits per tree, sizes, mass, yield and quality flags.

Reads ``WS/segment/labeled.ply`` in chunks (memory: the apple and trunk points plus one chunk
and the canopy's voxel set) and writes ``WS/count/``: ``per_tree.parquet|csv``,
``fruits.parquet|csv``, ``size_classes.parquet|csv`` and ``summary.json``. Columns and units: docs/reports.md.

- Trees, their positions and rows are the segment stage's delineation (``segment/trees.parquet``,
  ``rows.parquet``; :mod:`orchard_yield.orchard.delineation`). A fruit is an apple instance; its tree is the
  ``tree`` label of its points (the same delineation), with the assignment confidence from
  ``segment/instances.parquet``; fruit outside every row's trees are orphans (tree 0).
- Diameter, mass, size statistics, kg intervals, size classes: :mod:`orchard_yield.orchard.sizing`.
- Canopy: canopy voxels go to trees by the same delineation; height is the top of the tree's
  canopy or fruit above the trunk base, volume the convex hull of its voxels.
- Count interval: a tree's fruits whose assignment confidence is below ``uncertain_p`` may belong
  to the neighbour across the nearest cell border (and the neighbours' to it): ``n_fruits_low`` /
  ``n_fruits_high``. Calibration by hand counts (:mod:`orchard_yield.orchard.calibration`)."""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from orchard_yield.config import DEFAULT_DENSITY, CountOptions
from orchard_yield.errors import InputError
from orchard_yield.labels import APPLE, CANOPY, TRUNK
from orchard_yield.runtime.workspace import Plan, StageRun, Workspace, run_stage

STAGE = "count"
CODE_VERSION = "11"  # 2: CRS in Parquet metadata, summary.json, GeoPackage/GeoJSON; 3: trees from segment's
# delineation, count intervals; 4: noise-aware sizing, merged fruit, shrinkage, kg intervals, size classes;
# 5: fruit verifier (p_fruit, n_fruits_expected, min_p_fruit); 6: summary in_rows, open_alleys, stands_in_rows, layout_note;
# 7: p_fruit adapted to each tree's share of real candidates (tree_prior, per_tree.fruit_share);
# 8: the verifier's colour-outlier features and its own operating point (min_p_fruit from the file);
# 9: summary fruit_note (a cloud without colour: its fruit counts are not reliable)
# 10: oversized fits (merged or smeared instances far above the block's sizes) are not measurements
# 11: summary sizing.oversized_parts (fits set aside, a merged instance's parts each)
Options = CountOptions
SOURCE = None  # what the stage takes from outside the workspace
ONLY_WITH_SOURCE = False


def fruit_mass_g(diameter_m: np.ndarray, density: float = DEFAULT_DENSITY) -> np.ndarray:
    """Mass in grams of spheres of ``diameter_m`` metres at ``density`` g/cm³."""
    d_cm = np.asarray(diameter_m, dtype=np.float64) * 100.0
    return density * np.pi * d_cm**3 / 6.0


# ============================================================================ reading
@dataclass
class _Points:
    xyz: np.ndarray  # local
    semantic: np.ndarray
    instance: np.ndarray
    tree: np.ndarray
    confidence: np.ndarray
    offset: np.ndarray
    lo: np.ndarray  # local XY bounds of the whole cloud
    hi: np.ndarray
    points: int
    canopy_vox: np.ndarray  # (m, 3) int64 unique canopy voxel coordinates
    has_confidence: bool


def _read_labeled(path: Path, opts: CountOptions) -> _Points:
    from orchard_yield.io import iter_cloud

    keep: dict[str, list[np.ndarray]] = {k: [] for k in ("xyz", "semantic", "instance", "tree", "confidence")}
    vox: list[np.ndarray] = []
    lo, hi = np.full(2, np.inf), np.full(2, -np.inf)
    n = 0
    offset = None
    has_conf = True
    for c in iter_cloud(path, opts.chunk_points):
        missing = [f for f in ("semantic", "instance", "tree") if f not in c.fields]
        if missing:
            raise InputError(
                f"{path} lacks the field(s) {', '.join(missing)}",
                "rerun `orchard-yield segment` to rewrite it",
            )
        offset = c.offset if offset is None else offset
        ok = np.all(np.isfinite(c.xyz), axis=1)
        n += len(c)
        if ok.any():
            lo = np.minimum(lo, c.xyz[ok, :2].min(axis=0))
            hi = np.maximum(hi, c.xyz[ok, :2].max(axis=0))
        sem = c.fields["semantic"]
        conf = c.fields.get("confidence")
        has_conf &= conf is not None
        m = ok & np.isin(sem, (APPLE, TRUNK))
        keep["xyz"].append(c.xyz[m])
        keep["semantic"].append(sem[m].astype(np.int32))
        keep["instance"].append(c.fields["instance"][m].astype(np.int64))
        keep["tree"].append(c.fields["tree"][m].astype(np.int64))
        keep["confidence"].append(
            np.ones(int(m.sum()), np.float32) if conf is None else conf[m].astype(np.float32)
        )
        cm = ok & (sem == CANOPY)
        if cm.any():
            vox.append(np.unique(np.floor(c.xyz[cm] / opts.canopy_voxel).astype(np.int64), axis=0))
    if n == 0:
        raise InputError(f"{path} has zero points", "rerun `orchard-yield segment`")
    cat = {k: np.concatenate(v) if v else np.zeros(0) for k, v in keep.items()}
    canopy = np.unique(np.concatenate(vox), axis=0) if vox else np.zeros((0, 3), np.int64)
    return _Points(cat["xyz"].reshape(-1, 3), cat["semantic"], cat["instance"], cat["tree"], cat["confidence"],
                   np.asarray(offset, dtype=np.float64), lo, hi, n, canopy, has_conf)  # fmt: skip


def _groups(ids: np.ndarray) -> tuple[np.ndarray, list[np.ndarray]]:
    """Unique non-zero ids and the point indices of each (sorted by id)."""
    sel = np.flatnonzero(ids > 0)
    if len(sel) == 0:
        return np.zeros(0, np.int64), []
    order = sel[np.argsort(ids[sel], kind="stable")]
    u, start = np.unique(ids[order], return_index=True)
    return u, np.split(order, start[1:])


def _mode_nonzero(values: np.ndarray) -> int:
    v = values[values > 0]
    if len(v) == 0:
        return 0
    u, cnt = np.unique(v, return_counts=True)
    return int(u[np.argmax(cnt)])  # ties → smallest id (np.unique sorts)


# ============================================================================ counting
def _layout(rows_df) -> dict[str, Any]:
    """``in_rows``, ``open_alleys``, ``stands_in_rows`` and ``layout_note`` from segment/rows.parquet (None
    before segment code version 6, with fewer than 3 rows, or with --tree-map)."""
    from orchard_yield.orchard.rows import layout_note, stands_in_rows

    def block_value(col: str) -> float | None:
        v = float(rows_df[col].iloc[0]) if col in rows_df and len(rows_df) else float("nan")
        return round(v, 4) if np.isfinite(v) else None

    st = {"in_rows": block_value("in_rows"), "open_alleys": block_value("open_alleys")}
    return {**st, "stands_in_rows": stands_in_rows(st), "layout_note": layout_note(st)}


@dataclass
class SegmentTables:
    """The segment stage's delineation and instance tables that count reads."""

    trees: Any  # DataFrame, segment/trees.parquet
    rows: Any  # DataFrame, segment/rows.parquet
    instances: Any  # DataFrame, segment/instances.parquet

    def delineation(self):
        from orchard_yield.orchard.delineation import from_tables

        spacing = float(self.rows["block_tree_spacing_m"].iloc[0]) if len(self.rows) else 1.0
        across = float(self.rows["max_across_m"].iloc[0]) if len(self.rows) else 2.0
        return from_tables(self.trees, self.rows, spacing, across)


@dataclass
class _Trees:
    """The delineation's trees in local coordinates (segment/trees.parquet) and their trunk points."""

    ids: list[int]  # sorted
    base: dict[int, np.ndarray]
    trunk_points: dict[int, int]
    row: dict[int, int]
    source: dict[int, str]
    trunk_groups: dict[int, list[np.ndarray]]  # point rows of each tree's trunk points


def _trees(pts: _Points, seg: SegmentTables) -> _Trees:
    off = pts.offset
    t = _Trees(sorted(int(i) for i in seg.trees["tree_id"]), {}, {}, {}, {}, {})
    for r in seg.trees.itertuples(index=False):
        t.base[int(r.tree_id)] = np.array([r.x - off[0], r.y - off[1], r.z - off[2]])
        t.trunk_points[int(r.tree_id)] = int(r.trunk_points)
        t.row[int(r.tree_id)] = int(r.row)
        t.source[int(r.tree_id)] = str(r.source)
    for tid, g in zip(*_groups(np.where(pts.semantic == TRUNK, pts.tree, 0))):
        t.trunk_groups.setdefault(int(tid), []).append(g)
    return t


@dataclass
class _Fruits:
    """One row per counted apple instance (local coordinates); sizes from orchard_yield.orchard.sizing."""

    ids: np.ndarray
    center: np.ndarray  # (n, 3)
    diameter: np.ndarray  # m
    sized: np.ndarray  # bool
    points: np.ndarray
    confidence: np.ndarray
    tree: np.ndarray  # 0: orphan
    top: np.ndarray  # highest point's z
    p: np.ndarray  # assignment confidence (NaN for orphans)
    other: np.ndarray  # the tree across the nearest border
    sizes: list  # sizing.FruitSize per fruit
    noise: Any
    n_tiny: int  # instances below min_points, not counted

    def __len__(self) -> int:
        return len(self.ids)


def _fruits(pts: _Points, opts: CountOptions, seg: SegmentTables) -> _Fruits:
    from orchard_yield.orchard import sizing

    a_idx = np.flatnonzero(pts.semantic == APPLE)
    ids, groups = _groups(pts.instance[a_idx])
    tiny = np.array([len(g) for g in groups], dtype=np.int64) < opts.min_points
    ids, groups = ids[~tiny], [g for g, t in zip(groups, tiny) if not t]
    nf = len(ids)
    f_tree = np.array([_mode_nonzero(pts.tree[a_idx[g]]) for g in groups], np.int64)
    noise, sizes = sizing.size_fruits([pts.xyz[a_idx[g]] for g in groups], opts, ids, f_tree)
    f = _Fruits(ids, np.zeros((nf, 3)), np.zeros(nf), np.zeros(nf, bool), np.zeros(nf, np.int64),
                np.zeros(nf, np.float64), f_tree, np.zeros(nf), np.ones(nf), np.zeros(nf, np.int64),
                sizes, noise, int(tiny.sum()))  # fmt: skip
    for k, g in enumerate(groups):
        gi = a_idx[g]
        f.center[k], f.diameter[k], f.sized[k] = sizes[k].center, sizes[k].diameter, sizes[k].sized
        f.points[k] = len(gi)
        f.confidence[k] = float(pts.confidence[gi].mean())
        f.top[k] = float(pts.xyz[gi, 2].max())
    inst = seg.instances.set_index("id") if len(seg.instances) else None
    if inst is not None and "tree_p" in inst:
        hit = np.isin(ids, inst.index.to_numpy())
        f.p[hit] = inst.loc[ids[hit], "tree_p"].to_numpy(np.float64)
        f.other[hit] = inst.loc[ids[hit], "tree_other"].to_numpy(np.int64)
    f.p = np.where(f.tree > 0, np.nan_to_num(f.p, nan=1.0), np.nan)
    return f


def _canopy(pts: _Points, opts: CountOptions, seg: SegmentTables, all_trees: list[int]):
    """(voxels, hull volume, top z) per tree: canopy voxels go to trees by the delineation."""
    nt = len(all_trees)
    cv = pts.canopy_vox
    can_n, can_hull, can_top = np.zeros(nt, np.int64), np.zeros(nt), np.full(nt, -np.inf)
    if not (len(cv) and nt):
        return can_n, can_hull, can_top
    dl = seg.delineation()
    centres = (cv + 0.5) * opts.canopy_voxel
    tid_c, _, _, _ = dl.assign(centres[:, :2] + pts.offset[:2] - dl.frame)
    tpos_all = {t: i for i, t in enumerate(all_trees)}
    m = tid_c > 0
    centres = centres[m]
    j = np.array([tpos_all[int(t)] for t in tid_c[m]], dtype=np.int64)
    order = np.argsort(j, kind="stable")
    u, start = np.unique(j[order], return_index=True)
    for ti, grp in zip(u, np.split(order, start[1:])):
        c = centres[grp]
        can_n[ti] = len(c)
        can_top[ti] = c[:, 2].max() + opts.canopy_voxel / 2
        can_hull[ti] = _hull_volume(c, opts.canopy_voxel)
    return can_n, can_hull, can_top


def _confidence(pts: _Points, trees: _Trees, f: _Fruits) -> dict[int, float]:
    """Mean segmentation confidence of each tree's trunk and fruit points."""
    conf_sum = {t: 0.0 for t in trees.ids}
    conf_cnt = {t: 0 for t in trees.ids}
    for t in trees.base:
        if t not in trees.trunk_groups:
            continue
        gi = np.concatenate(trees.trunk_groups[t])
        conf_sum[t] += float(pts.confidence[gi].sum())
        conf_cnt[t] += len(gi)
    for k in range(len(f)):
        if f.tree[k] > 0:
            conf_sum[int(f.tree[k])] += f.confidence[k] * f.points[k]
            conf_cnt[int(f.tree[k])] += int(f.points[k])
    return {t: conf_sum[t] / conf_cnt[t] if conf_cnt[t] else float("nan") for t in trees.ids}


def _tree_rows(pts: _Points, opts: CountOptions, trees: _Trees, f: _Fruits, bs, canopy) -> list[dict[str, Any]]:
    """One per-tree row (docs/reports.md) per tree of the delineation."""
    from scipy.spatial import cKDTree

    from orchard_yield.orchard import sizing

    off = pts.offset
    can_n, can_hull, can_top = canopy
    f_mass, f_k = bs.mass_g, bs.k
    kg_lo, kg_hi = sizing.interval(bs.tree_draws_kg)
    f_low = f.points < opts.min_fruit_points
    orphan_xy = f.center[f.tree == 0, :2]
    orphan_kd = cKDTree(orphan_xy) if len(orphan_xy) else None
    confidence = _confidence(pts, trees, f)
    rows = []
    for i, t in enumerate(trees.ids):
        m = f.tree == t
        okm = m & f.sized
        dmm = f.diameter[okm] * 1000.0
        b = trees.base[t]
        n_f = int(f_k[m].sum())
        top = max(can_top[i], float(f.top[m].max()) if n_f else -np.inf)
        dist_border = float(min(b[0] - pts.lo[0], pts.hi[0] - b[0], b[1] - pts.lo[1], pts.hi[1] - b[1]))
        orphans_near = len(orphan_kd.query_ball_point(b[:2], opts.orphan_radius)) if orphan_kd is not None else 0
        conf = confidence[t]
        low_frac = float(f_low[m].mean()) if n_f else 0.0
        unsure = m & (f.p < opts.uncertain_p)
        gain = (f.tree != t) & (f.tree > 0) & (f.other == t) & (f.p < opts.uncertain_p)
        flags = {
            "flag_border": dist_border < opts.border_margin,
            "flag_low_points": n_f > 0 and low_frac > opts.low_point_fraction,
            "flag_orphans_nearby": orphans_near >= max(3, opts.orphan_fraction * n_f),
            "flag_low_confidence": bool(np.isfinite(conf) and conf < opts.low_confidence),
            "flag_no_trunk": trees.trunk_points[t] == 0,
            "flag_uncertain_boundary": n_f > 0 and (int(unsure.sum()) + int(gain.sum())) > 0.2 * n_f,
        }

        def pct(q: float, d=dmm) -> float:
            return float(np.percentile(d, q)) if len(d) else float("nan")

        rows.append({
            "tree_id": int(t), "row": int(trees.row[t]),
            "x": float(b[0] + off[0]), "y": float(b[1] + off[1]), "z": float(b[2] + off[2]),
            "tree_source": trees.source[t],
            "n_fruits": n_f, "n_fruits_low": n_f - int(f_k[unsure].sum()), "n_fruits_high": n_f + int(f_k[gain].sum()),
            "assignment_confidence": float(np.mean(f.p[m])) if n_f else float("nan"),
            "n_fruits_sized": int(okm.sum()), "n_merged": int((m & (f_k > 1)).sum()),
            "diameter_mean_mm": float(dmm.mean()) if len(dmm) else float("nan"),
            "diameter_p10_mm": pct(10), "diameter_p50_mm": pct(50), "diameter_p90_mm": pct(90),
            "diameter_tree_mm": float(bs.tree_mean_mm[i]), "diameter_tree_low_mm": float(bs.tree_low_mm[i]),
            "diameter_tree_high_mm": float(bs.tree_high_mm[i]),
            "fruit_mass_mean_g": float(f_mass[m].sum() / n_f) if n_f else float("nan"),
            "yield_kg": float(f_mass[m].sum() / 1000.0),
            "yield_kg_low": float(kg_lo[i]), "yield_kg_high": float(kg_hi[i]),
            "canopy_height_m": float(top - b[2]) if np.isfinite(top) else float("nan"),
            "canopy_volume_m3": float(can_hull[i]),
            "canopy_voxel_volume_m3": float(can_n[i] * opts.canopy_voxel**3),
            "trunk_points": int(trees.trunk_points[t]),
            "fruit_points": int(f.points[m].sum()),
            "low_point_fruits": int((m & f_low).sum()),
            "orphans_nearby": int(orphans_near),
            "border_distance_m": dist_border,
            "confidence": float(conf),
            **flags,
            "flags": ";".join(k[5:] for k, v in flags.items() if v),
        })  # fmt: skip
    return rows


def _calibrate(per_tree, hand, source: str | None, opts: CountOptions, bs):
    """Hand counts (a table already read) → the calibration and its columns on ``per_tree``; None without."""
    from orchard_yield.orchard import sizing

    cal = None
    if hand is not None:
        from orchard_yield.orchard.calibration import fit_calibration, match_hand_counts

        xy_abs = per_tree[["x", "y"]].to_numpy(dtype=np.float64) if len(per_tree) else np.zeros((0, 2))
        idx, hc, unmatched = match_hand_counts(hand, per_tree["tree_id"].to_numpy(), xy_abs, opts.calibration_radius)
        cal = fit_calibration(per_tree["n_fruits"].to_numpy()[idx], hc, seed=opts.seed, source=source,
                              unmatched=unmatched)  # fmt: skip
        per_tree["hand_count"] = np.nan
        per_tree.loc[idx, "hand_count"] = hc
    for col in CALIBRATED_COLUMNS:
        per_tree[col] = np.nan
    if "hand_count" not in per_tree:
        per_tree["hand_count"] = np.nan
    if cal is not None:
        n = per_tree["n_fruits"].to_numpy(dtype=np.float64)
        y = per_tree["yield_kg"].to_numpy(dtype=np.float64)
        per_tree["n_fruits_calibrated"], per_tree["n_fruits_calibrated_low"] = n * cal.factor, n * cal.low
        per_tree["n_fruits_calibrated_high"] = n * cal.high
        per_tree["yield_kg_calibrated"] = y * cal.factor
        cal_draws = bs.tree_draws_kg * sizing.calibration_draws(cal.low, cal.factor, cal.high, opts.seed)[:, None]
        per_tree["yield_kg_calibrated_low"], per_tree["yield_kg_calibrated_high"] = sizing.interval(cal_draws)
    return per_tree[PER_TREE_COLUMNS], cal


def count_trees(pts: _Points, opts: CountOptions, seg: SegmentTables, hand=None, hand_source: str | None = None):
    """(per_tree, fruits, summary, size_classes) from the labeled points and the delineation; ``hand`` are
    hand counts (orchard_yield.orchard.calibration.read_hand_counts) to calibrate with. Pure: no file I/O."""
    import pandas as pd

    from orchard_yield.orchard import sizing

    off = pts.offset
    trees = _trees(pts, seg)
    f = _fruits(pts, opts, seg)
    unknown = set(int(t) for t in f.tree if t > 0) - set(trees.ids)
    if unknown:  # the labeled cloud and trees.parquet are written together by segment
        raise InputError(f"segment outputs disagree: tree ids {sorted(unknown)[:5]} are not in trees.parquet",
                         "rerun `orchard-yield segment --force`")  # fmt: skip
    nf = len(f)
    row_of = [trees.row[t] for t in trees.ids]
    f_row = np.array([trees.row.get(int(t), 0) for t in f.tree], dtype=np.int32)
    # sizes and mass: shrinkage block → tree → fruit; unsized fruit take their tree's distribution
    bs = sizing.block_sizes(f.sizes, f.tree, trees.ids, opts)
    rows = _tree_rows(pts, opts, trees, f, bs, _canopy(pts, opts, seg, trees.ids))
    per_tree = pd.DataFrame(rows, columns=PER_TREE_COLUMNS[: len(PER_TREE_COLUMNS) - len(CALIBRATED_COLUMNS)])
    if per_tree.empty:
        per_tree = per_tree.astype({"tree_id": "int64", "row": "int64", "n_fruits": "int64"})
    per_tree, cal = _calibrate(per_tree, hand, hand_source, opts, bs)
    fruits = pd.DataFrame({
        "fruit_id": f.ids.astype(np.int64), "tree_id": f.tree.astype(np.int64), "row": f_row,
        "assigned": pd.Series(np.where(f.tree > 0, "tree", "orphan").astype(object), dtype=object).astype(str),
        "tree_p": f.p, "tree_other": f.other,
        "x": f.center[:, 0] + off[0], "y": f.center[:, 1] + off[1], "z": f.center[:, 2] + off[2],
        "diameter_mm": f.diameter * 1000.0, "diameter_fit_ok": f.sized, "mass_g": bs.mass_g,
        "points": f.points, "low_points": f.points < opts.min_fruit_points, "confidence": f.confidence,
        "fruit_count_k": bs.k, "diameter_sd_mm": np.array([s.diameter_sd for s in f.sizes]) * 1000.0,
        "cap_deg": np.array([s.cap_deg for s in f.sizes]), "size_reason": [s.reason for s in f.sizes],
        "diameter_post_mm": bs.post_mm, "diameter_post_sd_mm": bs.post_sd_mm,
    }, columns=FRUIT_COLUMNS)  # fmt: skip
    size_classes = sizing.size_class_table(bs.part_tree, f_row[np.repeat(np.arange(nf), bs.k)] if nf else f_row,
                                           bs.part_post_mm, bs.part_post_sd_mm, bs.part_measured_mm,
                                           opts.size_classes, trees.ids, [int(r) for r in row_of])  # fmt: skip
    summary = _summary(per_tree, fruits, pts, opts, cal, seg.rows)
    summary["instances_below_min_points"] = f.n_tiny
    sizing.add_summary(summary, bs, f.noise, fruits, per_tree, cal, opts)
    return per_tree, fruits, summary, size_classes


def _hull_volume(c: np.ndarray, voxel: float) -> float:
    """Convex-hull volume of voxel centres, the voxels' own volume when they are too few or flat."""
    from scipy.spatial import ConvexHull, QhullError

    if len(c) >= 4:
        try:
            return float(ConvexHull(c).volume)
        except QhullError:  # coplanar voxels
            pass
    return float(len(c) * voxel**3)


PER_TREE_COLUMNS = [
    "tree_id", "row", "x", "y", "z", "tree_source", "n_fruits", "n_fruits_low", "n_fruits_high",
    "assignment_confidence", "n_fruits_sized", "n_merged",
    "diameter_mean_mm", "diameter_p10_mm", "diameter_p50_mm", "diameter_p90_mm",
    "diameter_tree_mm", "diameter_tree_low_mm", "diameter_tree_high_mm", "fruit_mass_mean_g",
    "yield_kg", "yield_kg_low", "yield_kg_high",
    "canopy_height_m", "canopy_volume_m3", "canopy_voxel_volume_m3", "trunk_points", "fruit_points",
    "low_point_fruits", "orphans_nearby", "border_distance_m", "confidence",
    "flag_border", "flag_low_points", "flag_orphans_nearby", "flag_low_confidence", "flag_no_trunk",
    "flag_uncertain_boundary", "flags",
    "hand_count", "n_fruits_calibrated", "n_fruits_calibrated_low", "n_fruits_calibrated_high",
    "yield_kg_calibrated", "yield_kg_calibrated_low", "yield_kg_calibrated_high",
]  # fmt: skip
CALIBRATED_COLUMNS = PER_TREE_COLUMNS[-6:]
FRUIT_COLUMNS = ["fruit_id", "tree_id", "row", "assigned", "tree_p", "tree_other", "x", "y", "z", "diameter_mm",
                 "diameter_fit_ok", "mass_g", "points", "low_points", "confidence", "fruit_count_k", "diameter_sd_mm",
                 "cap_deg", "size_reason", "diameter_post_mm", "diameter_post_sd_mm"]  # fmt: skip


def _num(v: float) -> float | None:
    return None if v is None or not math.isfinite(v) else round(float(v), 6)


def _summary(per_tree, fruits, pts: _Points, opts: CountOptions, cal, rows_df) -> dict:
    by_row = []
    lines = {int(r.row): r for r in rows_df.itertuples(index=False)}
    for r, g in per_tree.groupby("row", sort=True):
        line = lines.get(int(r))
        by_row.append({
            "row": int(r), "trees": len(g), "fruits": int(g["n_fruits"].sum()), "yield_kg": _num(g["yield_kg"].sum()),
            "fruits_calibrated": _num(g["n_fruits_calibrated"].sum()) if cal else None,
            "yield_kg_calibrated": _num(g["yield_kg_calibrated"].sum()) if cal else None,
            "fruits_low": int(g["n_fruits_low"].sum()), "fruits_high": int(g["n_fruits_high"].sum()),
            "tree_spacing_m": _num(line.tree_spacing_m) if line else None,
            "direction": [_num(line.direction_x), _num(line.direction_y)] if line else None,
            "point": [_num(line.x), _num(line.y)] if line else None,
        })  # fmt: skip
    ok = fruits["diameter_fit_ok"].to_numpy(bool)
    d = fruits["diameter_mm"].to_numpy()[ok]
    fk = fruits["fruit_count_k"]  # an instance holding k merged fruit counts k
    flag_cols = [c for c in per_tree.columns if c.startswith("flag_")]
    s = {
        "trees": len(per_tree),
        "rows": len(by_row),
        "fruits": int(fk.sum()),
        "fruits_on_trees": int(fk[fruits["tree_id"] > 0].sum()),
        "fruits_uncertain_tree": int(fk[fruits["tree_p"] < opts.uncertain_p].sum()),
        "tree_sources": {str(k): int(v) for k, v in per_tree["tree_source"].value_counts().sort_index().items()},
        "tree_spacing_m": _num(float(rows_df["block_tree_spacing_m"].iloc[0])) if len(rows_df) else None,
        **_layout(rows_df),
        "orphans": int(fk[fruits["tree_id"] == 0].sum()),
        "yield_kg": _num(per_tree["yield_kg"].sum()),
        "orphan_kg": _num(fruits.loc[fruits["tree_id"] == 0, "mass_g"].sum() / 1000.0),
        "diameter_mean_mm": _num(d.mean()) if len(d) else None,
        "diameter_p50_mm": _num(np.percentile(d, 50)) if len(d) else None,
        "fruits_sized": int(ok.sum()),
        "density_g_cm3": opts.density,
        "points": pts.points,
        "apple_points_without_instance": int(((pts.semantic == APPLE) & (pts.instance <= 0)).sum()),
        "confidence_field": pts.has_confidence,
        "flags": {c[5:]: int(per_tree[c].sum()) for c in flag_cols},
        "by_row": by_row,
        "calibration": cal.as_dict() if cal else None,
        "calibration_statement": cal.statement()
        if cal
        else "Not calibrated: counts are detected (visible) fruit.",
    }
    if cal:
        s["fruits_calibrated"] = _num(per_tree["n_fruits_calibrated"].sum())
        s["fruits_calibrated_low"] = _num(per_tree["n_fruits_calibrated_low"].sum())
        s["fruits_calibrated_high"] = _num(per_tree["n_fruits_calibrated_high"].sum())
        s["yield_kg_calibrated"] = _num(per_tree["yield_kg_calibrated"].sum())
        s["yield_kg_calibrated_low"] = _num(per_tree["yield_kg_calibrated_low"].sum())
        s["yield_kg_calibrated_high"] = _num(per_tree["yield_kg_calibrated_high"].sum())
    return s


def fruit_note(segment_manifest: dict | None) -> str | None:
    """The warning for a cloud segmented without colour (segment's ``extra.model_choice``, written only
    for such clouds), or None: the colourless model finds trees and trunks but few apples, and the grey
    fallback none (docs/model-card.md, "Colourless model")."""
    choice = ((segment_manifest or {}).get("extra") or {}).get("model_choice") or {}
    if not choice:
        return None
    how = ("it was segmented as uniform grey by a colour model" if choice.get("input_features") == "rgb"
           else "the colourless model finds trees and trunks but few of the apples")  # fmt: skip
    return (f"the cloud has no colour and {how}: fruit counts and kilograms are not reliable (undercounts); "
            "count a coloured cloud of the block, or calibrate with hand counts (--calibration)")


# ============================================================================ stage
# input name (in count's manifest) → the segment output it is (docs/workspace.md)
SEGMENT_OUTPUTS = {"labeled": "labeled_ply", "instances": "instances", "trees": "trees", "rows": "rows"}


def _segment_outputs(ws: Workspace) -> dict[str, Path]:
    """The finished segment stage's outputs that count reads: SEGMENT_OUTPUTS."""
    ws.require("segment", " (count needs its labeled cloud)")
    found = {name: ws.output("segment", key) for name, key in SEGMENT_OUTPUTS.items()}
    for p in found.values():
        if not p.is_file():
            raise InputError(f"workspace {ws.root}: segment output {p.name} is missing", "rerun `orchard-yield segment`")
    return found


def read_segment_tables(found: dict[str, Path]) -> SegmentTables:
    import pandas as pd

    return SegmentTables(*(pd.read_parquet(found[f]) for f in ("trees", "rows", "instances")))


def write_table(df, path: Path) -> None:
    """Atomic Parquet (or CSV, by extension) with deterministic bytes."""
    from orchard_yield.runtime.files import atomic_path

    with atomic_path(path) as tmp:
        if path.suffix == ".csv":
            df.to_csv(tmp, index=False, lineterminator="\n")
        else:
            df.to_parquet(tmp, index=False, engine="pyarrow")


def run_count(
    workspace: str | Path,
    options: CountOptions | None = None,
    force: bool = False,
    dry_run: bool = False,
    calibration: str | Path | None = None,
):
    """Count fruits per tree in ``WS/segment/labeled.ply`` → ``WS/count/`` (see module docstring)."""
    from orchard_yield.runtime.files import atomic_write_json
    from orchard_yield.runtime.progress import info

    opts = options or CountOptions()
    ws = Workspace(workspace, create=False)
    seg_files = _segment_outputs(ws)
    labeled = seg_files["labeled"]
    calibration = calibration or opts.calibration
    cal_path = Path(calibration).absolute() if calibration else None
    hand = None
    if cal_path is not None:
        from orchard_yield.orchard.calibration import read_hand_counts

        hand = read_hand_counts(cal_path)  # read (and checked) before any work
    from orchard_yield.orchard.fruit_verify import VERIFIER_PATH, Verifier

    ver_path = Path(opts.fruit_verifier).absolute() if opts.fruit_verifier else VERIFIER_PATH
    verifier = Verifier.load(ver_path)  # a missing or foreign file is one line before any work
    from orchard_yield.orchard.fruit_verify import operating_min_p, tree_prior_strength

    strength = tree_prior_strength(verifier, opts.tree_prior)  # so is a verifier that cannot adapt to trees
    min_p = operating_min_p(verifier, opts.min_p_fruit)

    def body(run: StageRun) -> dict[str, Path]:
        with run.timed("read"):
            pts = _read_labeled(labeled, opts)
            seg = read_segment_tables(seg_files)
        with run.timed("verify"):  # p_fruit per apple instance; those below min_p_fruit leave pts
            from orchard_yield.orchard.fruit_verify import verify_labeled

            verified = verify_labeled(labeled, pts, min_p, opts.chunk_points, verifier, strength,
                                      opts.min_points)  # fmt: skip
        with run.timed("count"):
            per_tree, fruits, summary, size_classes = count_trees(pts, opts, seg, hand, str(cal_path) if cal_path else None)
            verified.annotate(per_tree, fruits, summary)
        d = run.dir
        outs: dict[str, Path] = {}
        from orchard_yield.io import gis
        from orchard_yield.io.crs import describe, read_crs, read_scale

        crs = read_crs(labeled)  # the input cloud's CRS and scale, carried by tile → segment (io/crs.py)
        summary["crs"] = None if crs is None else {k: crs[k] for k in ("name", "epsg", "source")}
        summary["crs_note"] = describe(crs) if crs else gis.NO_CRS_NOTE
        scale = read_scale(labeled) or {"metric": True, "note": None}  # no record: a scan, metric
        summary["metric"], summary["metric_note"] = bool(scale["metric"]), scale.get("note")
        summary["fruit_note"] = fruit_note(ws.manifest("segment"))
        notes = [f"the cloud is NOT metric ({scale.get('note') or 'unscaled'}): diameters and kg are wrong"
                 if not summary["metric"] else None, summary["layout_note"], summary["fruit_note"]]  # fmt: skip
        if any(notes):
            from orchard_yield.runtime.progress import warn

            for note in filter(None, notes):
                warn(f"count: {note}")
        with run.timed("write"):
            if opts.per_tree:
                gis.write_parquet(per_tree, d / "per_tree.parquet", crs)
                write_table(per_tree, d / "per_tree.csv")
                outs.update(per_tree=d / "per_tree.parquet", per_tree_csv=d / "per_tree.csv")
            else:
                for stale in ("per_tree.parquet", "per_tree.csv"):
                    (d / stale).unlink(missing_ok=True)
            gis.write_parquet(fruits, d / "fruits.parquet", crs)
            write_table(fruits, d / "fruits.csv")
            write_table(size_classes, d / "size_classes.parquet")
            write_table(size_classes, d / "size_classes.csv")
            outs.update(gis.export_count(d, per_tree if opts.per_tree else None, fruits, summary, crs))
            atomic_write_json(d / "summary.json", summary)
        outs.update(fruits=d / "fruits.parquet", fruits_csv=d / "fruits.csv", summary=d / "summary.json",
                    size_classes=d / "size_classes.parquet", size_classes_csv=d / "size_classes.csv")
        run.counts.update(trees=summary["trees"], fruits=summary["fruits"], orphans=summary["orphans"],
                          yield_kg=summary["yield_kg"])  # fmt: skip
        if summary["calibration"]:
            run.extra["calibration"] = summary["calibration"]
        kg = summary["yield_kg"] or 0.0
        info(f"count: {summary['trees']} trees in {summary['rows']} rows, {summary['fruits']} fruits "
             f"({summary['orphans']} orphans), {kg:.1f} kg")  # fmt: skip
        if summary["calibration"]:
            info(summary["calibration_statement"])
        return outs

    inputs: dict[str, Any] = {**seg_files, "fruit_verifier": ver_path}  # a retrained verifier reruns count
    if cal_path is not None:
        inputs["calibration"] = cal_path
    o = opts.model_dump()
    o.pop("chunk_points")
    o.pop("calibration")
    o.pop("fruit_verifier")
    o["tree_prior"] = strength  # the strength used (the file's when not given; the file is hashed as well)
    o["min_p_fruit"] = min_p  # likewise the operating point used
    return run_stage(ws, STAGE, inputs, o, body, CODE_VERSION, force=force, dry_run=dry_run)


def load_count(workspace: str | Path) -> dict[str, Any]:
    """The count stage's tables and summary of a workspace: {"per_tree", "fruits", "summary", "manifest"}."""
    import pandas as pd

    ws = Workspace(workspace, create=False)
    m = ws.require("count", " (the report needs per-tree counts)")
    if "per_tree" not in m["outputs"]:
        raise InputError(
            f"workspace {ws.root}: count ran without --per-tree", "rerun `orchard-yield count --per-tree`"
        )
    return {
        "per_tree": pd.read_parquet(ws.output("count", "per_tree")),
        "fruits": pd.read_parquet(ws.output("count", "fruits")),
        "summary": json.loads(ws.output("count", "summary").read_text()),
        "manifest": m,
    }


def run(ws: Workspace, options: CountOptions, *, source: Path | None = None, force: bool = False,
        dry_run: bool = False, executor: Any = None) -> Plan:  # fmt: skip
    """The stage contract (orchard_yield.stages): reads the segment stage's outputs."""
    return run_count(ws.root, options, force=force, dry_run=dry_run)
