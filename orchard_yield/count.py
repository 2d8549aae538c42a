"""The `count` stage: labeled orchard cloud → fruits per tree, sizes, mass, yield and quality flags.

Reads ``WS/segment/labeled.ply`` in chunks (memory: the apple and trunk points plus one chunk
and the canopy's voxel set) and writes ``WS/count/``: ``per_tree.parquet|csv``,
``fruits.parquet|csv`` and ``summary.json``. Columns and units: docs/reports.md.

- A fruit is an apple instance; its tree is the most common non-zero ``tree`` label of its
  points. Fruits without a tree go to the nearest trunk within ``assign_radius`` (flagged
  ``assigned=nearest_trunk``); the rest are orphans (tree 0).
- Trunk base: centroid of the trunk's lowest points (within ``base_band`` of its 2nd z percentile).
- Diameter: robust sphere fit (:mod:`orchard_yield.spherefit`); mass = ρ·π·d³/6.
- Canopy: canopy voxels go to the nearest trunk (XY) within ``canopy_radius``; height is the
  top of the tree's canopy or fruit above the trunk base, volume the convex hull of its voxels.
- Rows from trunk positions (:mod:`orchard_yield.rows`); calibration by hand counts
  (:mod:`orchard_yield.calibration`)."""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from .errors import InputError
from .fruit_verify import DEFAULT_MIN_P
from .labels import APPLE, CANOPY, TRUNK
from .workspace import StageRun, Workspace, run_stage

STAGE = "count"
CODE_VERSION = "2"  # 2: fruit verifier (p_fruit, n_fruits_expected)
DEFAULT_DENSITY = 0.808  # g/cm³, apple flesh as measured for apples


