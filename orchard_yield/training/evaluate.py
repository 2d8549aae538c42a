"""Evaluate a model on a HOPS-layout split: per-sensor mIoU, PQ, PQ_T, mPQ and the paper's "Average".

Every tile of ``<root>/<split>/<SENSOR>/*.ply`` is predicted (labels stripped first), its counts are
accumulated per sensor (:class:`~orchard_yield.training.metrics.PanopticEvaluator`) and the scores are printed
in the layout of the paper's Table III and written as JSON and CSV.

``--through-stages`` (:func:`evaluate_through_stages`) instead runs every cloud through tile -> segment ->
count --per-tree as users do and scores the counts per tree and per fruit
(:func:`orchard_yield.training.metrics.score_trees`, :func:`orchard_yield.training.metrics.score_fruits`), written as
``evaluation_stages.json|csv|md``."""

from __future__ import annotations

import csv
import io
import json
import os
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from orchard_yield.cloud import PointCloud
from orchard_yield.errors import InputError, ProcessingError
from orchard_yield.io.hops import SENSORS, list_tiles, read_tile
from orchard_yield.labels import CLASS_NAMES
from orchard_yield.runtime.files import atomic_write_json, atomic_write_text
from orchard_yield.training.metrics import EVAL_CLASSES, PanopticEvaluator, SplitMetrics, sensor_average

# A predictor maps an unlabelled tile to per-point (semantic 0..5, instance id, tree id).
Predictor = Callable[[PointCloud], tuple[np.ndarray, np.ndarray, np.ndarray]]


@dataclass
class EvaluationReport:
    split: str
    model: str
    per_sensor: dict[str, SplitMetrics]
    average: dict[str, float]
    overall: SplitMetrics
    seconds: float
    tiles: list[dict] = field(default_factory=list)

    def to_dict(self) -> dict:
        return {
            "split": self.split,
            "model": self.model,
            "per_sensor": {s: m.to_dict() for s, m in self.per_sensor.items()},
            "average": self.average,
            "all_tiles": self.overall.to_dict(),
            "seconds": self.seconds,
            "tiles": self.tiles,
        }


def sensor_order(sensors) -> list[str]:
    """The paper's column order (TLS, UAV, UGV, SFM), then any other sensor alphabetically."""
    known = [s for s in SENSORS if s in sensors]
    return known + sorted(s for s in sensors if s not in SENSORS)


