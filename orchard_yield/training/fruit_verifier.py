"""Training and scoring the fruit verifier (orchard_yield.orchard.fruit_verify) on synthetic tiles run
through tile → segment: features of each apple instance, labelled real when it matches an observable true
apple (IoU > 0.5); logistic regression, Platt-calibrated on val. Writes ``models/fruit_verifier.json``.

    python -m orchard_yield.training.fruit_verifier train --data ROOT --work DIR [--out FILE]
    python -m orchard_yield.training.fruit_verifier score --data ROOT --work DIR [--split test]
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np

from orchard_yield.config import DEFAULT_MIN_P
from orchard_yield.labels import APPLE
from orchard_yield.orchard.fruit_verify import VERIFIER_PATH, Candidates, Verifier, candidates_from_labeled


def labelled_candidates(workspace: str | os.PathLike, truth) -> tuple[Candidates, np.ndarray]:
    """Features of a workspace's apple instances and whether each is a real fruit (IoU > 0.5 with an
    observable true apple); ``truth`` an :class:`orchard_yield.training.evaluate.CloudTruth`."""
    from orchard_yield.io import read_cloud
    from orchard_yield.runtime.workspace import Workspace
    from orchard_yield.training.metrics import matched_predictions

    ws = Workspace(workspace, create=False)
    lab_path = ws.output("segment", "labeled_ply")
    cand = candidates_from_labeled(lab_path)
    lab = read_cloud(lab_path)
    sem = np.asarray(lab.fields["semantic"], np.int64)
    pf = np.where(sem == APPLE, np.asarray(lab.fields["instance"], np.int64), 0)
    ok = matched_predictions(truth.fruit, pf)
    return cand, np.array([ok.get(int(i), False) for i in cand.ids], dtype=bool)


def _collect(data_root, split: str, work: Path, min_points: int, model=None) -> tuple[np.ndarray, np.ndarray, list]:
    from orchard_yield.io.hops import list_tiles
    from orchard_yield.training.evaluate import cloud_truth, run_stages_on

    xs, ys, names = [], [], []
    for sensor, path in list_tiles(data_root, split):
        ws = work / split / sensor / path.stem
        run_stages_on(path, ws, model, count=False)  # the verifier learns from segment's instances
        cand, y = labelled_candidates(ws, cloud_truth(path))
        keep = cand.points >= min_points  # what the count stage would consider
        xs.append(cand.features[keep])
        ys.append(y[keep])
        names += [sensor] * int(keep.sum())
    return np.concatenate(xs), np.concatenate(ys), names


def reliability(p: np.ndarray, y: np.ndarray, bins: int = 10) -> list[dict]:
    """Reliability table: per probability bin, candidates, mean p and the fraction that are real."""
    edges = np.linspace(0, 1, bins + 1)
    out = []
    for lo, hi in zip(edges[:-1], edges[1:]):
        m = (p >= lo) & ((p < hi) if hi < 1 else (p <= hi))
        if m.any():
            out.append({"bin": f"{lo:.1f}-{hi:.1f}", "n": int(m.sum()), "mean_p": round(float(p[m].mean()), 3),
                        "real": round(float(y[m].mean()), 3)})  # fmt: skip
    return out


def verifier_scores(p: np.ndarray, y: np.ndarray, min_p: float = DEFAULT_MIN_P) -> dict[str, float]:
    """The verifier's own precision/recall at ``min_p`` (positives: real fruits), and the candidates'."""
    keep = p >= min_p
    tp = int((keep & y).sum())
    return {"candidates": int(len(y)), "real": int(y.sum()), "kept": int(keep.sum()),
            "precision_before": float(y.mean()) if len(y) else float("nan"),
            "precision": tp / int(keep.sum()) if keep.any() else float("nan"),
            "recall": tp / int(y.sum()) if y.any() else float("nan"),
            "rejected_false": int((~keep & ~y).sum()), "rejected_real": int((~keep & y).sum()),
            "expected_count": float(p.sum()), "brier": float(np.mean((p - y) ** 2)) if len(y) else float("nan")}  # fmt: skip


def train(data_root: str | os.PathLike, work: str | os.PathLike, out: str | os.PathLike = VERIFIER_PATH,
          train_split: str = "train", calib_split: str = "val", model=None, seed: int = 0) -> dict:  # fmt: skip
    """Fit the verifier on ``train_split`` (run through the stages into ``work``), Platt-calibrate on
    ``calib_split``, write ``out`` and return its info (scores and reliability on the calibration split)."""
    from sklearn.linear_model import LogisticRegression

    from orchard_yield.config import CountOptions
    from orchard_yield.runtime.files import atomic_write_json

    work = Path(work)
    mp = CountOptions().min_points
    x, y, _ = _collect(data_root, train_split, work, mp, model)
    xv, yv, names_v = _collect(data_root, calib_split, work, mp, model)
    mean, scale = x.mean(axis=0), x.std(axis=0)
    scale[scale < 1e-9] = 1.0
    lr = LogisticRegression(C=1.0, max_iter=2000, random_state=seed).fit((x - mean) / scale, y)
    ver = Verifier(mean, scale, lr.coef_[0].copy(), float(lr.intercept_[0]))
    platt = LogisticRegression(C=1e6, max_iter=2000).fit(ver.logit(xv)[:, None], yv)
    ver.platt_a, ver.platt_b = float(platt.coef_[0, 0]), float(platt.intercept_[0])
    pv = ver.predict(xv)
    per = {s: verifier_scores(pv[np.array(names_v) == s], yv[np.array(names_v) == s]) for s in sorted(set(names_v))}
    ver.info = {"train": {"split": train_split, "candidates": int(len(y)), "real": int(y.sum())},
                "calibration": {"split": calib_split, **verifier_scores(pv, yv), "per_sensor": per,
                                "reliability": reliability(pv, yv)},
                "data_root": str(data_root)}  # fmt: skip
    atomic_write_json(Path(out), ver.to_dict())
    return ver.info


def score(data_root: str | os.PathLike, work: str | os.PathLike, split: str = "test", model=None,
          verifier: Verifier | None = None) -> dict:  # fmt: skip
    """The verifier's own precision/recall (and reliability) on ``split`` run through tile -> segment."""
    from orchard_yield.config import CountOptions

    x, y, names = _collect(data_root, split, Path(work), CountOptions().min_points, model)
    p = (verifier or Verifier.load()).predict(x)
    nm = np.array(names)
    return {"split": split, **verifier_scores(p, y), "reliability": reliability(p, y),
            "per_sensor": {s: verifier_scores(p[nm == s], y[nm == s]) for s in sorted(set(names))}}  # fmt: skip


def main(argv: list[str] | None = None) -> None:
    """``python -m orchard_yield.training.fruit_verifier train --data ROOT --work DIR [--out FILE]`` (fit on
    ROOT/train, calibrate on ROOT/val) or ``... score --data ROOT --work DIR [--split test]``."""
    import argparse

    ap = argparse.ArgumentParser(prog="python -m orchard_yield.training.fruit_verifier")
    sub = ap.add_subparsers(dest="cmd", required=True)
    t = sub.add_parser("train", help="fit on ROOT/train, calibrate on ROOT/val (both run through the stages)")
    s = sub.add_parser("score", help="the verifier's precision/recall on a split run through the stages")
    for q in (t, s):
        q.add_argument("--data", required=True)
        q.add_argument("--work", required=True)
        q.add_argument("--model", default=None)
    t.add_argument("--out", default=str(VERIFIER_PATH))
    s.add_argument("--split", default="test")
    a = ap.parse_args(argv)
    if a.cmd == "train":
        print(json.dumps(train(a.data, a.work, a.out, model=a.model)["calibration"], indent=1))
    else:
        print(json.dumps(score(a.data, a.work, a.split, a.model), indent=1))


if __name__ == "__main__":
    main()
