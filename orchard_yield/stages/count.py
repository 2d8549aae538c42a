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
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from orchard_yield.errors import InputError
from orchard_yield.orchard.fruit_verify import DEFAULT_MIN_P
from orchard_yield.labels import APPLE, CANOPY, TRUNK
from orchard_yield.runtime.workspace import StageRun, Workspace, run_stage

STAGE = "count"
CODE_VERSION = "5"  # 2: CRS in Parquet metadata, summary.json, GeoPackage/GeoJSON; 3: trees from segment's
# delineation, count intervals; 4: noise-aware sizing, merged fruit, shrinkage, kg intervals, size classes;
# 5: fruit verifier (p_fruit, n_fruits_expected, min_p_fruit)
DEFAULT_DENSITY = 0.808  # g/cm³, apple flesh as measured for apples


@dataclass(frozen=True)
class CountOptions:
    per_tree: bool = True
    density: float = DEFAULT_DENSITY  # g/cm³
    min_diameter: float = 0.05  # m, sphere-fit prior
    max_diameter: float = 0.10  # m
    fit_tolerance: float = 0.004  # m, RANSAC inlier distance (floor; the noise scale inflates it)
    noise: float | None = None  # m, point noise scale; None = estimated from the apple points (sizing.py)
    noise_model: str = "line_of_sight"  # noise along the sensor's rays (radial on a fruit's cap) or "isotropic"
    max_diameter_sd: float = 0.006  # m, a fruit whose diameter is less certain than this is not sized
    min_cap_deg: float = 60.0  # degrees, a fruit seen over a smaller cap is not sized
    size_min_points: int = 8  # fewer points: not sized
    merge_extent: float = 1.35  # × the diameter range's middle: a wider instance is tested for merged fruit
    max_merged: int = 3  # most fruits one instance may hold (1 = never split)
    bootstrap: int = 8  # parametric-bootstrap refits per fruit that correct a one-sided view's noise bias (0 = off)
    size_classes: tuple[float, ...] = (60.0, 65.0, 70.0, 75.0, 80.0, 85.0, 90.0)  # mm, class edges
    min_points: int = 5  # apple instances with fewer points are not counted (not verifiable as a fruit)
    min_fruit_points: int = 30  # fewer points: a "low-point" fruit (size unreliable)
    low_point_fraction: float = 0.3  # a tree with more low-point fruits than this is flagged
    canopy_voxel: float = 0.05  # m
    base_band: float = 0.05  # m
    border_margin: float = 0.75  # m, trunk closer than this to the scan's XY border → flagged as cut
    orphan_radius: float = 2.0  # m, orphans counted around each tree
    orphan_fraction: float = 0.2  # more orphans nearby than this × n_fruits (and ≥ 3) → flagged
    low_confidence: float = 0.5
    uncertain_p: float = 0.8  # fruit whose tree assignment confidence is below this widen the count interval
    min_p_fruit: float = DEFAULT_MIN_P  # apple instances the fruit verifier gives a lower p_fruit are not counted
    calibration_radius: float = 1.0  # m, hand-count position → nearest trunk
    seed: int = 0
    calibration: str | None = None  # hand-count CSV (hashed as an input, not an option)
    chunk_points: int = 2_000_000

    @classmethod
    def checked(cls, **kw: Any) -> CountOptions:
        o = cls(**{k: v for k, v in kw.items() if v is not None})

        def pos(name: str, hi: float, unit: str = "m") -> None:
            v = getattr(o, name)
            if not (isinstance(v, int | float) and math.isfinite(v) and 0 < v <= hi):
                raise InputError(f"--{name.replace('_', '-')} must be a number in (0, {hi}] {unit} (got {v})")

        pos("density", 2.0, "g/cm³")
        for name, hi in (("canopy_voxel", 1), ("base_band", 2), ("border_margin", 20), ("orphan_radius", 20),
                         ("fit_tolerance", 0.05), ("calibration_radius", 10)):  # fmt: skip
            pos(name, hi)
        if not (0.005 <= o.min_diameter < o.max_diameter <= 0.5):
            raise InputError(
                f"fruit diameter prior must satisfy 0.005 ≤ min < max ≤ 0.5 m "
                f"(got --min-diameter {o.min_diameter}, --max-diameter {o.max_diameter})",
                "apples are about 0.05–0.10 m",
            )
        for name in ("low_point_fraction", "orphan_fraction", "low_confidence", "uncertain_p", "min_p_fruit"):
            v = getattr(o, name)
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
        pos("max_diameter_sd", 0.1)
        if not (math.isfinite(o.min_cap_deg) and 0 <= o.min_cap_deg <= 360):
            raise InputError(f"--min-cap-deg must be between 0 and 360 (got {o.min_cap_deg})")
        if not 0 <= o.bootstrap <= 200:
            raise InputError(f"bootstrap refits must be between 0 and 200 (got {o.bootstrap})")
        if not 6 <= o.size_min_points <= 10_000:
            raise InputError(f"--size-min-points must be between 6 and 10000 (got {o.size_min_points})")
        if not (math.isfinite(o.merge_extent) and 1 < o.merge_extent <= 10) or not 1 <= o.max_merged <= 10:
            raise InputError(f"merged fruit: need 1 < merge_extent ≤ 10 and 1 ≤ max_merged ≤ 10 "
                             f"(got {o.merge_extent}, {o.max_merged})")  # fmt: skip
        from orchard_yield.orchard.sizing import validate_classes

        o = replace(o, size_classes=validate_classes(o.size_classes))
        if o.chunk_points < 1000:
            raise InputError("chunk size must be at least 1000 points")
        return o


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


