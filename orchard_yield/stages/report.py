"""The `report` stage/command: counted workspaces → a Parquet dataset, CSV per block and one HTML report.

Inputs are workspaces with a finished `count` stage, given directly (block and date taken from
the folder name, e.g. ``blockA_2026-08-20``, else the folder name and the count's date) or by a
batch file (``pipelines/batch_blocks.yaml``, the format of ``run --batch`` too) naming blocks, rows
and dates. Outputs in ``OUT/``:

    dataset/trees/block=<b>/date=<d>/part-0.parquet    per-tree rows (hive-partitioned)
    dataset/fruits/block=<b>/date=<d>/part-0.parquet   per-fruit rows
    csv/<block>.csv                                     per-tree rows of the block, all its dates
    yield_table.csv, report.json                        totals per block and date
    report.html                                         self-contained (CSS inline, plots as PNG data URIs)

A rerun replaces exactly the partitions of its (block, date) pairs, so it is idempotent and
other dates already in the dataset stay. Same inputs → same bytes (no timestamps written)."""

from __future__ import annotations

import base64
import datetime as _dt
import html
import io
import json
import math
import re
import shutil
from dataclasses import dataclass, field
from pathlib import Path
from string import Template
from typing import Any

import numpy as np

from orchard_yield.config import ReportOptions
from orchard_yield.errors import InputError
from orchard_yield.runtime.workspace import Plan, StageRun, Workspace, run_stage

STAGE = "report"
CODE_VERSION = "3"  # 2: a note for blocks whose trees do not stand in rows (count summary layout_note);
# 3: a note for blocks counted from a cloud without colour (count summary fruit_note)
Options = ReportOptions
SOURCE = None  # what the stage takes from outside the workspace
ONLY_WITH_SOURCE = False
_DATE_IN_NAME = re.compile(r"(\d{4}-\d{2}-\d{2})")


@dataclass
class Entry:
    """One workspace in a report: a block on a date (optionally only some rows)."""

    block: str
    date: str  # ISO yyyy-mm-dd
    workspace: Path
    rows: list[int] | None = None
    data: dict[str, Any] = field(default_factory=dict)


# ============================================================================ inputs
def _unit(d: dict[str, Any], where: str):
    """Block, date and rows checked by the batch file's model (orchard_yield.config.BatchUnit)."""
    from pydantic import ValidationError

    from orchard_yield.config import BatchUnit, describe_error

    try:
        return BatchUnit.model_validate(d)
    except ValidationError as exc:
        key, what = describe_error(exc, prefix="")
        raise InputError(f"{where}: {key}: {what}") from None


def load_batch(path: str | Path) -> tuple[list[Entry], dict[str, Any]]:
    """Entries and settings (title, out) of a batch file (the one format of `run --batch` and
    `report --batch`, orchard_yield.config.BatchSpec); paths are relative to the file's folder."""
    from orchard_yield.config import load_batch as load_spec

    path = Path(path)
    spec = load_spec(path)
    base = path.parent

    def resolve(p: str) -> Path:
        q = Path(p).expanduser()
        return (q if q.is_absolute() else base / q).absolute()

    entries = [Entry(u.block, u.date, resolve(u.workspace), u.rows) for u in spec.units]
    return entries, {"title": spec.title, "out": resolve(spec.out)}


def entry_for_workspace(ws: str | Path) -> Entry:
    """Block and date of a workspace named on the command line: from its folder name, else its count."""
    from orchard_yield.stages.count import load_count

    ws = Path(ws).expanduser().absolute()
    data = load_count(ws)
    name = ws.name
    m = _DATE_IN_NAME.search(name)
    date = None
    if m:
        try:
            date = _dt.date.fromisoformat(m.group(1)).isoformat()
            name = (name[: m.start()] + name[m.end() :]).strip(" _-.") or ws.name
        except ValueError:
            date = None
    if date is None:
        date = str(data["manifest"].get("finished", "1970-01-01"))[:10]
    block = re.sub(r"[^A-Za-z0-9 ._+-]", "_", name)[:64] or "block"
    return Entry(_unit({"block": block, "date": date, "workspace": str(ws)}, str(ws)).block, date, ws, None, data)


# ============================================================================ tables
def _load(e: Entry) -> None:
    from orchard_yield.stages.count import load_count

    if not e.data:
        e.data = load_count(e.workspace)
    pt, fr = e.data["per_tree"].copy(), e.data["fruits"].copy()
    if e.rows is not None:
        missing = sorted(set(e.rows) - set(pt["row"].unique()))
        if missing:
            raise InputError(f"block {e.block} {e.date}: workspace {e.workspace} has no row(s) {missing}",
                             f"its rows are {sorted(pt['row'].unique().tolist())}")  # fmt: skip
        pt = pt[pt["row"].isin(e.rows)].reset_index(drop=True)
        fr = fr[fr["row"].isin(e.rows)].reset_index(drop=True)
    e.data["trees"], e.data["fruit_rows"] = pt, fr