def _as_prediction(out, n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Accept a (semantic, instance, tree) tuple, a mapping or an object with those names."""
    if isinstance(out, tuple | list) and len(out) == 3:
        sem, inst, tree = out
    elif isinstance(out, PointCloud):
        sem, inst, tree = (out.fields.get(k) for k in ("semantic", "instance", "tree"))
    elif isinstance(out, dict):
        sem, inst, tree = (out.get(k) for k in ("semantic", "instance", "tree"))
    else:
        sem, inst, tree = (getattr(out, k, None) for k in ("semantic", "instance", "tree"))
    if sem is None or inst is None or tree is None:
        raise ProcessingError("the predictor returned no semantic/instance/tree labels")
    arrs = tuple(np.asarray(a) for a in (sem, inst, tree))
    if any(a.shape != (n,) for a in arrs):
        raise ProcessingError(f"the predictor returned labels of shapes {[a.shape for a in arrs]} for {n} points")
    return arrs


def model_predictor(model_path: str | os.PathLike | None = None, device: str = "auto",
                    views: int = 1) -> tuple[Predictor, str]:  # fmt: skip
    """A predictor from saved weights (default: the model shipped with the package) and its name;
    ``views`` as segment's (test-time augmentation: class probabilities and offsets averaged over turned
    copies of each tile)."""
    from orchard_yield.nn import resolve
    from orchard_yield.nn.inference import load_model, predict_tile

    path = resolve.model_path(model_path)
    device = resolve.device(device)
    model, cfg, _ = load_model(path, device=device)

    def predict(cloud: PointCloud):
        return predict_tile(model, cfg, cloud.xyz, cloud.colors, device=device,
                            intensity=cloud.fields.get("intensity"), views=views)

    return predict, str(path) + (f" ({views} views)" if views > 1 else "")


def _first_per_sensor(tiles: list[tuple[str, Path]], max_tiles: int | None) -> list[tuple[str, Path]]:
    """At most ``max_tiles`` tiles of each sensor (all when None), in order."""
    if max_tiles is None:
        return tiles
    per: dict[str, int] = {}
    kept = []
    for s, p in tiles:
        if per.get(s, 0) < max_tiles:
            kept.append((s, p))
            per[s] = per.get(s, 0) + 1
    return kept


def evaluate_split(
    data_root: str | os.PathLike,
    split: str = "test",
    sensors: list[str] | None = None,
    predictor: Predictor | None = None,
    model_path: str | os.PathLike | None = None,
    model_name: str | None = None,
    max_tiles: int | None = None,
    device: str = "auto",
    views: int = 1,
) -> EvaluationReport:
    """Predict and score every tile of a split; counts accumulate per sensor over all its tiles."""
    from orchard_yield.runtime.progress import bar

    tiles = _first_per_sensor(list_tiles(data_root, split, sensors), max_tiles)
    if predictor is None:
        predictor, name = model_predictor(model_path, device, views)
        model_name = model_name or name
    evaluators: dict[str, PanopticEvaluator] = {}
    records = []
    t0 = time.perf_counter()
    with bar(f"evaluate {split}", len(tiles)) as b:
        for sensor, path in tiles:
            gt = read_tile(path)
            # no labels; the intensity stays (colourless models read it)
            unlabelled = PointCloud(gt.xyz, gt.offset, gt.rgb,
                                    {k: v for k, v in gt.fields.items() if k == "intensity"})
            t1 = time.perf_counter()
            sem, inst, tree = _as_prediction(predictor(unlabelled), len(gt))
            dt = time.perf_counter() - t1
            f = gt.fields
            ev = PanopticEvaluator()
            ev.add(f["semantic"], f["instance"], f["tree"], sem, inst, tree)
            evaluators.setdefault(sensor, PanopticEvaluator()).merge(ev)
            r = ev.result()
            records.append({"sensor": sensor, "tile": path.name, "points": len(gt), "seconds": round(dt, 3),
                            "miou": r.miou, "pq": r.pq, "pq_tree": r.pq_tree})
            b.advance()
            b.update(status=f"{sensor} {path.name}")
    per_sensor = {s: evaluators[s].result() for s in sensor_order(evaluators)}
    pooled = PanopticEvaluator()
    for ev in evaluators.values():
        pooled.merge(ev)
    return EvaluationReport(
        split=split,
        model=model_name or "predictor",
        per_sensor=per_sensor,
        average=sensor_average(per_sensor),
        overall=pooled.result(),
        seconds=time.perf_counter() - t0,
        tiles=records,
    )


def _pct(x: float) -> str:
    return f"{100 * x:.1f}"


def results_table(report: EvaluationReport):
    """The paper's Table III layout: per sensor mIoU, PQ, PQ_T; then Average mIoU and mPQ (percent)."""
    from rich.table import Table

    t = Table(title=f"{report.split} split (Table III layout, percent)", title_justify="left")
    t.add_column("\nApproach")
    row = [Path(report.model).name]
    for s, m in report.per_sensor.items():
        for j, (k, v) in enumerate((("mIoU", m.miou), ("PQ", m.pq), ("PQ_T", m.pq_tree))):
            t.add_column(f"{s if j == 0 else ''}\n{k}", justify="right")
            row.append(_pct(v))
    for j, k in enumerate(("miou", "mpq")):
        t.add_column(f"{'Average' if j == 0 else ''}\n{'mIoU' if k == 'miou' else 'mPQ'}", justify="right",
                     style="bold")
        row.append(_pct(report.average[k]))
    t.add_row(*row)
    return t


