"""Save/load HAPT3D checkpoints and predict one tile: per-point classes, confidences, instances, trees."""

from __future__ import annotations

import os
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

from orchard_yield.errors import InputError
from orchard_yield.labels import APPLE, CLASS_NAMES, TRUNK
from orchard_yield.nn.config import ModelConfig
from orchard_yield.nn.model import HAPT3D
from orchard_yield.nn.postprocess import cluster_instances, refine_fruit_instances
from orchard_yield.nn.preprocess import prepare_tile
from orchard_yield.nn.sparse import compute_dtype, tile_batchnorm
from orchard_yield.runtime.files import atomic_path

_PROBE: dict[str, torch.dtype | None] = {}


def _compute_dtype(precision: str, device: str | torch.device) -> torch.dtype | None:
    """None (float32) or bfloat16; "auto" times one gather-GEMM in both on this device (cached)."""
    if precision == "float32":
        return None
    if precision == "bfloat16":
        return torch.bfloat16
    if precision != "auto":
        raise InputError(f"unknown precision {precision!r}", "use float32, bfloat16 or auto")
    key = str(device)
    if key not in _PROBE:
        _PROBE[key] = _probe_bfloat16(device)
    return _PROBE[key]


def _probe_bfloat16(device: str | torch.device) -> torch.dtype | None:
    from orchard_yield.nn.sparse import gather_mm

    g = torch.Generator().manual_seed(0)
    n, k, c = 8_000, 27, 96
    table = torch.randint(0, n + 1, (n, k), generator=g, dtype=torch.int32).to(device)
    x = torch.randn(n, c, generator=g).to(device)
    w = torch.randn(k * c, c, generator=g).to(device)
    best = {}
    for dt in (torch.float32, torch.bfloat16):
        xs, ws = x.to(dt), w.to(dt)
        gather_mm(xs, table, ws)
        t = time.perf_counter()
        for _ in range(2):
            gather_mm(xs, table, ws)
        if str(device).startswith("cuda"):
            torch.cuda.synchronize()
        best[dt] = time.perf_counter() - t
    return torch.bfloat16 if best[torch.bfloat16] < 0.8 * best[torch.float32] else None


FORMAT = "orchard-yield-hapt3d"
FORMAT_VERSION = 1




def colourless_model_path() -> Path:
    """Where the packaged colourless model (geometry + intensity input) lives, when it is shipped:
    ``orchard_yield/models/colourless.pt``."""
    return Path(__file__).resolve().parents[1] / "models" / "colourless.pt"


def _plain(v: Any) -> Any:
    """Numpy scalars/arrays and paths -> plain Python, so ``torch.load(weights_only=True)`` accepts them."""
    if isinstance(v, dict):
        return {str(k): _plain(x) for k, x in v.items()}
    if isinstance(v, list | tuple):
        return [_plain(x) for x in v]
    if isinstance(v, np.generic):
        return v.item()
    if isinstance(v, np.ndarray):
        return v.tolist()
    if isinstance(v, Path):
        return str(v)
    return v


def save_model(path: str | os.PathLike, model: HAPT3D, cfg: ModelConfig, extra: dict | None = None) -> None:
    """Atomically write a checkpoint dict loadable with ``torch.load(weights_only=True)``. ``extra`` must hold
    plain Python values (numbers, strings, lists, dicts) or tensors."""
    state = {k: v.detach().cpu().clone() for k, v in model.state_dict().items()}
    obj = {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "config": cfg.model_dump(mode="json"),
        "state_dict": state,
        "classes": list(CLASS_NAMES),
        "extra": _plain(dict(extra or {})),
    }
    with atomic_path(path, suffix=".pt") as tmp:
        torch.save(obj, tmp)


