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
    from orchard_yield.nn.sparse import tile_batchnorm
    from orchard_yield.runtime.progress import bar

    cache = []
    with bar("tune: network", len(tiles)) as b:
        for _, path in tiles:
            gt = read_tile(path)
            f = gt.fields
            batch = prepare_tile(gt.xyz, gt.colors, cfg, intensity=f.get("intensity"))
            with torch.inference_mode(), tile_batchnorm(cfg.batchnorm):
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
    batchnorm: str | None = None,
) -> TuneResult:
    """Choose tau, the instance and the tree offset scale on ``split`` and write the tuned model to
    ``out_path`` (the weights are unchanged; the sweep is recorded in the file's ``extra``).
    ``batchnorm`` ("running", "tile" or "tile-encoder", ModelConfig.batchnorm) sets the BatchNorm statistics the tuned
    model uses at inference; the sweep (and its "before") runs with them. None keeps the model's."""
    from orchard_yield.io.hops import list_tiles
    from orchard_yield.nn import resolve
    from orchard_yield.nn.inference import load_model
    from orchard_yield.runtime.progress import bar

    src = resolve.model_path(model_path)
    device = resolve.device(device)
    out = Path(out_path)
    if out.resolve() == src.resolve():
        raise InputError(f"--out {out} is the input model", "write the tuned model to a new file")
    if not taus or not scales or min(taus) < 0 or min(scales) < 0:
        raise InputError("the tau and scale grids must be non-empty and non-negative")
    from orchard_yield.nn.config import BATCHNORM_MODES

    if batchnorm is not None and batchnorm not in BATCHNORM_MODES:
        raise InputError(f"--batchnorm must be one of {', '.join(BATCHNORM_MODES)} (got '{batchnorm}')")
    model, cfg, meta = load_model(src, device=device)
    if batchnorm is not None:
        cfg = cfg.model_copy(update={"batchnorm": batchnorm})
    logw = _log_class_weights(meta, cfg, taus, src)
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
    total = len(taus) + 2 * len(scales) + 4 + (2 if bn_paths else 0)
    with bar("tune: sweep", total * len(cache)) as b:
        sc = _Scorer(cache, pp, b)
        res.before = sc.metrics([_semantic(t, base_bias) for t in cache], pp.inst_offset_scale,
                                pp.trunk_offset_scale, pp.tree_offset_scale)  # fmt: skip
        if bn_paths:
            from orchard_yield.training.train import recalibrate_batchnorm

            recalibrate_batchnorm(model, cfg, bn_paths, device)
            model.eval()
            sc = _Scorer(_prepare(model, cfg, tiles, device), pp, b)
            res.recalibrated = sc.metrics([_semantic(t, base_bias) for t in sc.cache], pp.inst_offset_scale,
                                          pp.trunk_offset_scale, pp.tree_offset_scale)  # fmt: skip
        sems = _pick_tau(sc, taus, logw, res)
        _pick_scales(sc, sems, scales, res)
        res.after = sc.metrics(sems, res.inst_offset_scale, res.trunk_offset_scale, res.tree_offset_scale)
    _save_tuned(model, cfg, meta, src, out, split, len(sc.cache), logw, bn_paths, tiles, device, res)
    return res


def _log_class_weights(meta: dict, cfg, taus, src: Path) -> np.ndarray:
    """log of the training's class weights (the prior the correction undoes); all 1 when unrecorded."""
    weights = meta["extra"].get("class_weights")
    if weights is None or len(weights) != cfg.num_classes:
        if any(t != 0 for t in taus):
            raise InputError(f"{src} records no class weights, so the prior correction is unknown",
                             "pass --tau 0 to tune only the offset scales")  # fmt: skip
        weights = [1.0] * cfg.num_classes
    return np.log(np.asarray(weights, dtype=np.float64)).astype(np.float32)