def class_table(report: EvaluationReport):
    """Per-class IoU and PQ per sensor, with mPQ and tile counts."""
    from rich.table import Table

    t = Table(title="per class (IoU / PQ)", title_justify="left")
    t.add_column("sensor")
    t.add_column("tiles", justify="right")
    for c in EVAL_CLASSES:
        t.add_column(CLASS_NAMES[c], justify="right")
    t.add_column("mPQ", justify="right")
    for s, m in report.per_sensor.items():
        cells = [f"{_pct(m.iou[CLASS_NAMES[c]])} / {_pct(m.pq_class[CLASS_NAMES[c]])}" for c in EVAL_CLASSES]
        t.add_row(s, str(m.n_tiles), *cells, _pct(m.mpq))
    return t


CSV_COLUMNS = (
    ["sensor", "tiles", "points", "miou", "pq", "pq_tree", "mpq", "pq_tree_released_code"]
    + [f"iou_{CLASS_NAMES[c]}" for c in EVAL_CLASSES]
    + [f"pq_{CLASS_NAMES[c]}" for c in EVAL_CLASSES]
)


def report_csv(report: EvaluationReport) -> str:
    """One row per sensor (fractions), then ``Average`` (mIoU and mPQ only) and ``all`` (pooled tiles)."""
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(CSV_COLUMNS)

    def row(name: str, m: SplitMetrics) -> list:
        return (
            [name, m.n_tiles, m.n_points]
            + [f"{v:.6f}" for v in (m.miou, m.pq, m.pq_tree, m.mpq, m.pq_tree_released_code)]
            + [f"{m.iou[CLASS_NAMES[c]]:.6f}" for c in EVAL_CLASSES]
            + [f"{m.pq_class[CLASS_NAMES[c]]:.6f}" for c in EVAL_CLASSES]
        )

    for s, m in report.per_sensor.items():
        w.writerow(row(s, m))
    avg = ["Average", "", "", f"{report.average['miou']:.6f}", "", "", f"{report.average['mpq']:.6f}"]
    w.writerow(avg + [""] * (len(CSV_COLUMNS) - len(avg)))
    w.writerow(row("all", report.overall))
    return buf.getvalue()


def write_report(report: EvaluationReport, out_dir: str | os.PathLike) -> list[Path]:
    """Write ``evaluation.json`` and ``evaluation.csv`` atomically into ``out_dir``."""
    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        raise InputError(f"--out {out} is a file, not a folder")
    js, cs = out / "evaluation.json", out / "evaluation.csv"
    atomic_write_json(js, report.to_dict())
    atomic_write_text(cs, report_csv(report))
    return [js, cs]


def run_evaluate(
    data_root: str | os.PathLike,
    split: str = "test",
    sensors: list[str] | None = None,
    model_path: str | os.PathLike | None = None,
    out_dir: str | os.PathLike | None = None,
    max_tiles: int | None = None,
    device: str = "auto",
    views: int = 1,
) -> EvaluationReport:
    """The ``evaluate`` command: score, print the tables (stdout) and write JSON/CSV when asked."""
    from rich.console import Console

    from orchard_yield.runtime.progress import info

    report = evaluate_split(data_root, split, sensors, model_path=model_path, max_tiles=max_tiles, device=device,
                            views=views)
    con = Console()
    con.print(results_table(report))
    con.print(class_table(report))
    if out_dir is not None:
        paths = write_report(report, out_dir)
        info(f"wrote {', '.join(str(p) for p in paths)}")
    return report


# ============================================================================ through the stages
# ``evaluate --through-stages``: every test cloud goes through tile -> segment -> count --per-tree as a
# user runs them (library calls with the CLI's defaults, one workspace per cloud under --work), and the
# count stage's outputs are scored per tree and per fruit against the cloud's ground truth.

STAGED_FILES = ("evaluation_stages.json", "evaluation_stages.csv", "evaluation_stages.md")


@dataclass
class CloudTruth:
    """Ground truth of one labelled cloud in input order (absolute coordinates)."""

    xyz: np.ndarray
    semantic: np.ndarray
    fruit: np.ndarray  # true apple instance id on apple points, else 0
    instance: np.ndarray
    tree: np.ndarray
    trees_xy: np.ndarray  # (T, 2) true trunk bases
    trees_observable: np.ndarray  # (T,) true apple instances with >= VISIBLE points per tree
    fruit_ids: np.ndarray  # np.unique of the positive fruit ids
    fruit_centres: np.ndarray  # (F, 3)
    fruit_radii: np.ndarray  # (F,)


