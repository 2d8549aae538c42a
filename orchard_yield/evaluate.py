"""Evaluate a model on a HOPS-layout split: per-sensor mIoU, PQ, PQ_T, mPQ and the paper's "Average".

Every tile of ``<root>/<split>/<SENSOR>/*.ply`` is predicted (labels stripped first), its counts are
accumulated per sensor (:class:`~orchard_yield.metrics.PanopticEvaluator`) and the scores are printed
in the layout of the paper's Table III and written as JSON and CSV."""

from __future__ import annotations

import csv
import io
import os
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .cloud import PointCloud
from .errors import InputError, ProcessingError
from .fsutil import atomic_write_json, atomic_write_text
from .hops import SENSORS, list_tiles, read_tile
from .labels import CLASS_NAMES
from .metrics import EVAL_CLASSES, PanopticEvaluator, SplitMetrics, sensor_average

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


def model_predictor(model_path: str | os.PathLike | None = None, device: str = "auto") -> tuple[Predictor, str]:
    """A predictor from saved weights (default: the model shipped with the package) and its name."""
    if model_path is not None and not Path(model_path).is_file():
        raise InputError(f"model file {model_path} does not exist", "pass --model PATH to a trained .pt file")
    import torch

    from .nn.inference import default_model_path, load_model, predict_tile

    path = Path(model_path) if model_path is not None else Path(default_model_path())
    if not path.is_file():
        raise InputError(f"the shipped model {path} is missing", "pass --model PATH to a trained .pt file")
    if device == "auto":
        device = "cuda" if torch.cuda.is_available() else "cpu"
    model, cfg, _ = load_model(path, device=device)

    def predict(cloud: PointCloud):
        return predict_tile(model, cfg, cloud.xyz, cloud.colors, device=device)

    return predict, str(path)


def evaluate_split(
    data_root: str | os.PathLike,
    split: str = "test",
    sensors: list[str] | None = None,
    predictor: Predictor | None = None,
    model_path: str | os.PathLike | None = None,
    model_name: str | None = None,
    max_tiles: int | None = None,
    device: str = "auto",
) -> EvaluationReport:
    """Predict and score every tile of a split; counts accumulate per sensor over all its tiles."""
    from .progress import bar

    tiles = list_tiles(data_root, split, sensors)
    if max_tiles is not None:
        per: dict[str, int] = {}
        kept = []
        for s, p in tiles:
            if per.get(s, 0) < max_tiles:
                kept.append((s, p))
                per[s] = per.get(s, 0) + 1
        tiles = kept
    if predictor is None:
        predictor, name = model_predictor(model_path, device)
        model_name = model_name or name
    evaluators: dict[str, PanopticEvaluator] = {}
    records = []
    t0 = time.perf_counter()
    with bar(f"evaluate {split}", len(tiles)) as b:
        for sensor, path in tiles:
            gt = read_tile(path)
            unlabelled = PointCloud(gt.xyz, gt.offset, gt.rgb, {})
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
) -> EvaluationReport:
    """The ``evaluate`` command: score, print the tables (stdout) and write JSON/CSV when asked."""
    from rich.console import Console

    from .progress import info

    report = evaluate_split(data_root, split, sensors, model_path=model_path, max_tiles=max_tiles, device=device)
    con = Console()
    con.print(results_table(report))
    con.print(class_table(report))
    if out_dir is not None:
        paths = write_report(report, out_dir)
        info(f"wrote {', '.join(str(p) for p in paths)}")
    return report
