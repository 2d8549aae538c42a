"""Post-hoc calibration of a trained model on labelled tiles (no retraining): ``orchard-yield tune``.

Three settings that training does not choose are picked on a labelled split (normally ``val``) and
written into a copy of the model file, optionally after recomputing the BatchNorm statistics over
whole training tiles (``bn_tiles``; see ``train.recalibrate_batchnorm``):

1. ``semantic_bias = -tau * log(w)``: the class-weighted cross-entropy (w_k = total / count_k) inflates
   the logits of rare classes by about log w_k, so an undertrained model over-predicts fruit and trunk;
   ``tau`` (0 = as trained, 1 = the full prior correction) is chosen by validation mIoU.
2. ``postprocess.inst_offset_scale`` and ``trunk_offset_scale``: fruits and trunks are clustered on
   ``p + s * o``; ``s`` is chosen by the fruit PQ and, separately, by the trunk PQ (0 means the offsets
   hurt and the positions alone cluster better).
3. ``postprocess.tree_offset_scale``: the same for the tree embedding, chosen by PQ_T.

The steps run in this order, each with the earlier choices fixed. The network runs once per tile and
only the clustering is repeated."""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from orchard_yield.errors import InputError
from orchard_yield.labels import TRUNK

TAUS = (0.0, 0.25, 0.5, 0.75, 1.0)
SCALES = (0.0, 0.5, 1.0, 1.5)


@dataclass
class _Tile:
    sem_gt: np.ndarray
    inst_gt: np.ndarray
    tree_gt: np.ndarray
    inverse: np.ndarray
    logits: np.ndarray  # (V, C) float32, as trained (no bias)
    pos: np.ndarray
    inst_off: np.ndarray
    tree_off: np.ndarray
    vox_xyz: np.ndarray


@dataclass
class TuneResult:
    out: Path
    tau: float
    inst_offset_scale: float
    trunk_offset_scale: float | None
    tree_offset_scale: float
    sweep: list[dict] = field(default_factory=list)  # {"step", "value", "score", ...}
    before: dict = field(default_factory=dict)  # metrics (percent) of the input model
    after: dict = field(default_factory=dict)  # the written file through predict_tile
    after_sweep: dict = field(default_factory=dict)  # the sweep's own estimate (voxel clustering)
    recalibrated: dict = field(default_factory=dict)  # after the BatchNorm recalibration, before the sweep


def _prepare(model, cfg, tiles, device) -> list[_Tile]:
    import torch

    from orchard_yield.io.hops import read_tile
    from orchard_yield.nn.preprocess import prepare_tile
    from orchard_yield.runtime.progress import bar

    cache = []
    with bar("tune: network", len(tiles)) as b:
        for _, path in tiles:
            gt = read_tile(path)
            f = gt.fields
            batch = prepare_tile(gt.xyz, gt.colors, cfg, intensity=f.get("intensity"))
            with torch.inference_mode():
                out = model(batch.to(device))
            pos = batch.positions.numpy()
            cache.append(_Tile(
                f["semantic"], f["instance"], f["tree"], batch.inverse.numpy(),
                out["semantic_logits"].float().cpu().numpy(), pos,
                out["inst_offsets"].float().cpu().numpy(), out["tree_offsets"].float().cpu().numpy(),
                pos.astype(np.float64) * batch.scale + batch.centre,
            ))  # fmt: skip
            b.advance()
    return cache


def _inference_metrics(model, cfg, tiles: list, device: str) -> dict:
    from orchard_yield.io.hops import read_tile
    from orchard_yield.nn.inference import predict_tile
    from orchard_yield.training.metrics import PanopticEvaluator

    ev = PanopticEvaluator()
    for _, p in tiles:  # (sensor, path)
        gt = read_tile(p)
        f = gt.fields
        pr = predict_tile(model, cfg, gt.xyz, gt.colors, device, intensity=f.get("intensity"))
        ev.add(f["semantic"], f["instance"], f["tree"], pr["semantic"], pr["instance"], pr["tree"])
    return _metrics_pct(ev.result())


def _semantic(t: _Tile, bias: np.ndarray) -> np.ndarray:
    return (np.argmax(t.logits[:, 1:] + bias[1:], axis=1) + 1).astype(np.int32)


def _score(cache: list[_Tile], sems: list[np.ndarray], insts=None, trees=None):
    from orchard_yield.training.metrics import PanopticEvaluator

    ev = PanopticEvaluator()
    for k, t in enumerate(cache):
        inv = t.inverse
        zero = np.zeros(len(inv), np.int32)
        inst = insts[k][inv] if insts is not None else zero
        tree = trees[k][inv] if trees is not None else zero
        ev.add(t.sem_gt, t.inst_gt, t.tree_gt, sems[k][inv], inst, tree)
    return ev.result()