def _observable_min() -> int:
    from orchard_yield.stages.count import CountOptions

    return CountOptions().min_points  # the count stage's "not counted below" is also "not observable"


def cloud_truth(path: str | os.PathLike) -> CloudTruth:
    """Read a HOPS tile's labels and its trees: ``<name>.trees.csv`` beside it (as ``synth`` writes)
    when present, else derived from the labels (trunk base = mean of a trunk's lowest 5 cm)."""
    import pandas as pd

    from orchard_yield.geometry.spherefit import fit_sphere
    from orchard_yield.labels import APPLE, TRUNK

    path = Path(path)
    gt = read_tile(path)
    xyz = gt.xyz + gt.offset
    f = gt.fields
    sem = np.asarray(f["semantic"], np.int64)
    fruit = np.where(sem == APPLE, f["instance"], 0).astype(np.int64)
    tree = np.asarray(f["tree"], np.int64)
    vis = _observable_min()
    ids, inv = np.unique(fruit[fruit > 0], return_inverse=True)
    sel = np.flatnonzero(fruit > 0)
    groups = np.split(sel[np.argsort(inv, kind="stable")], np.cumsum(np.bincount(inv, minlength=len(ids)))[:-1])
    groups = groups if len(ids) else []  # np.split of nothing gives one empty group: a fruitless scene has none
    fruit_tree = np.array([int(np.bincount(tree[g][tree[g] > 0]).argmax()) if np.any(tree[g] > 0) else 0
                           for g in groups], dtype=np.int64)  # fmt: skip
    sizes = np.array([len(g) for g in groups], dtype=np.int64)
    csv_path = path.with_name(path.stem + ".trees.csv")
    diam_of_tree: dict[int, float] = {}
    if csv_path.is_file():
        df = pd.read_csv(csv_path)
        trees_xy = df[["trunk_base_x", "trunk_base_y"]].to_numpy(np.float64)
        observable = df["apples_visible"].to_numpy(np.int64)
        diam_of_tree = {int(t): float(d) for t, d in zip(df["tree_id"], df["mean_apple_diameter_m"]) if d > 0}
    else:
        t_ids = np.unique(tree[(sem == TRUNK) & (tree > 0)])
        xy, obs = [], []
        for t in t_ids:
            z = xyz[(sem == TRUNK) & (tree == t)]
            xy.append(z[z[:, 2] <= z[:, 2].min() + 0.05, :2].mean(axis=0))
            obs.append(int(np.sum((fruit_tree == t) & (sizes >= vis))))
        trees_xy, observable = np.array(xy).reshape(-1, 2), np.array(obs, np.int64)
    centres = np.zeros((len(ids), 3))
    radii = np.zeros(len(ids))
    for k, g in enumerate(groups):
        d = diam_of_tree.get(int(fruit_tree[k]))
        # the tree's true mean diameter (synth truth) pins the fit; else the count stage's 5-10 cm prior
        fit = fit_sphere(xyz[g], 0.95 * d, 1.05 * d, seed=int(ids[k])) if d else fit_sphere(xyz[g], seed=int(ids[k]))
        centres[k] = fit.center if np.all(np.isfinite(fit.center)) else xyz[g].mean(axis=0)
        radii[k] = d / 2 if d else (fit.radius if np.isfinite(fit.radius) else 0.035)
    return CloudTruth(xyz, sem, fruit, np.asarray(f["instance"], np.int64), tree, trees_xy, observable, ids,
                      centres, radii)  # fmt: skip