def count_trees(pts: _Points, opts: CountOptions, seg: SegmentTables, calibration_csv: Path | None = None):
    """(per_tree DataFrame, fruits DataFrame, summary dict) from the labeled points and the delineation."""
    import pandas as pd
    from scipy.spatial import cKDTree

    from orchard_yield.orchard import sizing
    off = pts.offset
    # ---------------------------------------------------------------- trees (segment's delineation)
    trees_df = seg.trees
    trunk_trees = [int(t) for t in trees_df["tree_id"]]
    base: dict[int, np.ndarray] = {}
    trunk_n: dict[int, int] = {}
    row_of_tree: dict[int, int] = {}
    for r in trees_df.itertuples(index=False):
        base[int(r.tree_id)] = np.array([r.x - off[0], r.y - off[1], r.z - off[2]])
        trunk_n[int(r.tree_id)] = int(r.trunk_points)
        row_of_tree[int(r.tree_id)] = int(r.row)
    source_of = dict(zip(trees_df["tree_id"].astype(int), trees_df["source"].astype(str)))
    tmask = pts.semantic == TRUNK
    tree_pts: dict[int, list[np.ndarray]] = {}
    for t, g in zip(*_groups(np.where(tmask, pts.tree, 0))):
        tree_pts.setdefault(int(t), []).append(g)

    # ---------------------------------------------------------------- fruits
    amask = pts.semantic == APPLE
    a_idx = np.flatnonzero(amask)
    f_ids, f_groups = _groups(pts.instance[a_idx])
    sizes = np.array([len(g) for g in f_groups], dtype=np.int64)
    tiny = sizes < opts.min_points
    n_tiny = int(tiny.sum())
    f_ids, f_groups = f_ids[~tiny], [g for g, t in zip(f_groups, tiny) if not t]
    nf = len(f_ids)
    f_center = np.zeros((nf, 3))
    f_diam = np.zeros(nf)
    f_ok = np.zeros(nf, bool)
    f_points = np.zeros(nf, np.int64)
    f_conf = np.zeros(nf, np.float64)
    f_tree = np.zeros(nf, np.int64)
    f_top = np.zeros(nf)
    noise, f_size = sizing.size_fruits([pts.xyz[a_idx[g]] for g in f_groups], opts, f_ids)
    for k, g in enumerate(f_groups):
        gi = a_idx[g]
        p = pts.xyz[gi]
        fs = f_size[k]
        f_center[k], f_diam[k], f_ok[k] = fs.center, fs.diameter, fs.sized
        f_points[k] = len(gi)
        f_conf[k] = float(pts.confidence[gi].mean())
        f_tree[k] = _mode_nonzero(pts.tree[gi])
        f_top[k] = float(p[:, 2].max())
    f_assigned = np.where(f_tree > 0, "tree", "orphan").astype(object)
    inst = seg.instances.set_index("id") if len(seg.instances) else None
    f_p = np.ones(nf)
    f_other = np.zeros(nf, np.int64)
    if inst is not None and "tree_p" in inst:
        hit = np.isin(f_ids, inst.index.to_numpy())
        f_p[hit] = inst.loc[f_ids[hit], "tree_p"].to_numpy(np.float64)
        f_other[hit] = inst.loc[f_ids[hit], "tree_other"].to_numpy(np.int64)
    f_p = np.where(f_tree > 0, np.nan_to_num(f_p, nan=1.0), np.nan)

    # ---------------------------------------------------------------- trees table skeleton
    unknown = set(int(t) for t in f_tree if t > 0) - set(trunk_trees)
    if unknown:  # the labeled cloud and trees.parquet are written together by segment
        raise InputError(f"segment outputs disagree: tree ids {sorted(unknown)[:5]} are not in trees.parquet",
                         "rerun `orchard-yield segment --force`")  # fmt: skip
    all_trees = sorted(trunk_trees)
    nt = len(all_trees)
    row_of = np.array([row_of_tree[t] for t in all_trees], dtype=np.int32)
    f_row = np.array([row_of_tree.get(int(t), 0) for t in f_tree], dtype=np.int32)

    # sizes and mass: shrinkage block → tree → fruit; unsized fruit take their tree's distribution
    bs = sizing.block_sizes(f_size, f_tree, all_trees, opts)
    f_mass, f_k = bs.mass_g, bs.k
    kg_lo, kg_hi = sizing.interval(bs.tree_draws_kg)
    f_low = f_points < opts.min_fruit_points

    # ---------------------------------------------------------------- canopy per tree
    cv = pts.canopy_vox
    can_n = np.zeros(nt, np.int64)
    can_hull = np.zeros(nt)
    can_top = np.full(nt, -np.inf)
    if len(cv) and nt:
        dl = seg.delineation()
        centres = (cv + 0.5) * opts.canopy_voxel
        tid_c, _, _, _ = dl.assign(centres[:, :2] + off[:2] - dl.frame)
        tpos_all = {t: i for i, t in enumerate(all_trees)}
        m = tid_c > 0
        centres = centres[m]
        j = np.array([tpos_all[int(t)] for t in tid_c[m]], dtype=np.int64)
        order = np.argsort(j, kind="stable")
        js = j[order]
        u, start = np.unique(js, return_index=True)
        for ti, grp in zip(u, np.split(order, start[1:])):
            c = centres[grp]
            can_n[ti] = len(c)
            can_top[ti] = c[:, 2].max() + opts.canopy_voxel / 2
            can_hull[ti] = _hull_volume(c, opts.canopy_voxel)

    # ---------------------------------------------------------------- per-tree rows
    orphan_xy = f_center[f_tree == 0, :2]
    orphan_kd = cKDTree(orphan_xy) if len(orphan_xy) else None
    rows = []
    conf_sum = {t: 0.0 for t in all_trees}
    conf_cnt = {t: 0 for t in all_trees}
    for t in trunk_trees:
        if t not in tree_pts:
            continue
        gi = np.concatenate(tree_pts[t])
        conf_sum[t] += float(pts.confidence[gi].sum())
        conf_cnt[t] += len(gi)
    for k in range(nf):
        if f_tree[k] > 0:
            conf_sum[int(f_tree[k])] += f_conf[k] * f_points[k]
            conf_cnt[int(f_tree[k])] += int(f_points[k])
    for i, t in enumerate(all_trees):
        m = f_tree == t
        okm = m & f_ok
        dmm = f_diam[okm] * 1000.0
        b = base[t]
        n_f = int(f_k[m].sum())
        top = max(can_top[i], float(f_top[m].max()) if n_f else -np.inf)
        height = float(top - b[2]) if np.isfinite(top) else float("nan")
        dist_border = float(min(b[0] - pts.lo[0], pts.hi[0] - b[0], b[1] - pts.lo[1], pts.hi[1] - b[1]))
        orphans_near = (
            len(orphan_kd.query_ball_point(b[:2], opts.orphan_radius)) if orphan_kd is not None else 0
        )
        conf = conf_sum[t] / conf_cnt[t] if conf_cnt[t] else float("nan")
        low_frac = float(f_low[m].mean()) if n_f else 0.0
        unsure = m & (f_p < opts.uncertain_p)
        gain = (f_tree != t) & (f_tree > 0) & (f_other == t) & (f_p < opts.uncertain_p)
        flags = {
            "flag_border": dist_border < opts.border_margin,
            "flag_low_points": n_f > 0 and low_frac > opts.low_point_fraction,
            "flag_orphans_nearby": orphans_near >= max(3, opts.orphan_fraction * n_f),
            "flag_low_confidence": bool(np.isfinite(conf) and conf < opts.low_confidence),
            "flag_no_trunk": trunk_n[t] == 0,
            "flag_uncertain_boundary": n_f > 0 and (int(unsure.sum()) + int(gain.sum())) > 0.2 * n_f,
        }
        rows.append({
            "tree_id": int(t), "row": int(row_of[i]),
            "x": float(b[0] + off[0]), "y": float(b[1] + off[1]), "z": float(b[2] + off[2]),
            "tree_source": source_of[t],
            "n_fruits": n_f, "n_fruits_low": n_f - int(f_k[unsure].sum()), "n_fruits_high": n_f + int(f_k[gain].sum()),
            "assignment_confidence": float(np.mean(f_p[m])) if n_f else float("nan"),
            "n_fruits_sized": int(okm.sum()), "n_merged": int((m & (f_k > 1)).sum()),
            "diameter_mean_mm": float(dmm.mean()) if len(dmm) else float("nan"),
            "diameter_p10_mm": float(np.percentile(dmm, 10)) if len(dmm) else float("nan"),
            "diameter_p50_mm": float(np.percentile(dmm, 50)) if len(dmm) else float("nan"),
            "diameter_p90_mm": float(np.percentile(dmm, 90)) if len(dmm) else float("nan"),
            "diameter_tree_mm": float(bs.tree_mean_mm[i]), "diameter_tree_low_mm": float(bs.tree_low_mm[i]),
            "diameter_tree_high_mm": float(bs.tree_high_mm[i]),
            "fruit_mass_mean_g": float(f_mass[m].sum() / n_f) if n_f else float("nan"),
            "yield_kg": float(f_mass[m].sum() / 1000.0),
            "yield_kg_low": float(kg_lo[i]), "yield_kg_high": float(kg_hi[i]),
            "canopy_height_m": height,
            "canopy_volume_m3": float(can_hull[i]),
            "canopy_voxel_volume_m3": float(can_n[i] * opts.canopy_voxel**3),
            "trunk_points": int(trunk_n[t]),
            "fruit_points": int(f_points[m].sum()),
            "low_point_fruits": int((m & f_low).sum()),
            "orphans_nearby": int(orphans_near),
            "border_distance_m": dist_border,
            "confidence": float(conf),
            **flags,
            "flags": ";".join(k[5:] for k, v in flags.items() if v),
        })  # fmt: skip
    per_tree = pd.DataFrame(rows, columns=PER_TREE_COLUMNS[: len(PER_TREE_COLUMNS) - len(CALIBRATED_COLUMNS)])
    if per_tree.empty:
        per_tree = per_tree.astype({"tree_id": "int64", "row": "int64", "n_fruits": "int64"})

    # ---------------------------------------------------------------- calibration
    cal = None
    if calibration_csv is not None:
        from orchard_yield.orchard.calibration import fit_calibration, match_hand_counts, read_hand_counts

        hand = read_hand_counts(calibration_csv)
        xy_abs = per_tree[["x", "y"]].to_numpy(dtype=np.float64) if nt else np.zeros((0, 2))
        idx, hc, unmatched = match_hand_counts(
            hand, per_tree["tree_id"].to_numpy(), xy_abs, opts.calibration_radius
        )
        cal = fit_calibration(per_tree["n_fruits"].to_numpy()[idx], hc, seed=opts.seed,
                              source=str(calibration_csv), unmatched=unmatched)  # fmt: skip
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
    per_tree = per_tree[PER_TREE_COLUMNS]

    fruits = pd.DataFrame({
        "fruit_id": f_ids.astype(np.int64), "tree_id": f_tree.astype(np.int64), "row": f_row,
        "assigned": pd.Series(f_assigned, dtype=object).astype(str), "tree_p": f_p, "tree_other": f_other,
        "x": f_center[:, 0] + off[0], "y": f_center[:, 1] + off[1], "z": f_center[:, 2] + off[2],
        "diameter_mm": f_diam * 1000.0, "diameter_fit_ok": f_ok, "mass_g": f_mass,
        "points": f_points, "low_points": f_low, "confidence": f_conf,
        "fruit_count_k": f_k, "diameter_sd_mm": np.array([f.diameter_sd for f in f_size]) * 1000.0,
        "cap_deg": np.array([f.cap_deg for f in f_size]), "size_reason": [f.reason for f in f_size],
        "diameter_post_mm": bs.post_mm, "diameter_post_sd_mm": bs.post_sd_mm,
    }, columns=FRUIT_COLUMNS)  # fmt: skip
    size_classes = sizing.size_class_table(bs.part_tree, f_row[np.repeat(np.arange(nf), f_k)] if nf else f_row,
                                           bs.part_post_mm, bs.part_post_sd_mm, bs.part_measured_mm,
                                           opts.size_classes, all_trees, [int(r) for r in row_of])  # fmt: skip

    summary = _summary(per_tree, fruits, pts, opts, cal, seg.rows)
    summary["instances_below_min_points"] = n_tiny
    sizing.add_summary(summary, bs, noise, fruits, per_tree, cal, opts)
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