def load_model(
    path: str | os.PathLike, device: str | torch.device = "cpu"
) -> tuple[HAPT3D, ModelConfig, dict]:
    """(model in eval mode on ``device``, its config, meta {"extra", "format_version", "path"}).

    Raises InputError (one line) for a missing, truncated, foreign or wrong-classes file."""
    p = Path(path)
    if not p.is_file():
        raise InputError(
            f"model file {p} does not exist", "train one with `orchard-yield train` or pass --model"
        )
    if str(device).startswith("cuda") and not torch.cuda.is_available():
        raise InputError(f"device {device} requested but CUDA is not available", "use --device cpu")
    try:
        obj = torch.load(p, map_location=device, weights_only=True)
    except Exception as e:  # torch.load raises many types for foreign files (IndexError for plain text)
        reason = str(e).splitlines()[0][:120] if str(e) else type(e).__name__
        raise InputError(f"model file {p} is truncated or not a torch checkpoint ({reason})") from None
    if not isinstance(obj, dict) or obj.get("format") != FORMAT:
        raise InputError(
            f"{p} is not an orchard-yield HAPT3D model", "pass a file written by `orchard-yield train`"
        )
    if int(obj.get("format_version", 0)) > FORMAT_VERSION:
        raise InputError(
            f"{p} has model format version {obj.get('format_version')}, this program reads <= {FORMAT_VERSION}",
            "upgrade orchard-yield",
        )
    classes = tuple(obj.get("classes", ()))
    if classes != tuple(CLASS_NAMES):
        raise InputError(f"{p} predicts classes {list(classes)}, expected {list(CLASS_NAMES)}")
    try:
        cfg = ModelConfig.model_validate(obj["config"])
        model = HAPT3D(cfg)
        model.load_state_dict(obj["state_dict"])
    except Exception as e:  # pydantic ValidationError, missing/unexpected/mis-shaped tensors
        raise InputError(
            f"{p} has an inconsistent config or weights: {str(e).splitlines()[0][:160]}"
        ) from None
    model.to(device).eval()
    meta = {"extra": obj.get("extra", {}), "format_version": obj["format_version"], "path": str(p)}
    return model, cfg, meta


def _class_probabilities(cfg: ModelConfig, out: dict[str, torch.Tensor]) -> torch.Tensor:
    """Per-voxel softmax of the network's semantic logits, corrected (semantic bias, apple logit offset)."""
    logits = out["semantic_logits"].float()
    if cfg.semantic_bias is not None:
        logits = logits + torch.tensor(cfg.semantic_bias, dtype=logits.dtype, device=logits.device)
    if cfg.postprocess.apple_logit_offset:
        logits[:, APPLE] += cfg.postprocess.apple_logit_offset
    return torch.softmax(logits, 1)


def _view_averaged(model, cfg, batch, prob0, out0, xyz_local, rgb, intensity, views: int, device):
    """(class probabilities, tree offsets, instance offsets) of the base voxels averaged with ``views - 1``
    copies of the tile turned about the vertical through the base normalisation centre (the copies' own
    centre and scale are then the same): each copy's voxel outputs go to its points (offsets turned back
    into the base frame), and every base voxel takes the mean over its points."""
    inv0 = batch.inverse.to(prob0.device).long()
    heads = ("tree_offsets", "inst_offsets")
    acc = [prob0[inv0]] + [out0[h].float()[inv0] for h in heads]  # indexing copies
    c = batch.centre
    rel = np.asarray(xyz_local, np.float64) - c
    for v in range(1, views):
        a = 2.0 * np.pi * v / views
        rot = np.array([[np.cos(a), -np.sin(a), 0.0], [np.sin(a), np.cos(a), 0.0], [0.0, 0.0, 1.0]])
        xyz_v = rel @ rot.T + c
        bv = prepare_tile(xyz_v, rgb, cfg, ground_z=batch.ground_z, intensity=intensity).to(device)
        ov = model(bv)
        iv = bv.inverse.long()
        back = torch.as_tensor(rot, dtype=torch.float32, device=prob0.device)  # o_base = o_v @ R (R^T o_v)
        acc[0] += _class_probabilities(cfg, ov)[iv]
        for k, h in enumerate(heads, start=1):
            acc[k] += (ov[h].float() @ back)[iv]
    cnt = torch.bincount(inv0, minlength=len(prob0)).to(torch.float32)[:, None] * views  # points per voxel
    return tuple(torch.zeros((len(prob0), t.shape[1]), dtype=t.dtype, device=t.device).index_add_(0, inv0, t) / cnt
                 for t in acc)  # fmt: skip