def score_workspace(truth: CloudTruth, workspace: str | os.PathLike) -> dict[str, Any]:
    """Score one workspace's segment and count outputs against a cloud's truth:
    {"trees": TreeCounts, "fruits": FruitCounts, "panoptic": PanopticEvaluator}."""
    import pandas as pd

    from orchard_yield.io import read_cloud
    from orchard_yield.labels import APPLE
    from orchard_yield.runtime.workspace import Workspace
    from orchard_yield.training.metrics import score_fruits, score_trees

    ws = Workspace(workspace, create=False)
    lab = read_cloud(ws.output("segment", "labeled_ply"))
    if len(lab) != len(truth.semantic):
        raise ProcessingError(f"{ws.root}: the labeled cloud has {len(lab)} points, the truth {len(truth.semantic)}")
    sem = np.asarray(lab.fields["semantic"], np.int64)
    inst = np.asarray(lab.fields["instance"], np.int64)
    tree = np.asarray(lab.fields["tree"], np.int64)
    fruits = pd.read_parquet(ws.output("count", "fruits"))
    per_tree = pd.read_parquet(ws.output("count", "per_tree"))
    fid = fruits["fruit_id"].to_numpy(np.int64)
    pf = np.where((sem == APPLE) & np.isin(inst, fid), inst, 0)
    order = np.argsort(fid)  # score_fruits wants centres in np.unique order of the ids
    pred_centres = fruits[["x", "y", "z"]].to_numpy(np.float64)[order]
    fc = score_fruits(truth.fruit, truth.semantic, pf, sem, truth.fruit_centres, truth.fruit_radii, pred_centres,
                      min_points=_observable_min(), candidate_fruit=np.where(sem == APPLE, inst, 0))  # fmt: skip
    n_orphans = int((fruits["tree_id"] <= 0).sum())
    pxy = np.vstack([per_tree[["x", "y"]].to_numpy(np.float64), [[np.nan, np.nan]]])
    pcount = np.r_[per_tree["n_fruits"].to_numpy(np.float64), n_orphans]
    expected = None
    if "n_fruits_expected" in per_tree:  # the fruit verifier's sum of p; the rest of the block's in the orphans
        summary = json.loads(ws.output("count", "summary").read_text())
        rest = float(summary.get("fruits_expected", np.nan)) - float(per_tree["n_fruits_expected"].sum())
        expected = np.r_[per_tree["n_fruits_expected"].to_numpy(np.float64), rest]
    tc = score_trees(pxy, pcount, truth.trees_xy, truth.trees_observable, pred_expected=expected)
    pan = PanopticEvaluator()
    pan.add(truth.semantic, truth.instance, truth.tree, sem, inst, tree)
    return {"trees": tc, "fruits": fc, "panoptic": pan}


@dataclass
class StagedReport:
    split: str
    model: str
    per_sensor: dict[str, dict[str, Any]]
    overall: dict[str, Any]
    clouds: list[dict]
    options: dict
    seconds: float

    def to_dict(self) -> dict:
        return {"split": self.split, "model": self.model, "mode": "through-stages", "options": self.options,
                "per_sensor": self.per_sensor, "all": self.overall, "seconds": self.seconds,
                "clouds": self.clouds}  # fmt: skip


def _summarise(trees, fruits, pan: PanopticEvaluator, n: int) -> dict[str, Any]:
    m = pan.result()
    return {"clouds": n, "trees": trees.result(), "fruits": fruits.result(),
            "miou": m.miou, "pq": m.pq, "pq_tree": m.pq_tree, "pq_apple": m.pq_class["apple"]}  # fmt: skip


def run_stages_on(cloud: str | os.PathLike, workspace: str | os.PathLike, model_path=None, device: str = "auto",
                  predictor=None, count: bool = True, fruit_verifier=None, views: int = 1) -> None:  # fmt: skip
    """tile -> segment -> count --per-tree on one cloud, each stage with the CLI's defaults (resumable:
    a finished stage with unchanged inputs is skipped); ``count=False`` stops after segment;
    ``fruit_verifier`` another verifier file for count; ``views`` segment's."""
    from orchard_yield.stages.count import CountOptions, run_count
    from orchard_yield.stages.segment import SegmentOptions, run_segment
    from orchard_yield.stages.tile import TileOptions, run_tile

    run_tile(cloud, workspace, TileOptions())
    opts = SegmentOptions(model=str(model_path) if model_path else None, device=device, views=views)
    run_segment(workspace, opts, predictor=predictor)
    if count:
        run_count(workspace, CountOptions(per_tree=True, fruit_verifier=str(fruit_verifier) if fruit_verifier else None))


