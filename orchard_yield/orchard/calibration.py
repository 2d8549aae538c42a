"""Hand-count calibration: a correction factor for detected fruit counts, with an interval.

A scanner sees only part of the fruit (apples hidden inside the canopy), so commercial services
count a few sample trees by hand and scale every tree by the ratio. Here the factor is the ratio
estimator R = Σ hand / Σ detected over the sample trees; its 95 % interval is the wider of a
seeded bootstrap percentile interval and the linearised (delta-method) t-interval, because the
bootstrap alone is too narrow for the 3–10 sample trees typical in practice. How well it works
is reported as the per-tree MAPE of raw counts and the leave-one-out MAPE of calibrated counts.

CSV: a header row and either ``tree_id,hand_count`` or ``x,y,hand_count`` (absolute trunk
position, matched to the nearest detected trunk within a radius); ``count`` is accepted for
``hand_count``."""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from orchard_yield.errors import InputError

if TYPE_CHECKING:
    import pandas as pd

CONFIDENCE = 0.95


@dataclass(frozen=True)
class Calibration:
    factor: float
    low: float
    high: float
    trees: int  # sample trees matched
    hand_total: float
    detected_total: float
    mape_raw: float  # per-tree MAPE (%) of detected counts vs hand counts
    mape_calibrated_loo: float  # leave-one-out MAPE (%) of calibrated counts
    method: str
    source: str
    unmatched: int  # rows of the CSV that matched no tree

    def as_dict(self) -> dict:
        return {
            k: (None if isinstance(v, float) and not math.isfinite(v) else v) for k, v in asdict(self).items()
        }

    def statement(self) -> str:
        """One sentence for reports."""
        return (
            f"Counts calibrated with {self.trees} hand-counted trees: factor {self.factor:.3f} "
            f"({CONFIDENCE:.0%} interval {self.low:.3f}–{self.high:.3f}); per-tree error vs hand counts "
            f"{self.mape_raw:.1f} % MAPE raw, {self.mape_calibrated_loo:.1f} % after calibration (leave-one-out)."
        )


def read_hand_counts(path: str | Path) -> pd.DataFrame:
    """The validated hand-count table: columns ``tree_id`` or ``x``/``y``, and ``hand_count``."""
    import pandas as pd

    path = Path(path)
    if not path.is_file():
        raise InputError(f"calibration file {path} does not exist", "pass a CSV with tree_id,hand_count")
    try:
        df = pd.read_csv(path)
    except (ValueError, UnicodeDecodeError) as exc:
        msg = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        raise InputError(f"calibration file {path} is not a readable CSV ({msg})") from None
    df.columns = [str(c).strip().lower() for c in df.columns]
    if "hand_count" not in df.columns and "count" in df.columns:
        df = df.rename(columns={"count": "hand_count"})
    if "hand_count" not in df.columns:
        raise InputError(
            f"calibration file {path} has no 'hand_count' column (columns: {', '.join(df.columns) or 'none'})",
            "use a header tree_id,hand_count or x,y,hand_count",
        )
    by_id = "tree_id" in df.columns
    if not by_id and not {"x", "y"} <= set(df.columns):
        raise InputError(f"calibration file {path} needs a 'tree_id' column or 'x' and 'y' columns")
    if len(df) == 0:
        raise InputError(f"calibration file {path} has no rows")
    cols = ["tree_id", "hand_count"] if by_id else ["x", "y", "hand_count"]
    for c in cols:
        v = pd.to_numeric(df[c], errors="coerce")
        bad = ~np.isfinite(v.to_numpy(dtype=float))
        if bad.any():
            line = int(np.flatnonzero(bad)[0]) + 2
            raise InputError(
                f"calibration file {path} line {line}: '{c}' is not a number ({df[c].iloc[line - 2]!r})"
            )
        df[c] = v
    if (df["hand_count"] < 0).any():
        raise InputError(f"calibration file {path} has negative hand counts")
    if by_id and (df["tree_id"] != np.rint(df["tree_id"])).any():
        raise InputError(f"calibration file {path}: tree_id values must be whole numbers")
    return df[cols].reset_index(drop=True)


def match_hand_counts(
    hand: pd.DataFrame, tree_id: np.ndarray, xy: np.ndarray, radius: float = 1.0
) -> tuple[np.ndarray, np.ndarray, int]:
    """(row index into the trees, hand count) of each matched sample tree, and the number unmatched."""
    tree_id = np.asarray(tree_id)
    if "tree_id" in hand.columns:
        pos = {int(t): i for i, t in enumerate(tree_id)}
        idx = np.array([pos.get(int(t), -1) for t in hand["tree_id"]], dtype=np.int64)
    else:
        from scipy.spatial import cKDTree

        if len(xy) == 0:
            idx = np.full(len(hand), -1, dtype=np.int64)
        else:
            d, j = cKDTree(np.asarray(xy, dtype=np.float64)).query(
                hand[["x", "y"]].to_numpy(dtype=np.float64)
            )
            idx = np.where(d <= radius, j, -1).astype(np.int64)
    ok = idx >= 0
    # one hand count per tree: the first row wins when two rows match the same tree
    _, first = np.unique(idx[ok], return_index=True)
    sel = np.flatnonzero(ok)[np.sort(first)]
    return idx[sel], hand["hand_count"].to_numpy(dtype=np.float64)[sel], int(len(hand) - len(sel))


def fit_calibration(
    detected: np.ndarray,
    hand: np.ndarray,
    seed: int = 0,
    boot: int = 2000,
    source: str = "",
    unmatched: int = 0,
) -> Calibration:
    """Ratio-estimator factor Σhand/Σdetected with a conservative 95 % interval."""
    from scipy import stats

    c = np.asarray(detected, dtype=np.float64)
    h = np.asarray(hand, dtype=np.float64)
    n = len(c)
    if n < 2:
        raise InputError(
            f"calibration needs at least 2 hand-counted trees that match detected trees (matched {n})",
            "check the tree ids or positions in the calibration CSV",
        )
    if c.sum() <= 0:
        raise InputError(
            "the hand-counted trees have no detected fruit, so no correction factor can be fitted"
        )
    r = float(h.sum() / c.sum())
    rng = np.random.default_rng(seed)
    ii = rng.integers(0, n, size=(boot, n))
    cs, hs = c[ii].sum(axis=1), h[ii].sum(axis=1)
    rb = hs[cs > 0] / cs[cs > 0]
    a = (1 - CONFIDENCE) / 2
    b_lo, b_hi = (float(np.quantile(rb, a)), float(np.quantile(rb, 1 - a))) if len(rb) else (r, r)
    resid = h - r * c
    se = math.sqrt(float((resid**2).sum()) / (n - 1) / n) / float(c.mean())
    t = float(stats.t.ppf(1 - a, n - 1))
    low, high = max(0.0, min(b_lo, r - t * se)), max(b_hi, r + t * se)
    pos = h > 0
    mape_raw = float(np.mean(np.abs(c[pos] - h[pos]) / h[pos]) * 100) if pos.any() else float("nan")
    loo = []
    for i in range(n):
        m = np.arange(n) != i
        if c[m].sum() > 0 and h[i] > 0:
            loo.append(abs(c[i] * h[m].sum() / c[m].sum() - h[i]) / h[i])
    mape_loo = float(np.mean(loo) * 100) if loo else float("nan")
    method = f"ratio estimator; {CONFIDENCE:.0%} interval: wider of bootstrap ({boot}, seed {seed}) and t (delta method)"
    return Calibration(
        r, low, high, n, float(h.sum()), float(c.sum()), mape_raw, mape_loo, method, source, unmatched
    )