@dataclass(frozen=True)
class CountOptions:
    per_tree: bool = True
    density: float = DEFAULT_DENSITY  # g/cm³
    assign_radius: float = 1.0  # m, tree-less fruit → nearest trunk within this XY distance
    min_diameter: float = 0.05  # m, sphere-fit prior
    max_diameter: float = 0.10  # m
    fit_tolerance: float = 0.004  # m, RANSAC inlier distance
    min_points: int = 5  # apple instances with fewer points are not counted (not verifiable as a fruit)
    min_fruit_points: int = 30  # fewer points: a "low-point" fruit (size unreliable)
    low_point_fraction: float = 0.3  # a tree with more low-point fruits than this is flagged
    canopy_voxel: float = 0.05  # m
    canopy_radius: float = 1.5  # m
    base_band: float = 0.05  # m
    border_margin: float = 0.75  # m, trunk closer than this to the scan's XY border → flagged as cut
    orphan_radius: float = 2.0  # m, orphans counted around each tree
    orphan_fraction: float = 0.2  # more orphans nearby than this × n_fruits (and ≥ 3) → flagged
    low_confidence: float = 0.5
    min_p_fruit: float = DEFAULT_MIN_P  # apple instances the fruit verifier gives a lower p_fruit are not counted
    row_gap: float = 1.5  # m, minimum gap between rows across the row direction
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
        for name, hi in (("assign_radius", 10), ("canopy_voxel", 1), ("canopy_radius", 10), ("base_band", 2),
                         ("border_margin", 20), ("orphan_radius", 20), ("row_gap", 50), ("fit_tolerance", 0.05),
                         ("calibration_radius", 10)):  # fmt: skip
            pos(name, hi)
        if not (0.005 <= o.min_diameter < o.max_diameter <= 0.5):
            raise InputError(
                f"fruit diameter prior must satisfy 0.005 ≤ min < max ≤ 0.5 m "
                f"(got --min-diameter {o.min_diameter}, --max-diameter {o.max_diameter})",
                "apples are about 0.05–0.10 m",
            )
        for name in ("low_point_fraction", "orphan_fraction", "low_confidence", "min_p_fruit"):
            v = getattr(o, name)
            if not (math.isfinite(v) and 0 <= v <= 1):
                raise InputError(f"--{name.replace('_', '-')} must be between 0 and 1 (got {v})")
        if not 1 <= o.min_points <= 10_000:
            raise InputError(f"--min-points must be between 1 and 10000 (got {o.min_points})")
        if o.min_fruit_points < 0:
            raise InputError(f"--min-fruit-points must be ≥ 0 (got {o.min_fruit_points})")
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
    from .io import iter_cloud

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
def count_trees(pts: _Points, opts: CountOptions, calibration_csv: Path | None = None):
    """(per_tree DataFrame, fruits DataFrame, summary dict) from the labeled points."""
    import pandas as pd
    from scipy.spatial import cKDTree

    from .rows import find_rows
    from .spherefit import fit_sphere

    off = pts.offset
    # ---------------------------------------------------------------- trunks → trees
    tmask = pts.semantic == TRUNK
    t_idx = np.flatnonzero(tmask)
    t_ids, t_groups = _groups(pts.instance[t_idx])
    tree_pts: dict[int, list[np.ndarray]] = {}
    next_id = int(max(pts.tree.max(initial=0), 0)) + 1
    for g in t_groups:
        gi = t_idx[g]
        tid = _mode_nonzero(pts.tree[gi])
        if tid == 0:  # a trunk the segmenter gave no tree: it is a tree of its own
            tid, next_id = next_id, next_id + 1
        tree_pts.setdefault(tid, []).append(gi)
    trunk_trees = sorted(tree_pts)
    base: dict[int, np.ndarray] = {}
    trunk_n: dict[int, int] = {}
    for tid in trunk_trees:
        gi = np.concatenate(tree_pts[tid])
        z = pts.xyz[gi, 2]
        z0 = np.percentile(z, 2)
        low = gi[z <= z0 + opts.base_band]
        base[tid] = pts.xyz[low].mean(axis=0)
        trunk_n[tid] = len(gi)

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
    for k, g in enumerate(f_groups):
        gi = a_idx[g]
        p = pts.xyz[gi]
        fit = fit_sphere(
            p, opts.min_diameter, opts.max_diameter, opts.fit_tolerance, seed=opts.seed + int(f_ids[k])
        )
        centre = fit.center if np.all(np.isfinite(fit.center)) else p.mean(axis=0)
        f_center[k], f_diam[k], f_ok[k] = centre, fit.diameter, fit.ok
        f_points[k] = len(gi)
        f_conf[k] = float(pts.confidence[gi].mean())
        f_tree[k] = _mode_nonzero(pts.tree[gi])
        f_top[k] = float(p[:, 2].max())
    f_assigned = np.where(f_tree > 0, "instance", "orphan").astype(object)
    trunk_xy = np.array([base[t][:2] for t in trunk_trees]).reshape(-1, 2)
    trunk_kd = cKDTree(trunk_xy) if len(trunk_trees) else None
    lone = np.flatnonzero(f_tree == 0)
    if len(lone) and trunk_kd is not None:
        d, j = trunk_kd.query(f_center[lone, :2])
        near = d <= opts.assign_radius
        f_tree[lone[near]] = np.asarray(trunk_trees)[j[near]]
        f_assigned[lone[near]] = "nearest_trunk"

    # ---------------------------------------------------------------- trees table skeleton
    fruit_trees = sorted(set(int(t) for t in f_tree if t > 0) - set(trunk_trees))
    all_trees = sorted(set(trunk_trees) | set(fruit_trees))
    for tid in fruit_trees:  # a tree seen only through its fruit: place it under them, flagged
        m = f_tree == tid
        base[tid] = np.array([*f_center[m, :2].mean(axis=0), np.nan])
        trunk_n[tid] = 0
    nt = len(all_trees)
    bxyz = np.array([base[t] for t in all_trees]).reshape(-1, 3)
    row_of, lines = find_rows(bxyz[:, :2], opts.row_gap)
    tpos = {t: i for i, t in enumerate(all_trees)}
    f_row = np.array([row_of[tpos[int(t)]] if t > 0 else 0 for t in f_tree], dtype=np.int32)

    # mass: fruit with a failed fit take their tree's (else the block's) median fitted diameter
    f_mass_d = f_diam.copy()
    block_med = float(np.median(f_diam[f_ok])) if f_ok.any() else (opts.min_diameter + opts.max_diameter) / 2
    for t in np.unique(f_tree):
        m = f_tree == t
        okm = m & f_ok
        med = float(np.median(f_diam[okm])) if okm.any() and t > 0 else block_med
        f_mass_d[m & ~f_ok] = med
    f_mass = fruit_mass_g(f_mass_d, opts.density)
    f_low = f_points < opts.min_fruit_points

    # ---------------------------------------------------------------- canopy per tree
    cv = pts.canopy_vox
    can_n = np.zeros(nt, np.int64)
    can_hull = np.zeros(nt)
    can_top = np.full(nt, -np.inf)
    if len(cv) and nt:
        centres = (cv + 0.5) * opts.canopy_voxel
        d, j = cKDTree(bxyz[:, :2]).query(centres[:, :2])
        m = d <= opts.canopy_radius
        centres, j = centres[m], j[m]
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
        n_f = int(m.sum())
        top = max(can_top[i], float(f_top[m].max()) if n_f else -np.inf)
        height = float(top - b[2]) if np.isfinite(top) else float("nan")
        dist_border = float(min(b[0] - pts.lo[0], pts.hi[0] - b[0], b[1] - pts.lo[1], pts.hi[1] - b[1]))
        orphans_near = (
            len(orphan_kd.query_ball_point(b[:2], opts.orphan_radius)) if orphan_kd is not None else 0
        )
        conf = conf_sum[t] / conf_cnt[t] if conf_cnt[t] else float("nan")
        low_frac = float(f_low[m].mean()) if n_f else 0.0
        flags = {
            "flag_border": dist_border < opts.border_margin,
            "flag_low_points": n_f > 0 and low_frac > opts.low_point_fraction,
            "flag_orphans_nearby": orphans_near >= max(3, opts.orphan_fraction * n_f),
            "flag_low_confidence": bool(np.isfinite(conf) and conf < opts.low_confidence),
            "flag_no_trunk": trunk_n[t] == 0,
        }
        rows.append({
            "tree_id": int(t), "row": int(row_of[i]),
            "x": float(b[0] + off[0]), "y": float(b[1] + off[1]), "z": float(b[2] + off[2]),
            "n_fruits": n_f, "n_fruits_nearest_trunk": int((m & (f_assigned == "nearest_trunk")).sum()),
            "n_fruits_sized": int(okm.sum()),
            "diameter_mean_mm": float(dmm.mean()) if len(dmm) else float("nan"),
            "diameter_p10_mm": float(np.percentile(dmm, 10)) if len(dmm) else float("nan"),
            "diameter_p50_mm": float(np.percentile(dmm, 50)) if len(dmm) else float("nan"),
            "diameter_p90_mm": float(np.percentile(dmm, 90)) if len(dmm) else float("nan"),
            "fruit_mass_mean_g": float(f_mass[m].mean()) if n_f else float("nan"),
            "yield_kg": float(f_mass[m].sum() / 1000.0),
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
        from .calibration import fit_calibration, match_hand_counts, read_hand_counts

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
        per_tree["yield_kg_calibrated"], per_tree["yield_kg_calibrated_low"] = y * cal.factor, y * cal.low
        per_tree["yield_kg_calibrated_high"] = y * cal.high
    per_tree = per_tree[PER_TREE_COLUMNS]

    fruits = pd.DataFrame({
        "fruit_id": f_ids.astype(np.int64), "tree_id": f_tree.astype(np.int64), "row": f_row,
        "assigned": pd.Series(f_assigned, dtype=object).astype(str),
        "x": f_center[:, 0] + off[0], "y": f_center[:, 1] + off[1], "z": f_center[:, 2] + off[2],
        "diameter_mm": f_diam * 1000.0, "diameter_fit_ok": f_ok, "mass_g": f_mass,
        "points": f_points, "low_points": f_low, "confidence": f_conf,
    }, columns=FRUIT_COLUMNS)  # fmt: skip

    summary = _summary(per_tree, fruits, pts, opts, cal, lines, off)
    summary["instances_below_min_points"] = n_tiny
    return per_tree, fruits, summary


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
    "tree_id", "row", "x", "y", "z", "n_fruits", "n_fruits_nearest_trunk", "n_fruits_sized",
    "diameter_mean_mm", "diameter_p10_mm", "diameter_p50_mm", "diameter_p90_mm", "fruit_mass_mean_g", "yield_kg",
    "canopy_height_m", "canopy_volume_m3", "canopy_voxel_volume_m3", "trunk_points", "fruit_points",
    "low_point_fruits", "orphans_nearby", "border_distance_m", "confidence",
    "flag_border", "flag_low_points", "flag_orphans_nearby", "flag_low_confidence", "flag_no_trunk", "flags",
    "hand_count", "n_fruits_calibrated", "n_fruits_calibrated_low", "n_fruits_calibrated_high",
    "yield_kg_calibrated", "yield_kg_calibrated_low", "yield_kg_calibrated_high",
]  # fmt: skip
CALIBRATED_COLUMNS = PER_TREE_COLUMNS[-6:]
FRUIT_COLUMNS = ["fruit_id", "tree_id", "row", "assigned", "x", "y", "z", "diameter_mm", "diameter_fit_ok",
                 "mass_g", "points", "low_points", "confidence"]  # fmt: skip


def _num(v: float) -> float | None:
    return None if v is None or not math.isfinite(v) else round(float(v), 6)


def _summary(per_tree, fruits, pts: _Points, opts: CountOptions, cal, lines, off: np.ndarray) -> dict:
    by_row = []
    for r, g in per_tree.groupby("row", sort=True):
        line = next((ln for ln in lines if ln.row == r), None)
        by_row.append({
            "row": int(r), "trees": len(g), "fruits": int(g["n_fruits"].sum()), "yield_kg": _num(g["yield_kg"].sum()),
            "fruits_calibrated": _num(g["n_fruits_calibrated"].sum()) if cal else None,
            "yield_kg_calibrated": _num(g["yield_kg_calibrated"].sum()) if cal else None,
            "direction": [_num(v) for v in line.direction] if line else None,
            "point": [_num(line.point[0] + off[0]), _num(line.point[1] + off[1])] if line else None,
        })  # fmt: skip
    ok = fruits["diameter_fit_ok"].to_numpy(bool)
    d = fruits["diameter_mm"].to_numpy()[ok]
    flag_cols = [c for c in per_tree.columns if c.startswith("flag_")]
    s = {
        "trees": len(per_tree),
        "rows": len(by_row),
        "fruits": int(len(fruits)),
        "fruits_on_trees": int((fruits["tree_id"] > 0).sum()),
        "fruits_nearest_trunk": int((fruits["assigned"] == "nearest_trunk").sum()),
        "orphans": int((fruits["tree_id"] == 0).sum()),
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
def _segment_outputs(ws: Workspace) -> tuple[Path, Path]:
    """The labeled cloud and instance table of the finished segment stage (found by file name)."""
    m = ws.require("segment", " (count needs its labeled cloud)")
    found: dict[str, Path] = {}
    for rec in m["outputs"].values():
        p = ws.root / rec["path"]
        if p.name in ("labeled.ply", "instances.parquet"):
            found[p.name] = p
    for name in ("labeled.ply", "instances.parquet"):
        if name not in found or not found[name].is_file():
            raise InputError(
                f"workspace {ws.root}: segment output {name} is missing", "rerun `orchard-yield segment`"
            )
    return found["labeled.ply"], found["instances.parquet"]


def write_table(df, path: Path) -> None:
    """Atomic Parquet (or CSV, by extension) with deterministic bytes."""
    from .fsutil import atomic_path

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
    from .fsutil import atomic_write_json
    from .progress import info

    opts = options or CountOptions()
    ws = Workspace(workspace, create=False)
    labeled, instances = _segment_outputs(ws)
    calibration = calibration or opts.calibration
    cal_path = Path(calibration).absolute() if calibration else None
    if cal_path is not None:
        from .calibration import read_hand_counts

        read_hand_counts(cal_path)  # validate before any work

    def body(run: StageRun) -> dict[str, Path]:
        with run.timed("read"):
            pts = _read_labeled(labeled, opts)
        with run.timed("verify"):  # p_fruit per apple instance; those below min_p_fruit leave pts
            from .fruit_verify import verify_labeled

            verified = verify_labeled(labeled, pts, opts.min_p_fruit, opts.chunk_points)
        with run.timed("count"):
            per_tree, fruits, summary = count_trees(pts, opts, cal_path)
            verified.annotate(per_tree, fruits, summary)
        d = run.dir
        outs: dict[str, Path] = {}
        with run.timed("write"):
            if opts.per_tree:
                write_table(per_tree, d / "per_tree.parquet")
                write_table(per_tree, d / "per_tree.csv")
                outs.update(per_tree=d / "per_tree.parquet", per_tree_csv=d / "per_tree.csv")
            else:
                for stale in ("per_tree.parquet", "per_tree.csv"):
                    (d / stale).unlink(missing_ok=True)
            write_table(fruits, d / "fruits.parquet")
            write_table(fruits, d / "fruits.csv")
            atomic_write_json(d / "summary.json", summary)
        outs.update(fruits=d / "fruits.parquet", fruits_csv=d / "fruits.csv", summary=d / "summary.json")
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

    inputs: dict[str, Any] = {"labeled": labeled, "instances": instances}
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