def _segment_models(workspace: Path) -> list[str]:
    """The names of the model files the workspace's finished segment stage used (from its manifest)."""
    from orchard_yield.runtime.workspace import Workspace

    m = Workspace(workspace, create=False).manifest("segment") or {}
    return [Path(f["path"]).name for f in m.get("inputs", {}).get("model", [])]


def evaluate_through_stages(
    data_root: str | os.PathLike,
    work_dir: str | os.PathLike,
    split: str = "test",
    sensors: list[str] | None = None,
    model_path: str | os.PathLike | None = None,
    max_tiles: int | None = None,
    device: str = "auto",
    predictor=None,
    fruit_verifier: str | os.PathLike | None = None,
    views: int = 1,
) -> StagedReport:
    """Run every cloud of a split through the stages into ``work_dir/<SENSOR>/<name>/`` and score it
    (``fruit_verifier``: another verifier file for the count stage; ``views``: segment's)."""
    from orchard_yield.nn.resolve import default_model_path
    from orchard_yield.runtime.progress import bar
    from orchard_yield.training.metrics import FruitCounts, TreeCounts

    tiles = _first_per_sensor(list_tiles(data_root, split, sensors), max_tiles)
    if model_path is not None:
        from orchard_yield.nn.resolve import model_path as checked_model

        checked_model(model_path)
    work = Path(work_dir)
    if work.exists() and not work.is_dir():
        raise InputError(f"--work {work} is a file, not a folder")
    acc: dict[str, tuple] = {}
    clouds = []
    used: set[str] = set()  # the model files segment used (a cloud without colour gets the colourless model)
    t0 = time.perf_counter()
    with bar(f"evaluate {split} through the stages", len(tiles)) as b:
        for sensor, path in tiles:
            ws = work / sensor / path.stem
            t1 = time.perf_counter()
            run_stages_on(path, ws, model_path, device, predictor, fruit_verifier=fruit_verifier, views=views)
            dt = time.perf_counter() - t1
            used.update(_segment_models(ws))
            s = score_workspace(cloud_truth(path), ws)
            a = acc.setdefault(sensor, (TreeCounts(), FruitCounts(), PanopticEvaluator(), []))
            a[0].add(s["trees"])
            a[1].add(s["fruits"])
            a[2].merge(s["panoptic"])
            a[3].append(path.name)
            rec = {"sensor": sensor, "cloud": path.name, "workspace": str(ws), "seconds": round(dt, 2),
                   **{f"tree_{k}" if not k.startswith("tree") else k: v for k, v in s["trees"].result().items()},
                   **{f"fruit_{k}": v for k, v in s["fruits"].result().items() if not isinstance(v, dict)}}  # fmt: skip
            clouds.append(rec)
            b.advance()
            b.update(status=f"{sensor} {path.name}")
    per_sensor = {s: _summarise(*acc[s][:3], len(acc[s][3])) for s in sensor_order(acc)}
    tt, ff, pp = TreeCounts(), FruitCounts(), PanopticEvaluator()
    for a in acc.values():
        tt.add(a[0])
        ff.add(a[1])
        pp.merge(a[2])
    name = str(model_path) if model_path else (getattr(predictor, "key", None) or str(default_model_path()))
    if used and used != {Path(name).name}:
        name = " + ".join(sorted(used))
    name += f" ({views} views)" if views > 1 and predictor is None else ""
    from orchard_yield.stages.tile import TileOptions

    return StagedReport(split=split, model=name, per_sensor=per_sensor,
                        overall=_summarise(tt, ff, pp, len(tiles)), clouds=clouds,
                        options={"tile": TileOptions().model_dump(), "segment": {"views": views},
                                 "observable_min_points": _observable_min()},
                        seconds=round(time.perf_counter() - t0, 2))  # fmt: skip