# ============================================================================ stage
SEGMENT_FILES = ("labeled.ply", "instances.parquet", "trees.parquet", "rows.parquet")


def _segment_outputs(ws: Workspace) -> dict[str, Path]:
    """The finished segment stage's files that count reads (by file name): SEGMENT_FILES."""
    m = ws.require("segment", " (count needs its labeled cloud)")
    found: dict[str, Path] = {}
    for rec in m["outputs"].values():
        p = ws.root / rec["path"]
        if p.name in SEGMENT_FILES:
            found[p.name] = p
    for name in SEGMENT_FILES:
        if name not in found or not found[name].is_file():
            raise InputError(
                f"workspace {ws.root}: segment output {name} is missing", "rerun `orchard-yield segment`"
            )
    return found


def read_segment_tables(found: dict[str, Path]) -> SegmentTables:
    import pandas as pd

    return SegmentTables(*(pd.read_parquet(found[f]) for f in ("trees.parquet", "rows.parquet", "instances.parquet")))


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
    labeled = seg_files["labeled.ply"]
    calibration = calibration or opts.calibration
    cal_path = Path(calibration).absolute() if calibration else None
    if cal_path is not None:
        from orchard_yield.orchard.calibration import read_hand_counts

        read_hand_counts(cal_path)  # validate before any work

    def body(run: StageRun) -> dict[str, Path]:
        with run.timed("read"):
            pts = _read_labeled(labeled, opts)
            seg = read_segment_tables(seg_files)
        with run.timed("verify"):  # p_fruit per apple instance; those below min_p_fruit leave pts
            from orchard_yield.orchard.fruit_verify import verify_labeled

            verified = verify_labeled(labeled, pts, opts.min_p_fruit, opts.chunk_points)
        with run.timed("count"):
            per_tree, fruits, summary, size_classes = count_trees(pts, opts, seg, cal_path)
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
        if not summary["metric"]:
            from orchard_yield.runtime.progress import warn

            warn(f"count: the cloud is NOT metric ({scale.get('note') or 'unscaled'}): diameters and kg are wrong")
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

    inputs: dict[str, Any] = {k.split(".")[0]: v for k, v in seg_files.items()}
    if cal_path is not None:
        inputs["calibration"] = cal_path
    o = asdict(opts)
    o.pop("chunk_points")
    o.pop("calibration")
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