def predict_tile(
    model: HAPT3D,
    cfg: ModelConfig,
    xyz_local: np.ndarray,
    rgb: np.ndarray | None,
    device: str | torch.device = "cpu",
    ground_z: float | None = None,
    timings: dict[str, Any] | None = None,
    precision: str = "float32",
    intensity: np.ndarray | None = None,
    views: int = 1,
) -> dict[str, np.ndarray]:
    """Per ORIGINAL point: ``semantic`` int32 (1..5), ``confidence`` float32 (softmax max), ``instance``
    int32 (fruit/trunk id, 0 none), ``tree`` int32 (tree id, 0 none), ``tree_embed``/``inst_embed`` float32
    (N, 3) in normalised units (the embeddings that were clustered: p + s*o, s from ``cfg.postprocess``). If given, ``timings`` receives seconds per phase (voxelize, network,
    clustering) and n_voxels, min_sizes, centre, scale, precision. ``precision``: "float32" (default),
    "bfloat16" (convolutions in bfloat16: 2-5x faster on AMX CPUs; check the metrics first) or "auto"
    (whichever a quick probe on this machine finds faster). ``rgb`` (N, 3) feeds 'rgb' models and
    ``intensity`` (N,) 'geometry+intensity' models (``cfg.input_features``); the other is ignored. ``views`` > 1
    averages the class probabilities over that many copies of the tile turned about the vertical through its
    centre (360°/views apart), and the offsets turned back with them: test-time augmentation; the instances
    are clustered once, on the averaged embeddings. A half or quarter turn maps the voxel grid (its origin
    is that centre) onto itself: 2 and 4 views differ in orientation only, which the network is not
    invariant to; other counts also voxelise each copy differently."""
    if isinstance(views, bool) or not isinstance(views, int | np.integer) or views < 1:
        raise InputError(f"views must be a whole number ≥ 1, got {views!r}")
    t0 = time.perf_counter()
    batch = prepare_tile(xyz_local, rgb, cfg, ground_z=ground_z, intensity=intensity)
    t1 = time.perf_counter()
    model.eval()
    dt = _compute_dtype(precision, device)
    with torch.inference_mode(), compute_dtype(dt), tile_batchnorm(cfg.batchnorm):
        out = model(batch.to(device))
        prob = _class_probabilities(cfg, out)
        if views > 1:
            prob, tree_off, inst_off = _view_averaged(model, cfg, batch, prob, out, xyz_local, rgb, intensity,
                                                      views, device)  # fmt: skip
            out = {**out, "tree_offsets": tree_off, "inst_offsets": inst_off}
        conf, cls = prob[:, 1:].max(1)  # void is not a prediction
        sem_v = (cls + 1).to(torch.int32).cpu().numpy()
        conf_v = conf.cpu().numpy().astype(np.float32)
        pp = cfg.postprocess
        pos = batch.positions.to(device=out["tree_offsets"].device, dtype=out["tree_offsets"].dtype)
        te = (pos + pp.tree_offset_scale * out["tree_offsets"]).float().cpu().numpy()
        s_inst = torch.full((len(pos), 1), pp.inst_offset_scale, dtype=pos.dtype, device=pos.device)
        if pp.trunk_offset_scale is not None:
            s_inst[(cls + 1) == TRUNK] = pp.trunk_offset_scale
        ie = (pos + s_inst * out["inst_offsets"]).float().cpu().numpy()
        if str(device).startswith("cuda"):
            torch.cuda.synchronize()
    t2 = time.perf_counter()
    vox_xyz = batch.positions.numpy().astype(np.float64) * batch.scale + batch.centre
    inst_v, tree_v, info = cluster_instances(sem_v, ie, te, vox_xyz, cfg.postprocess)
    inv = batch.inverse.numpy()
    inst_p = refine_fruit_instances(xyz_local, sem_v[inv], inst_v[inv], cfg.postprocess)
    t3 = time.perf_counter()
    if timings is not None:
        timings.update(
            voxelize=t1 - t0, network=t2 - t1, clustering=t3 - t2, n_voxels=batch.n_voxels,
            min_sizes=info["min_sizes"], centre=batch.centre.tolist(), scale=batch.scale,
            precision="bfloat16" if dt == torch.bfloat16 else "float32",
        )  # fmt: skip
    return {
        "semantic": sem_v[inv],
        "confidence": conf_v[inv],
        "instance": inst_p,
        "tree": tree_v[inv],
        "tree_embed": te[inv],
        "inst_embed": ie[inv],
    }