STAGED_COLUMNS = [
    "sensor", "clouds", "trees_true", "trees_predicted", "tree_precision", "tree_recall", "per_tree_mae",
    "per_tree_mape", "fruits_observable", "fruits_predicted", "block_total_error", "per_tree_mape_expected",
    "fruits_expected", "block_total_error_expected", "fruit_precision",
    "fruit_recall", "fruit_f1", "fruit_precision_centre", "fruit_recall_centre", "fruit_f1_centre", "false",
    "missed", "false_merged", "false_split", "false_canopy", "false_other", "missed_merged", "missed_split",
    "missed_not_apple", "missed_not_counted", "missed_other", "missed_few_points", "miou", "pq", "pq_tree", "pq_apple",
]  # fmt: skip


def _staged_row(name: str, s: dict[str, Any]) -> dict[str, Any]:
    t, f = s["trees"], s["fruits"]
    fb, mb = f["false_by_cause"], f["missed_by_cause"]
    return {
        "sensor": name, "clouds": s["clouds"], **{k: t[k] for k in ("trees_true", "trees_predicted", "tree_precision",
        "tree_recall", "per_tree_mae", "per_tree_mape", "fruits_observable", "fruits_predicted", "block_total_error",
        "per_tree_mape_expected", "fruits_expected", "block_total_error_expected")},
        "fruit_precision": f["precision"], "fruit_recall": f["recall"], "fruit_f1": f["f1"],
        "fruit_precision_centre": f["precision_centre"], "fruit_recall_centre": f["recall_centre"],
        "fruit_f1_centre": f["f1_centre"], "false": f["false"], "missed": f["missed"],
        "false_merged": fb.get("merged", 0), "false_split": fb.get("split", 0), "false_canopy": fb.get("canopy", 0),
        "false_other": f["false"] - sum(fb.get(k, 0) for k in ("merged", "split", "canopy")),
        "missed_merged": mb.get("merged", 0), "missed_split": mb.get("split", 0),
        "missed_not_apple": mb.get("not_apple", 0), "missed_not_counted": mb.get("not_counted", 0),
        "missed_other": f["missed"] - sum(mb.get(k, 0) for k in ("merged", "split", "not_apple", "not_counted")),
        "missed_few_points": f["missed_few_points"], "miou": s["miou"], "pq": s["pq"], "pq_tree": s["pq_tree"],
        "pq_apple": s["pq_apple"],
    }  # fmt: skip


def staged_csv(report: StagedReport) -> str:
    """One row per sensor, then ``all`` (fractions; counts as integers)."""
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(STAGED_COLUMNS)
    for name, s in [*report.per_sensor.items(), ("all", report.overall)]:
        r = _staged_row(name, s)
        w.writerow([f"{v:.6f}" if isinstance(v, float) else v for v in (r[c] for c in STAGED_COLUMNS)])
    return buf.getvalue()


def _p(x: float) -> str:
    return "–" if x is None or not np.isfinite(x) else f"{100 * x:.0f} %"