def _fruit_sizes(fr) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(posterior diameter mm, its sd, fruits per row) of fruit rows; a workspace counted before the
    noise-aware sizing (count CODE_VERSION 1) has only the fitted diameters."""
    k = fr["fruit_count_k"].to_numpy(np.float64) if "fruit_count_k" in fr else np.ones(len(fr))
    if "diameter_post_mm" in fr:
        return fr["diameter_post_mm"].to_numpy(np.float64), fr["diameter_post_sd_mm"].to_numpy(np.float64), k
    return fr["diameter_mm"].to_numpy(np.float64), np.full(len(fr), 1e-3), k


def _size_classes(e: Entry) -> tuple[list[str], np.ndarray]:
    """(class labels, expected fruits on trees per class) of an entry, from each fruit's posterior size."""
    from orchard_yield.orchard.sizing import class_labels, class_probabilities
    from orchard_yield.stages.count import CountOptions

    edges = (e.data["summary"].get("sizing") or {}).get("size_classes_mm") or CountOptions().size_classes
    fr = e.data["fruit_rows"]
    fr = fr[fr["tree_id"] > 0]
    post, sd, k = _fruit_sizes(fr)
    ok = np.isfinite(post)
    prob = class_probabilities(post[ok], sd[ok], edges) if ok.any() else np.zeros((0, len(edges) + 1))
    return class_labels(edges), (prob * k[ok][:, None]).sum(axis=0)


def _totals(e: Entry) -> dict[str, Any]:
    pt, fr = e.data["trees"], e.data["fruit_rows"]
    cal = e.data["summary"].get("calibration")
    on_trees = fr[fr["tree_id"] > 0]
    post, _, k = _fruit_sizes(on_trees)
    ok = np.isfinite(post)
    s = e.data["summary"]
    whole = e.rows is None  # the summary's block intervals hold; for a subset of rows, the rows' are summed
    by_row = {int(r["row"]): r for r in s.get("by_row", [])}

    def kg_range(key: str, col: str) -> float:
        if whole and s.get(key) is not None:
            return float(s[key])
        vals = [by_row.get(int(r), {}).get(key) for r in pt["row"].unique()]
        return float(sum(vals)) if vals and all(v is not None for v in vals) else float(pt[col].sum()) if col in pt else math.nan
    t = {
        "block": e.block, "date": e.date, "rows": int(pt["row"].nunique()), "trees": len(pt),
        "fruits": int(pt["n_fruits"].sum()),
        "fruits_per_tree": float(pt["n_fruits"].mean()) if len(pt) else math.nan,
        "diameter_mean_mm": float(np.average(post[ok], weights=k[ok])) if ok.any() else math.nan,
        "fruits_sized": int(on_trees["diameter_fit_ok"].sum()),
        "yield_kg": float(pt["yield_kg"].sum()),
        "yield_kg_low": kg_range("yield_kg_low", "yield_kg_low"),
        "yield_kg_high": kg_range("yield_kg_high", "yield_kg_high"),
        "kg_per_tree": float(pt["yield_kg"].mean()) if len(pt) else math.nan,
        "orphans": int(_fruit_sizes(fr[fr["tree_id"] == 0])[2].sum()),
        "flagged_trees": int(pt[[c for c in pt.columns if c.startswith("flag_")]].any(axis=1).sum()),
        "calibrated": bool(cal),
        "calibration_factor": cal["factor"] if cal else math.nan,
        "fruits_calibrated": float(pt["n_fruits_calibrated"].sum()) if cal else math.nan,
        "fruits_calibrated_low": float(pt["n_fruits_calibrated_low"].sum()) if cal else math.nan,
        "fruits_calibrated_high": float(pt["n_fruits_calibrated_high"].sum()) if cal else math.nan,
        "yield_kg_calibrated": float(pt["yield_kg_calibrated"].sum()) if cal else math.nan,
        "yield_kg_calibrated_low": kg_range("yield_kg_calibrated_low", "yield_kg_calibrated_low") if cal else math.nan,
        "yield_kg_calibrated_high": kg_range("yield_kg_calibrated_high", "yield_kg_calibrated_high")
        if cal
        else math.nan,
    }  # fmt: skip
    return t