def _things(t: _Tile, sem: np.ndarray, sizes: dict, scale: float, pp, trunk_scale: float | None = None) -> np.ndarray:
    from orchard_yield.nn.postprocess import cluster_things

    s = np.full((len(sem), 1), scale, np.float32)
    if trunk_scale is not None:
        s[sem == TRUNK] = trunk_scale
    # the same float32 arithmetic as predict_tile, so the sweep's numbers are the file's
    return cluster_things(sem, t.pos + s * t.inst_off, sizes, _backend(pp))


def _trees(t: _Tile, sem: np.ndarray, sizes: dict, scale: float, pp) -> np.ndarray:
    from orchard_yield.nn.postprocess import cluster_trees

    return cluster_trees(sem, t.pos + np.float32(scale) * t.tree_off, sizes, _backend(pp))


def _backend(pp) -> str:
    return "hdbscan" if pp.backend == "auto" else pp.backend


def _metrics_pct(m) -> dict:
    return {"miou": 100 * m.miou, "pq": 100 * m.pq, "pq_tree": 100 * m.pq_tree, "mpq": 100 * m.mpq,
            "pq_apple": 100 * m.pq_class["apple"], "pq_trunk": 100 * m.pq_class["trunk"]}  # fmt: skip


def tune_model(
    model_path: str | os.PathLike | None,
    data_root: str | os.PathLike,
    out_path: str | os.PathLike,
    split: str = "val",
    sensors: list[str] | None = None,
    max_tiles: int | None = None,
    taus: tuple[float, ...] = TAUS,
    scales: tuple[float, ...] = SCALES,
    device: str = "cpu",
    bn_tiles: int = 0,
) -> TuneResult:
    """Choose tau, the instance and the tree offset scale on ``split`` and write the tuned model to
    ``out_path`` (the weights are unchanged; the sweep is recorded in the file's ``extra``)."""
    from orchard_yield.io.hops import list_tiles
    from orchard_yield.nn import resolve
    from orchard_yield.nn.inference import load_model, save_model
    from orchard_yield.runtime.progress import bar, info

    src = resolve.model_path(model_path)
    device = resolve.device(device)
    out = Path(out_path)
    if out.resolve() == src.resolve():
        raise InputError(f"--out {out} is the input model", "write the tuned model to a new file")
    if not taus or not scales or min(taus) < 0 or min(scales) < 0:
        raise InputError("the tau and scale grids must be non-empty and non-negative")
    model, cfg, meta = load_model(src, device=device)
    weights = meta["extra"].get("class_weights")
    if weights is None or len(weights) != cfg.num_classes:
        if any(t != 0 for t in taus):
            raise InputError(f"{src} records no class weights, so the prior correction is unknown",
                             "pass --tau 0 to tune only the offset scales")  # fmt: skip
        weights = [1.0] * cfg.num_classes
    logw = np.log(np.asarray(weights, dtype=np.float64)).astype(np.float32)
    tiles = list_tiles(data_root, split, sensors)
    if max_tiles:
        tiles = tiles[:max_tiles]
    bn_paths: list[Path] = []
    if bn_tiles:
        from orchard_yield.training.train import recalibration_tiles

        bn_paths = recalibration_tiles(list_tiles(data_root, "train"), bn_tiles)
    cache = _prepare(model, cfg, tiles, device)
    pp = cfg.postprocess
    res = TuneResult(out, 0.0, pp.inst_offset_scale, pp.trunk_offset_scale, pp.tree_offset_scale)
    base_bias = np.asarray(cfg.semantic_bias or [0.0] * cfg.num_classes, np.float32)
    sems0 = [_semantic(t, base_bias) for t in cache]
    total = len(taus) + 2 * len(scales) + 4 + (2 if bn_paths else 0)
    with bar("tune: sweep", total * len(cache)) as b:

        from orchard_yield.nn.postprocess import min_cluster_sizes

        memo: dict[int, tuple[list, list[dict]]] = {}

        def sizes_of(sems):  # the minimum sizes depend on the semantics only: once per prediction
            if id(sems) not in memo:
                memo[id(sems)] = (sems, [min_cluster_sizes(sem, t.vox_xyz, pp) for t, sem in zip(cache, sems)])
            return memo[id(sems)][1]

        def things(sems, s, trunk_s=None):
            r = []
            for t, sem, sz in zip(cache, sems, sizes_of(sems)):
                r.append(_things(t, sem, sz, s, pp, trunk_s))
                b.advance()
            return r

        def trees(sems, s):
            r = []
            for t, sem, sz in zip(cache, sems, sizes_of(sems)):
                r.append(_trees(t, sem, sz, s, pp))
                b.advance()
            return r

        res.before = _metrics_pct(_score(cache, sems0, things(sems0, pp.inst_offset_scale, pp.trunk_offset_scale),
                                         trees(sems0, pp.tree_offset_scale)))  # fmt: skip
        if bn_paths:
            from orchard_yield.training.train import recalibrate_batchnorm

            recalibrate_batchnorm(model, cfg, bn_paths, device)
            model.eval()
            cache = _prepare(model, cfg, tiles, device)
            sems0 = [_semantic(t, base_bias) for t in cache]
            res.recalibrated = _metrics_pct(_score(cache, sems0, things(sems0, pp.inst_offset_scale, pp.trunk_offset_scale),
                                                   trees(sems0, pp.tree_offset_scale)))  # fmt: skip
        best = None
        for tau in taus:
            sems = [_semantic(t, -tau * logw) for t in cache]
            miou = 100 * _score(cache, sems).miou
            b.advance(len(cache))
            res.sweep.append({"step": "tau", "value": tau, "score": miou, "metric": "mIoU"})
            if best is None or miou > best[0] + 1e-9:
                best = (miou, tau, sems)
        _, res.tau, sems = best
        best_f = best_t = None
        for s in scales:
            m = _score(cache, sems, insts=things(sems, s))
            fruit, trunk = 100 * m.pq_class["apple"], 100 * m.pq_class["trunk"]
            res.sweep.append({"step": "inst_offset_scale", "value": s, "score": fruit, "metric": "PQ fruit"})
            res.sweep.append({"step": "trunk_offset_scale", "value": s, "score": trunk, "metric": "PQ trunk"})
            if best_f is None or fruit > best_f[0] + 1e-9:
                best_f = (fruit, s)
            if best_t is None or trunk > best_t[0] + 1e-9:
                best_t = (trunk, s)
        res.inst_offset_scale, res.trunk_offset_scale = best_f[1], best_t[1]
        best = None
        for s in scales:
            score = 100 * _score(cache, sems, trees=trees(sems, s)).pq_tree
            res.sweep.append({"step": "tree_offset_scale", "value": s, "score": score, "metric": "PQ_T"})
            if best is None or score > best[0] + 1e-9:
                best = (score, s)
        res.tree_offset_scale = best[1]
        res.after = _metrics_pct(_score(cache, sems, things(sems, res.inst_offset_scale, res.trunk_offset_scale),
                                        trees(sems, res.tree_offset_scale)))  # fmt: skip
    new_pp = pp.model_copy(update={"inst_offset_scale": res.inst_offset_scale,
                                   "trunk_offset_scale": res.trunk_offset_scale,
                                   "tree_offset_scale": res.tree_offset_scale})  # fmt: skip
    bias = tuple(float(x) for x in -res.tau * logw) if res.tau else None
    new_cfg = cfg.model_copy(update={"semantic_bias": bias, "postprocess": new_pp})
    # the sweep scores the network's own voxel clustering; the file is scored as it is used, through
    # predict_tile (apple logit offset and point-level fruit instances included)
    res.after_sweep, res.after = res.after, _inference_metrics(model, new_cfg, tiles, device)
    extra = dict(meta["extra"])
    extra["tuned"] = {"from": src.name, "split": split, "tiles": len(cache), "tau": res.tau,
                      "inst_offset_scale": res.inst_offset_scale, "trunk_offset_scale": res.trunk_offset_scale,
                      "tree_offset_scale": res.tree_offset_scale,
                      "bn_tiles": len(bn_paths), "sweep": res.sweep, "before": res.before,
                      "recalibrated": res.recalibrated, "after_sweep": res.after_sweep, "after": res.after}  # fmt: skip
    save_model(out, model, new_cfg, extra=extra)
    if bn_paths:
        info(f"BatchNorm statistics from {len(bn_paths)} training tiles: mIoU {res.before['miou']:.1f} → "
             f"{res.recalibrated['miou']:.1f}, PQ_T {res.before['pq_tree']:.1f} → {res.recalibrated['pq_tree']:.1f}")
    info(f"tuned on {len(cache)} {split} tiles: tau {res.tau}, fruit/trunk offset scale {res.inst_offset_scale}/"
         f"{res.trunk_offset_scale}, "
         f"tree offset scale {res.tree_offset_scale}; mIoU {res.before['miou']:.1f} → {res.after['miou']:.1f}, "
         f"PQ {res.before['pq']:.1f} → {res.after['pq']:.1f}, PQ_T {res.before['pq_tree']:.1f} → "
         f"{res.after['pq_tree']:.1f}; wrote {out}")  # fmt: skip
    return res