def staged_markdown(report: StagedReport) -> str:
    """Markdown tables: per tree, per fruit (IoU > 0.5 and by centre) with causes, and mIoU/PQ."""
    rows = [(n, _staged_row(n, s)) for n, s in [*report.per_sensor.items(), ("all", report.overall)]]
    out = [f"Through the stages (tile → segment → count --per-tree), split `{report.split}`, model "
           f"`{Path(report.model).name}`.", "",
           "| sensor | clouds | trees found / true | tree precision | tree recall | per-tree MAE | per-tree MAPE "
           "| fruits counted / observable | block total | expected Σp: per-tree MAPE | block total |",
           "|---|---|---|---|---|---|---|---|---|---|---|"]  # fmt: skip

    def signed(v: float) -> str:
        return "–" if v is None or not np.isfinite(v) else f"{100 * v:+.0f} %"

    for n, r in rows:
        mae = "–" if not np.isfinite(r["per_tree_mae"]) else f"{r['per_tree_mae']:.1f}"
        out.append(f"| {n} | {r['clouds']} | {r['trees_predicted']} / {r['trees_true']} | {_p(r['tree_precision'])} "
                   f"| {_p(r['tree_recall'])} | {mae} | {_p(r['per_tree_mape'])} | {r['fruits_predicted']} / "
                   f"{r['fruits_observable']} | {signed(r['block_total_error'])} | "
                   f"{_p(r['per_tree_mape_expected'])} | {signed(r['block_total_error_expected'])} |")  # fmt: skip
    out += ["", "| sensor | fruit P / R / F1 (IoU > 0.5) | P / R / F1 (centre within one radius) | false: merged / "
            "split / canopy / other | missed: merged / split / not apple / not counted / other | missed with < 20 points |",
            "|---|---|---|---|---|---|"]  # fmt: skip
    for n, r in rows:
        f1 = "–" if not np.isfinite(r["fruit_f1"]) else f"{r['fruit_f1']:.2f}"
        f1c = "–" if not np.isfinite(r["fruit_f1_centre"]) else f"{r['fruit_f1_centre']:.2f}"
        out.append(f"| {n} | {_p(r['fruit_precision'])} / {_p(r['fruit_recall'])} / {f1} | "
                   f"{_p(r['fruit_precision_centre'])} / {_p(r['fruit_recall_centre'])} / {f1c} | {r['false']}: "
                   f"{r['false_merged']} / {r['false_split']} / {r['false_canopy']} / {r['false_other']} | "
                   f"{r['missed']}: {r['missed_merged']} / {r['missed_split']} / {r['missed_not_apple']} / "
                   f"{r['missed_not_counted']} / {r['missed_other']} | {r['missed_few_points']} |")  # fmt: skip
    out += ["", "| sensor | mIoU | PQ | PQ_T | PQ apple |", "|---|---|---|---|---|"]
    for n, r in rows:
        out.append(f"| {n} | {100 * r['miou']:.1f} | {100 * r['pq']:.1f} | {100 * r['pq_tree']:.1f} | "
                   f"{100 * r['pq_apple']:.1f} |")  # fmt: skip
    return "\n".join(out) + "\n"


def write_staged_report(report: StagedReport, out_dir: str | os.PathLike) -> list[Path]:
    """``evaluation_stages.json``, ``.csv`` and ``.md`` written atomically into ``out_dir``."""
    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        raise InputError(f"--out {out} is a file, not a folder")
    paths = [out / n for n in STAGED_FILES]
    atomic_write_json(paths[0], report.to_dict())
    atomic_write_text(paths[1], staged_csv(report))
    atomic_write_text(paths[2], staged_markdown(report))
    return paths


def run_evaluate_stages(
    data_root: str | os.PathLike,
    split: str = "test",
    sensors: list[str] | None = None,
    model_path: str | os.PathLike | None = None,
    out_dir: str | os.PathLike | None = None,
    work_dir: str | os.PathLike | None = None,
    max_tiles: int | None = None,
    device: str = "auto",
    fruit_verifier: str | os.PathLike | None = None,
    views: int = 1,
) -> StagedReport:
    """``evaluate --through-stages``: workspaces under ``work_dir`` (default ``<out>/stages``, else a
    temporary folder removed at the end), Markdown tables on stdout, JSON/CSV/Markdown in ``out_dir``."""
    import shutil
    import tempfile

    from orchard_yield.runtime.progress import info

    if fruit_verifier is not None:
        from orchard_yield.orchard.fruit_verify import Verifier

        Verifier.load(fruit_verifier)  # a bad file is one line before any tile is run
    tmp = None
    if work_dir is None:
        if out_dir is not None:
            work_dir = Path(out_dir) / "stages"
        else:
            work_dir = tmp = tempfile.mkdtemp(prefix="orchard-yield-eval-")
    try:
        report = evaluate_through_stages(data_root, work_dir, split, sensors, model_path, max_tiles, device,
                                         fruit_verifier=fruit_verifier, views=views)
    finally:
        if tmp is not None:
            shutil.rmtree(tmp, ignore_errors=True)
    print(staged_markdown(report), end="")
    if out_dir is not None:
        paths = write_staged_report(report, out_dir)
        info(f"wrote {', '.join(str(p) for p in paths)}")
    return report