class _Scorer:
    """Clusters and scores the prepared tiles for a semantic prediction and offset scales."""

    def __init__(self, cache: list, pp, bar) -> None:
        self.cache, self.pp, self.bar = cache, pp, bar
        self._memo: dict[int, tuple[list, list[dict]]] = {}

    def sizes_of(self, sems):  # the minimum sizes depend on the semantics only: once per prediction
        from orchard_yield.nn.postprocess import min_cluster_sizes

        if id(sems) not in self._memo:
            self._memo[id(sems)] = (sems, [min_cluster_sizes(sem, t.vox_xyz, self.pp)
                                           for t, sem in zip(self.cache, sems)])  # fmt: skip
        return self._memo[id(sems)][1]

    def things(self, sems, s, trunk_s=None):
        r = []
        for t, sem, sz in zip(self.cache, sems, self.sizes_of(sems)):
            r.append(_things(t, sem, sz, s, self.pp, trunk_s))
            self.bar.advance()
        return r

    def trees(self, sems, s):
        r = []
        for t, sem, sz in zip(self.cache, sems, self.sizes_of(sems)):
            r.append(_trees(t, sem, sz, s, self.pp))
            self.bar.advance()
        return r

    def metrics(self, sems, inst_s, trunk_s, tree_s) -> dict:
        return _metrics_pct(_score(self.cache, sems, self.things(sems, inst_s, trunk_s), self.trees(sems, tree_s)))


def _pick_tau(sc: _Scorer, taus, logw: np.ndarray, res: TuneResult) -> list:
    """The prior-correction strength with the best mIoU; returns its semantic predictions."""
    best = None
    for tau in taus:
        sems = [_semantic(t, -tau * logw) for t in sc.cache]
        miou = 100 * _score(sc.cache, sems).miou
        sc.bar.advance(len(sc.cache))
        res.sweep.append({"step": "tau", "value": tau, "score": miou, "metric": "mIoU"})
        if best is None or miou > best[0] + 1e-9:
            best = (miou, tau, sems)
    _, res.tau, sems = best
    return sems


def _pick_scales(sc: _Scorer, sems, scales, res: TuneResult) -> None:
    """Fruit and trunk offset scales by their PQ, then the tree offset scale by PQ_T."""
    best_f = best_t = None
    for s in scales:
        m = _score(sc.cache, sems, insts=sc.things(sems, s))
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
        score = 100 * _score(sc.cache, sems, trees=sc.trees(sems, s)).pq_tree
        res.sweep.append({"step": "tree_offset_scale", "value": s, "score": score, "metric": "PQ_T"})
        if best is None or score > best[0] + 1e-9:
            best = (score, s)
    res.tree_offset_scale = best[1]


def _save_tuned(model, cfg, meta, src: Path, out: Path, split: str, n_tiles: int, logw, bn_paths, tiles, device,
                res: TuneResult) -> None:  # fmt: skip
    from orchard_yield.nn.inference import save_model
    from orchard_yield.runtime.progress import info

    pp = cfg.postprocess
    new_pp = pp.model_copy(update={"inst_offset_scale": res.inst_offset_scale,
                                   "trunk_offset_scale": res.trunk_offset_scale,
                                   "tree_offset_scale": res.tree_offset_scale})  # fmt: skip
    bias = tuple(float(x) for x in -res.tau * logw) if res.tau else None
    new_cfg = cfg.model_copy(update={"semantic_bias": bias, "postprocess": new_pp})
    # the sweep scores the network's own voxel clustering; the file is scored as it is used, through
    # predict_tile (apple logit offset and point-level fruit instances included)
    res.after_sweep, res.after = res.after, _inference_metrics(model, new_cfg, tiles, device)
    extra = dict(meta["extra"])
    extra["tuned"] = {"from": src.name, "split": split, "tiles": n_tiles, "tau": res.tau,
                      "inst_offset_scale": res.inst_offset_scale, "trunk_offset_scale": res.trunk_offset_scale,
                      "tree_offset_scale": res.tree_offset_scale,
                      "bn_tiles": len(bn_paths), "batchnorm": cfg.batchnorm, "sweep": res.sweep, "before": res.before,
                      "recalibrated": res.recalibrated, "after_sweep": res.after_sweep, "after": res.after}  # fmt: skip
    save_model(out, model, new_cfg, extra=extra)
    if bn_paths:
        info(f"BatchNorm statistics from {len(bn_paths)} training tiles: mIoU {res.before['miou']:.1f} → "
             f"{res.recalibrated['miou']:.1f}, PQ_T {res.before['pq_tree']:.1f} → {res.recalibrated['pq_tree']:.1f}")
    info(f"tuned on {n_tiles} {split} tiles: tau {res.tau}, fruit/trunk offset scale {res.inst_offset_scale}/"
         f"{res.trunk_offset_scale}, "
         f"tree offset scale {res.tree_offset_scale}; mIoU {res.before['miou']:.1f} → {res.after['miou']:.1f}, "
         f"PQ {res.before['pq']:.1f} → {res.after['pq']:.1f}, PQ_T {res.before['pq_tree']:.1f} → "
         f"{res.after['pq_tree']:.1f}; wrote {out}")  # fmt: skip