def _write_partition(root: Path, block: str, date: str, df) -> Path:
    """Replace one hive partition atomically (write beside it, then swap)."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    part = root / f"block={block}" / f"date={date}"
    tmp = part.with_name(f".{part.name}.tmp")
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    pq.write_table(
        pa.Table.from_pandas(df.reset_index(drop=True), preserve_index=False), tmp / "part-0.parquet"
    )
    old = part.with_name(f".{part.name}.old")
    shutil.rmtree(old, ignore_errors=True)
    if part.exists():
        part.rename(old)
    tmp.rename(part)
    shutil.rmtree(old, ignore_errors=True)
    return part / "part-0.parquet"


def read_dataset(root: str | Path, table: str = "trees"):
    """The report dataset ``root/dataset/<table>`` as one DataFrame with ``block`` and ``date`` columns."""
    import pyarrow.dataset as ds

    d = ds.dataset(Path(root) / "dataset" / table, format="parquet", partitioning="hive")
    return d.to_table().to_pandas()


# ============================================================================ plots
def _png(fig) -> str:
    import matplotlib.pyplot as plt

    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=96, metadata={"Software": None}, bbox_inches="tight")
    plt.close(fig)
    return base64.b64encode(buf.getvalue()).decode("ascii")


def _img(pid: str, b64: str, alt: str) -> str:
    return f'<img class="plot" id="plot-{pid}" alt="{html.escape(alt)}" src="data:image/png;base64,{b64}">'


def _plot_blocks(plt, entries: list[Entry], blocks: list[str], latest: dict, out: dict[str, str]) -> None:
    # totals per block (latest date)
    fig, ax = plt.subplots(figsize=(max(5, 1.3 * len(blocks) + 3), 3.4))
    kg = [latest[b].data["totals"]["yield_kg"] for b in blocks]
    lo = [max(0.0, k - latest[b].data["totals"]["yield_kg_low"]) for k, b in zip(kg, blocks)]
    hi = [max(0.0, latest[b].data["totals"]["yield_kg_high"] - k) for k, b in zip(kg, blocks)]
    ax.bar(blocks, kg, color="#c0392b", yerr=[lo, hi] if all(map(math.isfinite, lo + hi)) else None, capsize=4)
    for b, e in latest.items():
        t = e.data["totals"]
        if t["calibrated"]:
            i = blocks.index(b)
            ax.errorbar([i], [t["yield_kg_calibrated"]], yerr=[[t["yield_kg_calibrated"] - t["yield_kg_calibrated_low"]],
                        [t["yield_kg_calibrated_high"] - t["yield_kg_calibrated"]]], fmt="D", color="#1d2a1d",
                        capsize=4, label="calibrated (95 % interval)")  # fmt: skip
    ax.set_ylabel("yield (kg)")
    ax.set_title("Estimated yield per block (latest date)")
    if any(latest[b].data["totals"]["calibrated"] for b in blocks):
        h, lab = ax.get_legend_handles_labels()
        ax.legend(h[:1], lab[:1], loc="best")
    out["blocks"] = _png(fig)


def _plot_rows(plt, entries: list[Entry], blocks: list[str], latest: dict, out: dict[str, str]) -> None:
    # per-row totals (latest date per block)
    labels, vals = [], []
    for b in blocks:
        pt = latest[b].data["trees"]
        for r, g in pt.groupby("row"):
            labels.append(f"{b}\nrow {r}")
            vals.append(float(g["n_fruits"].sum()))
    fig, ax = plt.subplots(figsize=(max(5, 0.7 * len(labels) + 3), 3.4))
    ax.bar(range(len(vals)), vals, color="#2f8f3a")
    ax.set_xticks(range(len(vals)), labels, fontsize=8)
    ax.set_ylabel("fruits")
    ax.set_title("Fruits per row (latest date)")
    out["rows"] = _png(fig)


def _plot_map(plt, entries: list[Entry], blocks: list[str], latest: dict, out: dict[str, str]) -> None:
    n = len(blocks)
    # map of trees coloured by fruit count, one panel per block
    n = len(blocks)
    fig, axes = plt.subplots(1, n, figsize=(min(16, 5.5 * n), 4.6), squeeze=False)
    for ax, b in zip(axes[0], blocks):
        pt = latest[b].data["trees"]
        if len(pt):
            ox, oy = math.floor(pt["x"].min() / 10) * 10, math.floor(pt["y"].min() / 10) * 10
            for k, (_, g) in enumerate(pt[pt["row"] > 0].groupby("row", sort=True)):  # the rows found, through their trees
                if len(g) >= 2:
                    xy = g[["x", "y"]].to_numpy(float)
                    u = np.linalg.svd(xy - xy.mean(0), full_matrices=False)[2][0]
                    xy = xy[np.argsort(xy @ u, kind="stable")]
                    ax.plot(xy[:, 0] - ox, xy[:, 1] - oy, color="#7a9a5a", lw=1.0, zorder=0,
                            label="rows" if k == 0 else None)  # fmt: skip
            sc = ax.scatter(pt["x"] - ox, pt["y"] - oy, c=pt["n_fruits"], cmap="YlOrRd", s=70, edgecolors="#333",
                            linewidths=0.5, vmin=0)  # fmt: skip
            flagged = pt[pt[[c for c in pt.columns if c.startswith("flag_")]].any(axis=1)]
            ax.scatter(flagged["x"] - ox, flagged["y"] - oy, s=160, facecolors="none", edgecolors="#1f4e9c",
                       linewidths=1.2, label="flagged")  # fmt: skip
            fig.colorbar(sc, ax=ax, label="fruits per tree")
            ax.set_xlabel(f"x − {ox:.0f} (m)")
            ax.set_ylabel(f"y − {oy:.0f} (m)")
            if len(flagged) or pt["row"].gt(0).any():
                ax.legend(loc="best", fontsize=8)
        ax.set_aspect("equal", adjustable="datalim")
        ax.set_title(f"Block {b}, {latest[b].date}")
    out["map"] = _png(fig)


def _plot_sizes(plt, entries: list[Entry], blocks: list[str], latest: dict, out: dict[str, str]) -> None:
    n = len(blocks)
    # fruit-size histograms per block (dates overlaid): measured diameters of the sized fruit only
    fig, axes = plt.subplots(1, n, figsize=(min(16, 5.5 * n), 3.4), squeeze=False)
    bins = np.arange(40, 112, 2)
    for ax, b in zip(axes[0], blocks):
        for e in sorted((e for e in entries if e.block == b), key=lambda e: e.date):
            fr = e.data["fruit_rows"]
            d = fr.loc[fr["diameter_fit_ok"] & (fr["tree_id"] > 0), "diameter_mm"]
            ax.hist(d.clip(bins[0], bins[-1]), bins=bins, histtype="step", linewidth=1.8, label=e.date)
        ax.set_xlabel("measured fruit diameter (mm), sized fruit")
        ax.set_ylabel("fruits")
        ax.set_title(f"Fruit sizes, block {b}")
        ax.legend(fontsize=8)
    out["sizes"] = _png(fig)


def _plot_size_classes(plt, entries: list[Entry], blocks: list[str], latest: dict, out: dict[str, str]) -> None:
    n = len(blocks)
    # size classes per block (dates side by side): expected fruits on trees per class, unsized included
    fig, axes = plt.subplots(1, n, figsize=(min(16, 5.5 * n), 3.4), squeeze=False)
    for ax, b in zip(axes[0], blocks):
        es_b = sorted((e for e in entries if e.block == b), key=lambda e: e.date)
        w = 0.8 / max(len(es_b), 1)
        labels: list[str] = []
        for j, e in enumerate(es_b):
            labels, counts = _size_classes(e)
            ax.bar(np.arange(len(labels)) + (j - (len(es_b) - 1) / 2) * w, counts, width=w, label=e.date)
        ax.set_xticks(range(len(labels)), labels, fontsize=8)
        ax.set_xlabel("size class, diameter (mm)")
        ax.set_ylabel("fruits")
        ax.set_title(f"Size classes, block {b}")
        ax.legend(fontsize=8)
    out["size_classes"] = _png(fig)


def _plot_dates(plt, entries: list[Entry], blocks: list[str], latest: dict, out: dict[str, str]) -> None:
    # comparison across dates
    dates = sorted({e.date for e in entries})
    if len(dates) > 1:
        fig, (a1, a2) = plt.subplots(1, 2, figsize=(11, 3.6))
        for b in blocks:
            es = sorted((e for e in entries if e.block == b), key=lambda e: e.date)
            x = [_dt.date.fromisoformat(e.date) for e in es]
            a1.plot(x, [e.data["totals"]["fruits"] for e in es], marker="o", label=b)
            a2.plot(x, [e.data["totals"]["diameter_mean_mm"] for e in es], marker="o", label=b)
        a1.set_ylabel("fruits")
        a1.set_title("Fruits per block by date")
        a2.set_ylabel("mean diameter (mm)")
        a2.set_title("Fruit size by date")
        import matplotlib.dates as mdates

        for a in (a1, a2):
            a.legend(fontsize=8)
            loc = mdates.AutoDateLocator(maxticks=6)
            a.xaxis.set_major_locator(loc)
            a.xaxis.set_major_formatter(mdates.ConciseDateFormatter(loc))
        out["dates"] = _png(fig)


def _plots(entries: list[Entry]) -> dict[str, str]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out: dict[str, str] = {}
    blocks = sorted({e.block for e in entries})
    latest = {b: max((e for e in entries if e.block == b), key=lambda e: e.date) for b in blocks}
    for plot in (_plot_blocks, _plot_rows, _plot_map, _plot_sizes, _plot_size_classes, _plot_dates):
        plot(plt, entries, blocks, latest, out)
    return out


# ============================================================================ HTML
def _fmt(v: Any, nd: int = 1) -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "–"
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, int | np.integer):
        return f"{int(v):,}"
    if isinstance(v, float | np.floating):
        return f"{float(v):,.{nd}f}"
    return html.escape(str(v))


def _table(header: list[str], rows: list[list[Any]], left: int = 1, tid: str = "") -> str:
    ths = "".join(f'<th class="l">{html.escape(h)}</th>' if i < left else f"<th>{html.escape(h)}</th>"
                  for i, h in enumerate(header))  # fmt: skip
    body = []
    for r in rows:
        tds = "".join(
            f'<td class="l">{_fmt(v)}</td>' if i < left else f"<td>{_fmt(v)}</td>" for i, v in enumerate(r)
        )
        body.append(f"<tr>{tds}</tr>")
    idattr = f' id="{tid}"' if tid else ""
    return f"<table{idattr}><thead><tr>{ths}</tr></thead><tbody>{''.join(body)}</tbody></table>"


def _range(lo: float, mid: float, hi: float, nd: int = 0) -> str:
    if not math.isfinite(mid):
        return "–"
    return f"{mid:,.{nd}f} ({lo:,.{nd}f}–{hi:,.{nd}f})"


def _coordinates(summary: dict[str, Any]) -> str:
    """The CRS in words (count summary ``crs_note``), and "not metric" when the scale is not known."""
    crs = summary.get("crs") or {}
    text = summary.get("crs_note") or (crs.get("name") if crs else None) or "no CRS recorded"
    return f"{text}; not metric" if summary.get("metric") is False else text


def _html_yield_table(es: list[Entry], plots: dict[str, str]) -> list[str]:
    parts: list[str] = []
    parts.append("<h2>Yield table</h2>")
    rows = []
    for e in es:
        t = e.data["totals"]
        rows.append([t["block"], t["date"], t["rows"], t["trees"], t["fruits"], t["fruits_per_tree"],
                     t["diameter_mean_mm"], _range(t["yield_kg_low"], t["yield_kg"], t["yield_kg_high"], 1),
                     t["kg_per_tree"],
                     _range(t["fruits_calibrated_low"], t["fruits_calibrated"], t["fruits_calibrated_high"]),
                     _range(t["yield_kg_calibrated_low"], t["yield_kg_calibrated"], t["yield_kg_calibrated_high"], 1),
                     t["orphans"], t["flagged_trees"]])  # fmt: skip
    parts.append(_table(["block", "date", "rows", "trees", "fruits", "fruits/tree", "mean Ø (mm)", "yield kg (95 %)",
                         "kg/tree", "calibrated fruits (95 %)", "calibrated kg (95 %)", "orphan fruits",
                         "flagged trees"], rows, left=2, tid="yield-table"))  # fmt: skip
    for e in es:  # a reconstruction without a known scale: sizes and kilograms are wrong (count summary)
        if e.data["summary"].get("metric") is False:
            note = e.data["summary"].get("metric_note") or "the scale is not known"
            parts.append(f'<p class="note"><b>{html.escape(e.block)}, {e.date}: not metric</b> — '
                         f"{html.escape(note)}; diameters and kilograms are wrong (reconstruct --scale-from).</p>")  # fmt: skip
        if e.data["summary"].get("layout_note"):  # the trees do not stand in rows (a forest, a garden)
            parts.append(f'<p class="note"><b>{html.escape(e.block)}, {e.date}: trees not in rows</b> — '
                         f'{html.escape(e.data["summary"]["layout_note"])}.</p>')  # fmt: skip
        if e.data["summary"].get("fruit_note"):  # no colour: the fruit counts undercount (count summary)
            parts.append(f'<p class="note"><b>{html.escape(e.block)}, {e.date}: fruit counts not reliable</b> — '
                         f'{html.escape(e.data["summary"]["fruit_note"])}.</p>')  # fmt: skip
    return parts


def _html_blocks(es: list[Entry], plots: dict[str, str]) -> list[str]:
    parts: list[str] = []
    parts.append("<h2>Per-block totals</h2>")
    parts.append(_img("blocks", plots["blocks"], "yield per block"))
    return parts


def _html_rows(es: list[Entry], plots: dict[str, str]) -> list[str]:
    parts: list[str] = []
    parts.append("<h2>Per-row totals</h2>")
    rrows = []
    for e in es:
        pt = e.data["trees"]
        for r, g in pt.groupby("row"):
            cal = e.data["totals"]["calibrated"]
            rrows.append([e.block, e.date, int(r), len(g), int(g["n_fruits"].sum()), float(g["yield_kg"].sum()),
                          float(g["yield_kg_calibrated"].sum()) if cal else math.nan])  # fmt: skip
    parts.append(_table(["block", "date", "row", "trees", "fruits", "yield (kg)", "calibrated kg"], rrows, left=2,
                        tid="row-table"))  # fmt: skip
    parts.append(_img("rows", plots["rows"], "fruits per row"))
    return parts


def _html_map(es: list[Entry], plots: dict[str, str]) -> list[str]:
    parts: list[str] = []
    parts.append("<h2>Map of trees</h2>")
    parts.append(
        '<p class="note">Tree positions coloured by detected fruit count, the rows found drawn through their '
        "trees; blue rings: trees with a quality flag. Axes in metres from the rounded block corner (absolute "
        "coordinates in the tables).</p>"
    )
    parts.append(_img("map", plots["map"], "map of trees coloured by fruit count"))
    return parts


def _html_sizes(es: list[Entry], plots: dict[str, str]) -> list[str]:
    parts: list[str] = []
    parts.append("<h2>Fruit sizes</h2>")
    srows = []
    for e in es:
        sz = e.data["summary"].get("sizing") or {}
        t = e.data["totals"]
        srows.append([e.block, e.date, _range(sz.get("block_diameter_low_mm", math.nan) or math.nan,
                                              t["diameter_mean_mm"], sz.get("block_diameter_high_mm", math.nan)
                                              or math.nan, 1),
                      t["fruits_sized"], t["fruits"], sz.get("noise_mm"), sz.get("merged_instances")])  # fmt: skip
    parts.append(_table(["block", "date", "mean Ø mm (95 %)", "fruits sized", "fruits", "noise σ (mm)",
                         "merged instances"], srows, left=2, tid="size-table"))  # fmt: skip
    parts.append('<p class="note">Each fruit is sized by a sphere fitted under the cloud\'s measured noise; a fruit '
                 "seen over too small a cap, with too few points or too uncertain a diameter gets none and takes its "
                 "tree's size distribution. Mean Ø and kilograms come from all fruit through a block → tree → fruit "
                 "shrinkage (docs/reports.md).</p>")  # fmt: skip
    for e in es:
        warn = (e.data["summary"].get("sizing") or {}).get("warning")
        if warn:
            parts.append(f'<p class="note"><b>{html.escape(e.block)}, {e.date}:</b> {html.escape(warn)}.</p>')
    parts.append(_img("sizes", plots["sizes"], "fruit-size histograms"))
    crows = []
    for e in es:
        labels, counts = _size_classes(e)
        crows.append([e.block, e.date, *[float(c) for c in counts]])
    if crows:
        parts.append(_table(["block", "date", *labels], crows, left=2, tid="class-table"))
    parts.append(_img("size_classes", plots["size_classes"], "fruits per size class"))
    return parts


def _html_dates(es: list[Entry], plots: dict[str, str]) -> list[str]:
    parts: list[str] = []
    if "dates" in plots:
        parts.append("<h2>Comparison across dates</h2>")
        crow = []
        for b in sorted({e.block for e in es}):
            be = [e for e in es if e.block == b]
            for prev, cur in zip(be, be[1:]):
                tp, tc = prev.data["totals"], cur.data["totals"]
                crow.append([b, f"{prev.date} → {cur.date}", tc["fruits"] - tp["fruits"],
                             tc["yield_kg"] - tp["yield_kg"], tc["diameter_mean_mm"] - tp["diameter_mean_mm"]])  # fmt: skip
        parts.append(_table(["block", "dates", "Δ fruits", "Δ yield (kg)", "Δ mean Ø (mm)"], crow, left=2,
                            tid="date-table"))  # fmt: skip
        parts.append(_img("dates", plots["dates"], "comparison across dates"))
    return parts


def _html_calibration(es: list[Entry], plots: dict[str, str]) -> list[str]:
    parts: list[str] = []
    parts.append("<h2>Calibration</h2>")
    for e in es:
        s = e.data["summary"]
        parts.append(f'<p class="cal"><b>{html.escape(e.block)}, {e.date}:</b> '
                     f"{html.escape(s.get('calibration_statement') or 'Not calibrated.')}</p>")  # fmt: skip
    if not any(e.data["totals"]["calibrated"] for e in es):
        parts.append('<p class="note">Uncalibrated counts are fruit seen by the sensor; fruit hidden inside the canopy '
                     "is missed, so hand counts are usually higher. Pass <code>count --calibration hand.csv</code> "
                     "with a few hand-counted trees to correct every tree.</p>")  # fmt: skip
    return parts


def _html_quality(es: list[Entry], plots: dict[str, str]) -> list[str]:
    parts: list[str] = []
    parts.append("<h2>Quality flags</h2>")
    qrows = []
    for e in es:
        pt = e.data["trees"]
        for _, r in pt[pt["flags"].astype(str) != ""].head(60).iterrows():
            qrows.append(
                [e.block, e.date, int(r["tree_id"]), int(r["row"]), int(r["n_fruits"]), str(r["flags"])]
            )
    if qrows:
        parts.append(
            _table(["block", "date", "tree", "row", "fruits", "flags"], qrows, left=2, tid="flag-table")
        )
    else:
        parts.append("<p>No tree was flagged.</p>")
    parts.append(
        '<p class="note">border: trunk near the scan edge (tree may be cut); low_points: many fruit with few '
        "points (sizes unreliable); orphans_nearby: many fruit not assigned to a tree around it; "
        "low_confidence: low segmentation confidence; no_trunk: tree seen only through its fruit.</p>"
    )
    return parts


def _html_sources(es: list[Entry], plots: dict[str, str]) -> list[str]:
    parts: list[str] = []
    parts.append("<h2>Sources</h2>")
    srows = [[e.block, e.date, str(e.workspace), ", ".join(map(str, e.rows)) if e.rows else "all",
              _coordinates(e.data["summary"]), e.data["manifest"].get("orchard_yield", "?")] for e in es]  # fmt: skip
    parts.append(_table(["block", "date", "workspace", "rows", "coordinates", "version"], srows, left=5))
    return parts


def render_html(entries: list[Entry], title: str) -> str:
    from importlib.resources import files

    from orchard_yield import __version__

    plots = _plots(entries)
    es = sorted(entries, key=lambda e: (e.block, e.date))
    parts = []
    dates = sorted({e.date for e in es})
    parts.append(
        f"<p>{len({e.block for e in es})} block(s), {len(dates)} date(s) ({html.escape(', '.join(dates))}), "
        f"{sum(e.data['totals']['trees'] for e in es):,} trees.</p>"
    )
    for section in (_html_yield_table, _html_blocks, _html_rows, _html_map, _html_sizes, _html_dates,
                    _html_calibration, _html_quality, _html_sources):
        parts += section(es, plots)
    tpl = Template(files("orchard_yield").joinpath("templates/report.html").read_text(encoding="utf-8"))
    return tpl.substitute(title=html.escape(title), body="\n".join(parts), version=html.escape(__version__))


# ============================================================================ run
def _write_report(entries: list[Entry], out: Path, title: str) -> dict[str, Path]:
    import pandas as pd

    from orchard_yield.runtime.files import atomic_write_json, atomic_write_text
    from orchard_yield.stages.count import write_table

    out.mkdir(parents=True, exist_ok=True)
    seen: set[tuple[str, str]] = set()
    for e in entries:
        if (e.block, e.date) in seen:
            raise InputError(
                f"block {e.block} on {e.date} is listed twice", "give each block one workspace per date"
            )
        seen.add((e.block, e.date))
        _load(e)
        e.data["totals"] = _totals(e)
    outs: dict[str, Path] = {}
    for e in entries:
        outs[f"trees:{e.block}:{e.date}"] = _write_partition(
            out / "dataset" / "trees", e.block, e.date, e.data["trees"]
        )
        outs[f"fruits:{e.block}:{e.date}"] = _write_partition(
            out / "dataset" / "fruits", e.block, e.date, e.data["fruit_rows"]
        )
    for b in sorted({e.block for e in entries}):
        frames = []
        for e in sorted((e for e in entries if e.block == b), key=lambda e: e.date):
            df = e.data["trees"].copy()
            df.insert(0, "date", e.date)
            df.insert(0, "block", e.block)
            frames.append(df)
        p = out / "csv" / f"{b}.csv"
        write_table(pd.concat(frames, ignore_index=True), p)
        outs[f"csv:{b}"] = p
    totals = pd.DataFrame([e.data["totals"] for e in sorted(entries, key=lambda e: (e.block, e.date))])
    write_table(totals, out / "yield_table.csv")
    outs["yield_table"] = out / "yield_table.csv"
    rep = {"title": title, "entries": [{"block": e.block, "date": e.date, "workspace": str(e.workspace),
                                        "rows": e.rows, "totals": e.data["totals"],
                                        "calibration": e.data["summary"].get("calibration")}
                                       for e in sorted(entries, key=lambda e: (e.block, e.date))]}  # fmt: skip
    atomic_write_json(
        out / "report.json", json.loads(json.dumps(rep, default=_nan_none), parse_constant=lambda c: None)
    )
    outs["summary"] = out / "report.json"
    atomic_write_text(out / "report.html", render_html(entries, title))
    outs["html"] = out / "report.html"
    return outs


def _nan_none(o: Any) -> Any:
    if isinstance(o, np.integer | np.bool_):
        return o.item()
    if isinstance(o, np.floating):
        return float(o)
    return str(o)


def run_report(
    workspaces: list[str | Path | Entry | dict[str, Any]] | str | Path | None = None,
    out: str | Path | None = None,
    options: ReportOptions | None = None,
    batch: str | Path | None = None,
) -> Path:
    """Write the report of ``workspaces`` (or of a ``batch`` YAML, which may also be passed as the
    first argument) to ``out``; returns the HTML path. Each workspace is a path (block and date
    from its folder name), an :class:`Entry` or a dict ``{block, date, workspace[, rows]}``. One workspace and no ``out``: ``WS/report/``,
    run as a stage (skipped when its count is unchanged)."""
    from orchard_yield.runtime.progress import info

    opts = options or ReportOptions()
    if isinstance(workspaces, str | Path):
        p = Path(workspaces)
        if p.suffix.lower() in (".yaml", ".yml"):
            batch, workspaces = (p if batch is None else batch), None
        else:
            workspaces = [p]
    if batch is not None and workspaces:
        raise InputError("give either workspaces or --batch, not both")
    if batch is None and not workspaces:
        raise InputError("nothing to report", "pass one or more workspaces or --batch pipelines/<file>.yaml")
    if batch is not None:
        entries, settings = load_batch(batch)
        out = out or settings.get("out")
        if out is None:
            raise InputError(f"batch file {batch} sets no 'out:'", "pass --out DIR")
        title = opts.title or settings.get("title") or "Orchard yield report"
    else:
        entries = [_as_entry(w) for w in workspaces]
        title = opts.title or (f"Orchard yield report — block {entries[0].block}" if len(entries) == 1
                               else "Orchard yield report")  # fmt: skip
    if out is None and len(entries) == 1:
        _run_as_stage(entries[0], title, opts.force)
        return report_path(Workspace(entries[0].workspace, create=False))
    if out is None:
        raise InputError("several workspaces need --out DIR for the combined report")
    out = Path(out).expanduser().absolute()
    for e in entries:
        if out == e.workspace:
            raise InputError(f"--out {out} is the workspace itself", "choose another folder, e.g. reports/")
    outs = _write_report(entries, out, title)
    info(f"report: {len(entries)} workspace(s) → {outs['html']}")
    return outs["html"]


def _as_entry(w: str | Path | Entry | dict[str, Any]) -> Entry:
    """A workspace path (block/date from its name), an Entry, or {block, date, workspace[, rows]}."""
    if isinstance(w, Entry):
        u = _unit({"block": w.block, "date": w.date, "workspace": str(w.workspace), "rows": w.rows}, str(w.workspace))
        return Entry(u.block, u.date, Path(w.workspace).expanduser().absolute(), u.rows)
    if isinstance(w, dict):
        if "workspace" not in w:
            raise InputError(f"report entry {w!r} has no 'workspace'")
        e = entry_for_workspace(w["workspace"])
        u = _unit({"block": w.get("block", e.block), "date": w.get("date", e.date), "workspace": str(e.workspace),
                   "rows": w.get("rows")}, str(w["workspace"]))  # fmt: skip
        return Entry(u.block, u.date, e.workspace, u.rows, e.data)
    return entry_for_workspace(w)


def _run_as_stage(e: Entry, title: str, force: bool = False, dry_run: bool = False):
    """The workspace's own report as a stage: skipped while its count's outputs and the title are unchanged."""
    ws = Workspace(e.workspace, create=False)
    ws.require("count", " (the report needs per-tree counts)")
    inputs = {name: ws.output("count", name) for name in ("per_tree", "fruits", "summary")}

    def body(run: StageRun) -> dict[str, Path]:
        outs = _write_report([e], run.dir, title)
        run.counts.update(trees=e.data["totals"]["trees"], fruits=e.data["totals"]["fruits"])
        return outs

    return run_stage(ws, STAGE, inputs, {"title": title, "block": e.block, "date": e.date}, body, CODE_VERSION,
                     force=force, dry_run=dry_run)  # fmt: skip

def run(ws: Workspace, options: ReportOptions, *, source: Path | None = None, force: bool = False,
        dry_run: bool = False, executor: Any = None) -> Plan:
    """The stage contract (orchard_yield.stages): the workspace's own report, from its count."""
    try:
        e = entry_for_workspace(ws.root)
    except InputError as exc:
        if dry_run:  # says why the real run would stop, without stopping the dry run
            return Plan(STAGE, True, exc.message, "")
        raise
    title = options.title or f"Orchard yield report — block {e.block}"
    return _run_as_stage(e, title, force or options.force, dry_run)


def report_path(ws: Workspace) -> Path:
    return ws.stage_dir(STAGE) / "report.html"
