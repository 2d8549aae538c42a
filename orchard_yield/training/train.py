"""Training of HAPT3D on a HOPS-layout data root: seeded, resumable, checkpointed every epoch.

The run folder holds ``config.yaml`` (the resolved config), ``last.pt`` (full training state, written
atomically every epoch), ``best.pt`` (the model with the best validation mPQ, in the inference format
of :func:`orchard_yield.nn.inference.save_model`) and ``metrics.csv`` (one row per epoch).

Determinism: the model is initialised from ``torch.manual_seed(seed)``; the tile order of epoch ``e``
and the augmentation of its step ``s`` come from generators seeded with ``(seed, e)`` and
``(seed, e, s)``, so resuming from the checkpoint after epoch ``e`` replays exactly what an
uninterrupted run would do. The torch RNG state is stored and restored as well."""

from __future__ import annotations

import csv
import io
import math
import os
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError

from orchard_yield.cloud import PointCloud
from orchard_yield.errors import InputError, ProcessingError
from orchard_yield.labels import NUM_CLASSES
from orchard_yield.nn.config import ModelConfig
from orchard_yield.runtime.files import atomic_path, atomic_write_text
from orchard_yield.training.augment import AugmentConfig, augment_tile
from orchard_yield.training.metrics import SplitMetrics

CHECKPOINT_VERSION = 1


class OptimizerConfig(BaseModel):
    model_config = ConfigDict(extra="forbid")

    name: Literal["adamw"] = "adamw"
    lr: float = Field(5e-3, gt=0)
    weight_decay: float = Field(0.01, ge=0)
    betas: tuple[float, float] = (0.9, 0.999)
    grad_clip: float | None = Field(None, gt=0, description="clip the gradient norm; none in the reference")


class SchedulerConfig(BaseModel):
    model_config = ConfigDict(extra="forbid")

    name: Literal["exponential"] = "exponential"
    gamma: float = Field(0.99, gt=0, le=1, description="lr factor per epoch")


class LossConfig(BaseModel):
    model_config = ConfigDict(extra="forbid")

    class_weights: Literal["auto"] | list[float] = Field(
        "auto", description="'auto': w_k = total / count_k over the training set; or 6 numbers (void first)"
    )


class DataConfig(BaseModel):
    model_config = ConfigDict(extra="forbid")

    train_sensors: list[str] | None = None
    val_sensors: list[str] | None = None
    max_train_tiles: int | None = Field(None, ge=1)
    max_val_tiles: int | None = Field(None, ge=1)
    max_points: int | None = Field(
        None, ge=100, description="randomly subsample larger tiles to this many points before augmenting"
    )
    cache_tiles: bool = Field(True, description="keep the training tiles in memory between epochs")


class TrainConfig(BaseModel):
    """A training recipe (``configs/train/*.yaml``); unknown keys are rejected."""

    model_config = ConfigDict(extra="forbid")

    seed: int = Field(0, ge=0)
    epochs: int = Field(500, ge=1)
    batch_size: Literal[1] = Field(1, description="whole tiles, one per step (the reference)")
    threads: int | None = Field(None, ge=1, description="torch threads; default torch's choice")
    device: Literal["auto", "cpu", "cuda"] = "auto"
    deterministic: bool = True
    validate_every: int = Field(1, ge=1, description="epochs between validations")
    bn_recalibration_tiles: int = Field(
        0, ge=0, description="before each validation, recompute the BatchNorm running statistics over this "
        "many whole training tiles (batch 1 and mixed sensors leave them noisy); does not change the steps")
    init: str | None = Field(
        None, description="start from the weights of this model file ('default': the shipped model); "
        "its architecture must match 'model'. Optimiser and schedule start fresh (fine-tuning)")
    model: ModelConfig = ModelConfig()
    optimizer: OptimizerConfig = OptimizerConfig()
    scheduler: SchedulerConfig = SchedulerConfig()
    loss: LossConfig = LossConfig()
    augment: AugmentConfig = AugmentConfig()
    data: DataConfig = DataConfig()


def _first_error(e: ValidationError) -> str:
    err = e.errors()[0]
    where = ".".join(str(x) for x in err["loc"]) or "(top level)"
    if err["type"] == "extra_forbidden":
        return f"unknown key '{where}'"
    return f"'{where}': {err['msg']}"


def load_train_config(path: str | os.PathLike, **overrides) -> TrainConfig:
    """Read a training recipe from YAML (overrides use dotted keys, e.g. ``{"model.skip_scheme": "B"}``).
    A recipe may start from another with ``extends: PATH`` (relative to the file) and give only what
    differs: mappings merge key by key, other values replace (runtime.yamlfiles.read_yaml_extending)."""
    from orchard_yield.runtime.yamlfiles import read_yaml_extending

    p = Path(path)
    data, _ = read_yaml_extending(p, "training config", "pass a file such as configs/train/cpu_short.yaml")
    for key, value in overrides.items():
        if value is None:
            continue
        node = data
        *parents, leaf = key.split(".")
        for k in parents:
            if node.get(k) is None:
                node[k] = {}
            node = node[k]
            if not isinstance(node, dict):
                raise InputError(f"training config {p}: '{k}' must be a mapping")
        node[leaf] = value
    try:
        return TrainConfig.model_validate(data)
    except ValidationError as e:
        raise InputError(f"training config {p}: {_first_error(e)}", "see configs/train/reference.yaml") from None


# ----------------------------------------------------------------------------- data


@dataclass
class TrainData:
    train: list[tuple[str, Path]]
    val: list[tuple[str, Path]]


def find_data(root: str | os.PathLike, cfg: TrainConfig) -> TrainData:
    """Training and validation tiles of a HOPS-layout root (validation optional, with a warning)."""
    from orchard_yield.io.hops import list_tiles
    from orchard_yield.runtime.progress import warn

    root = Path(root)
    train = list_tiles(root, "train", cfg.data.train_sensors)
    if cfg.data.max_train_tiles:
        train = train[: cfg.data.max_train_tiles]
    val: list[tuple[str, Path]] = []
    if (root / "val").is_dir():
        try:
            val = list_tiles(root, "val", cfg.data.val_sensors)
        except InputError:
            val = []
    if not val:
        warn(f"{root} has no val tiles; best.pt is chosen by the lowest training loss")
    if cfg.data.max_val_tiles:
        val = val[: cfg.data.max_val_tiles]
    return TrainData(train, val)


def load_tile(path: Path, max_points: int | None, seed: int) -> PointCloud:
    """A training tile, subsampled (seeded by the file name) when it has more than ``max_points``."""
    from orchard_yield.io.hops import read_tile
    from orchard_yield.runtime.files import hash_bytes

    c = read_tile(path)
    if len(c) == 0:
        raise InputError(f"training tile {path} has no points")
    if max_points and len(c) > max_points:
        key = int(hash_bytes(f"{seed}:{path.name}".encode())[:8], 16)
        idx = np.sort(np.random.default_rng(key).choice(len(c), max_points, replace=False))
        c = c.subset(idx)
    return c


def class_weights(tiles: list[PointCloud]) -> np.ndarray:
    """``w_k = total / count_k`` over the labelled (non-void) training points; void and absent classes 1."""
    from orchard_yield.nn.losses import class_weights_from_counts

    counts = np.zeros(NUM_CLASSES, dtype=np.int64)
    for c in tiles:
        counts += np.bincount(c.fields["semantic"], minlength=NUM_CLASSES)[:NUM_CLASSES]
    if counts[1:].sum() == 0:
        raise InputError("the training tiles hold no labelled (non-void) points", "check the semantic field")
    return class_weights_from_counts(counts)


# ----------------------------------------------------------------------------- checkpoints


def _rng_state() -> dict:
    import torch

    return {"torch": torch.get_rng_state()}


def save_checkpoint(path: Path, state: dict) -> None:
    """``torch.save`` into a temporary file renamed over ``path`` (never a half-written checkpoint)."""
    import torch

    with atomic_path(path, suffix=".pt") as tmp:
        torch.save(state, tmp)


def load_checkpoint(path: Path) -> dict:
    import torch

    try:
        return torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # noqa: BLE001 -- any unpickling failure means the same thing to the user
        raise InputError(f"checkpoint {path} cannot be read ({type(e).__name__})", "start without --resume") from None


METRIC_COLUMNS = [
    "epoch", "lr", "loss", "loss_semantic", "loss_tree", "loss_instance", "seconds", "s_per_it",
    "val_miou", "val_pq", "val_pq_tree", "val_mpq", "best",
]


def _csv_text(rows: list[dict]) -> str:
    buf = io.StringIO()
    w = csv.DictWriter(buf, METRIC_COLUMNS, lineterminator="\n", extrasaction="ignore")
    w.writeheader()
    for r in rows:
        w.writerow({k: (f"{v:.6g}" if isinstance(v, float) else v) for k, v in r.items()})
    return buf.getvalue()


# ----------------------------------------------------------------------------- training


@dataclass
class TrainResult:
    run_dir: Path
    epochs_done: int
    best_epoch: int | None
    best_mpq: float | None
    history: list[dict]
    class_weights: list[float]


def _device(cfg: TrainConfig):
    import torch

    from orchard_yield.nn.resolve import device

    return torch.device(device(cfg.device))


def _seed_all(seed: int, deterministic: bool, device) -> None:
    import random

    import torch

    random.seed(seed)
    torch.manual_seed(seed)
    if deterministic and device.type == "cuda":
        # Only on CUDA: the CPU kernels used here are deterministic already, and the switch imports
        # torch._inductor (~10 s). warn_only: float index_add_ has no deterministic CUDA kernel.
        torch.use_deterministic_algorithms(True, warn_only=True)
        torch.backends.cudnn.benchmark = False


def _resumable(cfg: dict) -> dict:
    """The parts of a config that must not change on --resume (epochs, threads, device and the BatchNorm
    recalibration may: none of them changes the optimisation steps)."""
    return {k: v for k, v in cfg.items() if k not in ("epochs", "threads", "device", "bn_recalibration_tiles")}


def init_from(model, cfg: TrainConfig) -> None:
    """Load the weights of ``cfg.init`` (a model file) into ``model``; the architectures must match."""
    from orchard_yield.nn.inference import load_model
    from orchard_yield.nn.resolve import model_path

    path = model_path(None if cfg.init == "default" else cfg.init)
    src, src_cfg, _ = load_model(path)
    keys = ("width", "skip_scheme", "stem_kernel", "init_dim", "planes", "in_channels", "num_classes")
    diff = [k for k in keys if getattr(src_cfg, k) != getattr(cfg.model, k)]
    if diff:
        raise InputError(f"init: {path} has a different architecture ({', '.join(diff)})",
                         f"set model.{diff[0]} to {getattr(src_cfg, diff[0])!r} or train from scratch")
    model.load_state_dict(src.state_dict())


def train_step(model, optimizer, cloud: PointCloud, cfg: TrainConfig, weights, device) -> dict[str, float]:
    """One optimisation step on one (augmented) tile; returns the loss parts."""
    import torch

    from orchard_yield.nn.losses import hapt3d_loss
    from orchard_yield.nn.preprocess import prepare_tile

    f = cloud.fields
    batch = prepare_tile(cloud.xyz, cloud.colors, cfg.model, intensity=f.get("intensity"),
                         labels={"semantic": f["semantic"], "instance": f["instance"], "tree": f["tree"]})
    if device.type != "cpu":
        batch = batch.to(device)
    out = model(batch)
    loss, parts = hapt3d_loss(out, batch, weights, var_inst=cfg.model.var_inst, var_tree=cfg.model.var_tree,
                              var_trunk=cfg.model.var_trunk)
    if not torch.isfinite(loss):
        raise ProcessingError("the training loss became NaN/inf", "lower optimizer.lr or check the input colours")
    optimizer.zero_grad(set_to_none=True)
    loss.backward()
    if cfg.optimizer.grad_clip:
        torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.optimizer.grad_clip)
    optimizer.step()
    return {"loss": float(loss.detach()), "loss_semantic": parts["semantic"], "loss_tree": parts["tree"],
            "loss_instance": parts["instance"]}


def recalibration_tiles(train: list[tuple[str, Path]], n: int) -> list[Path]:
    """``n`` training tiles spread evenly over the sorted list (every sensor folder gets its share)."""
    if n <= 0 or not train:
        return []
    idx = np.unique(np.linspace(0, len(train) - 1, min(n, len(train))).round().astype(int))
    return [train[i][1] for i in idx]


def recalibrate_batchnorm(model, model_cfg: ModelConfig, paths: list[Path], device) -> None:
    """Recompute every BatchNorm layer's running mean and variance as the plain average over whole
    ``paths`` tiles (forward passes in train mode, no gradients); the weights are not touched.

    With batch 1 the exponential running averages follow the last few tiles, so a model validated
    right after a run of UAV tiles sees the wrong statistics on TLS (measured: val mIoU 66.4 -> 78.6)."""
    import torch

    from orchard_yield.io.hops import read_tile
    from orchard_yield.nn.preprocess import prepare_tile

    bns = [m for m in model.modules() if isinstance(m, torch.nn.modules.batchnorm._BatchNorm)]
    if not paths or not bns:
        return
    was_training = model.training
    momenta = [b.momentum for b in bns]
    for b in bns:
        b.reset_running_stats()
        b.momentum = None  # cumulative average over the passes
    model.train()
    with torch.no_grad():
        for p in paths:
            c = read_tile(p)
            model(prepare_tile(c.xyz, c.colors, model_cfg, intensity=c.fields.get("intensity")).to(device))
    for b, mom in zip(bns, momenta):
        b.momentum = mom
    model.train(was_training)


def validate(model, model_cfg: ModelConfig, val: list[tuple[str, Path]], device) -> SplitMetrics:
    """Validation metrics (counts pooled over all validation tiles) of the model in eval mode."""
    from orchard_yield.io.hops import read_tile
    from orchard_yield.nn.inference import predict_tile
    from orchard_yield.training.metrics import PanopticEvaluator

    ev = PanopticEvaluator()
    for _, path in val:
        gt = read_tile(path)
        pred = predict_tile(model, model_cfg, gt.xyz, gt.colors, device=device, intensity=gt.fields.get("intensity"))
        f = gt.fields
        ev.add(f["semantic"], f["instance"], f["tree"], pred["semantic"], pred["instance"], pred["tree"])
    model.train()
    return ev.result()


@dataclass
class _Training:
    """What one training run carries from epoch to epoch, and how it validates, keeps and saves."""

    run: Path
    cfg: TrainConfig
    model: Any
    opt: Any
    sched: Any
    weights: np.ndarray
    device: Any
    val: list
    bn_paths: list
    start: int = 0
    history: list = field(default_factory=list)
    best_mpq: float | None = None
    best_epoch: int | None = None
    best_loss: float = math.inf
    pending: bool = False  # last.pt was written before a validation that did not finish

    @property
    def last(self) -> Path:
        return self.run / "last.pt"

    def checkpoint(self, epoch: int, hist: list[dict], pending_val: bool = False) -> dict:
        return {
            "version": CHECKPOINT_VERSION, "epoch": epoch + 1, "config": self.cfg.model_dump(mode="json"),
            "model": self.model.state_dict(), "optimizer": self.opt.state_dict(),
            "scheduler": self.sched.state_dict(), "rng": _rng_state(), "history": hist,
            "best_mpq": self.best_mpq, "best_epoch": self.best_epoch, "best_loss": self.best_loss,
            "class_weights": self.weights.tolist(), "pending_val": pending_val,
        }  # fmt: skip

    def resume(self) -> None:
        import torch

        from orchard_yield.runtime.progress import info

        ck = load_checkpoint(self.last)
        saved = ck.get("config")
        if saved is not None and _resumable(saved) != _resumable(self.cfg.model_dump(mode="json")):
            raise InputError(f"--resume: the config differs from the one {self.run} was started with",
                             f"use {self.run / 'config.yaml'} (only epochs may change)")  # fmt: skip
        self.model.load_state_dict(ck["model"])
        self.opt.load_state_dict(ck["optimizer"])
        self.sched.load_state_dict(ck["scheduler"])
        torch.set_rng_state(ck["rng"]["torch"])
        self.start = int(ck["epoch"])
        self.history = list(ck["history"])
        self.best_mpq, self.best_epoch, self.best_loss = ck["best_mpq"], ck["best_epoch"], ck["best_loss"]
        self.pending = bool(ck.get("pending_val", False))
        info(f"resuming {self.run} after epoch {self.start}")

    def validated(self, row: dict, epoch: int) -> bool:
        """Validate (BatchNorm statistics recomputed first), add the metrics to ``row``; True when best."""
        recalibrate_batchnorm(self.model, self.cfg.model, self.bn_paths, self.device)
        m = validate(self.model, self.cfg.model, self.val, self.device)
        row.update(val_miou=m.miou, val_pq=m.pq, val_pq_tree=m.pq_tree, val_mpq=m.mpq)
        is_best = self.best_mpq is None or m.mpq > self.best_mpq
        if is_best:
            self.best_mpq, self.best_epoch = m.mpq, epoch
        return is_best

    def keep(self, row: dict, epoch0: int, is_best: bool) -> None:
        """Record epoch ``epoch0 + 1``: history, best.pt when best, last.pt, metrics.csv."""
        row["best"] = int(is_best)
        self.history.append(row)
        if is_best:
            from orchard_yield.nn.inference import save_model

            save_model(self.run / "best.pt", self.model, self.cfg.model, extra={
                "epoch": epoch0 + 1, "val_mpq": row.get("val_mpq"), "train_loss": row["loss"],
                "seed": self.cfg.seed, "class_weights": self.weights.tolist()})  # fmt: skip
        save_checkpoint(self.last, self.checkpoint(epoch0, self.history))
        atomic_write_text(self.run / "metrics.csv", _csv_text(self.history))


def _check_run_dir(run: Path, resume: bool) -> None:
    if run.exists() and not run.is_dir():
        raise InputError(f"run folder {run} is a file")
    if not resume and (run / "last.pt").exists():
        raise InputError(f"{run} already holds a run (last.pt)", "pass --resume to continue it or choose a new --out")
    if resume and not (run / "last.pt").exists():
        raise InputError(f"--resume: {run} holds no last.pt", "start without --resume")


def _loss_weights(cfg: TrainConfig, tiles) -> np.ndarray:
    if cfg.loss.class_weights == "auto":
        return class_weights(tiles())
    if len(cfg.loss.class_weights) != NUM_CLASSES:
        raise InputError(f"loss.class_weights needs {NUM_CLASSES} numbers (void first)")
    return np.asarray(cfg.loss.class_weights, dtype=np.float64)


def train(
    data_root: str | os.PathLike,
    cfg: TrainConfig,
    run_dir: str | os.PathLike,
    resume: bool = False,
) -> TrainResult:
    """Train (or resume) a run; every epoch writes ``last.pt`` and a ``metrics.csv`` row."""
    import torch
    import yaml

    from orchard_yield.nn.model import HAPT3D

    run = Path(run_dir)
    _check_run_dir(run, resume)
    if resume:  # a kill during a checkpoint write leaves its temporary file behind
        from orchard_yield.runtime.files import remove_stray_temporaries

        remove_stray_temporaries(run)
    data = find_data(data_root, cfg)
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    device = _device(cfg)
    _seed_all(cfg.seed, cfg.deterministic, device)
    cache: dict[int, PointCloud] = {}

    def tile(i: int) -> PointCloud:
        if i in cache:
            return cache[i]
        c = load_tile(data.train[i][1], cfg.data.max_points, cfg.seed)
        if cfg.data.cache_tiles:
            cache[i] = c
        return c

    weights = _loss_weights(cfg, lambda: [tile(i) for i in range(len(data.train))])
    model = HAPT3D(cfg.model).to(device)
    opt = torch.optim.AdamW(
        model.parameters(), lr=cfg.optimizer.lr, weight_decay=cfg.optimizer.weight_decay, betas=cfg.optimizer.betas
    )
    sched = torch.optim.lr_scheduler.ExponentialLR(opt, gamma=cfg.scheduler.gamma)
    st = _Training(run, cfg, model, opt, sched, weights, device, data.val,
                   recalibration_tiles(data.train, cfg.bn_recalibration_tiles))  # fmt: skip
    if cfg.init and not resume:
        init_from(model, cfg)
    if resume:
        st.resume()
    run.mkdir(parents=True, exist_ok=True)
    atomic_write_text(run / "config.yaml", yaml.safe_dump(cfg.model_dump(mode="json"), sort_keys=False))
    if resume and st.pending and data.val:
        # Killed during the validation of epoch `start`: its steps are in last.pt, its metrics are not.
        row = st.history.pop()
        st.keep(row, st.start - 1, st.validated(row, st.start))
    _epochs(st, tile, len(data.train), torch.as_tensor(weights, dtype=torch.float32, device=device))
    return TrainResult(run, cfg.epochs, st.best_epoch, st.best_mpq, st.history, weights.tolist())


def _epochs(st: _Training, tile, n: int, w_t) -> None:
    """The epochs from ``st.start`` on; the epoch's steps are saved before its (long) validation."""
    from orchard_yield.runtime.progress import bar, info

    cfg = st.cfg
    st.model.train()
    with bar("train", (cfg.epochs - st.start) * n) as b:
        for epoch in range(st.start, cfg.epochs):
            t0 = time.perf_counter()
            order = np.random.default_rng([cfg.seed, epoch]).permutation(n)
            sums: dict[str, float] = {}
            for step, i in enumerate(order):
                rng = np.random.default_rng([cfg.seed, epoch, step])
                sample = augment_tile(tile(int(i)), rng, cfg.augment)
                parts = train_step(st.model, st.opt, sample, cfg, w_t, st.device)
                for k, v in parts.items():
                    sums[k] = sums.get(k, 0.0) + v
                b.advance()
                b.update(status=f"epoch {epoch + 1}/{cfg.epochs} loss {parts['loss']:.3f}")
            lr = st.opt.param_groups[0]["lr"]
            st.sched.step()
            secs = time.perf_counter() - t0
            row = {"epoch": epoch + 1, "lr": lr, "seconds": secs, "s_per_it": secs / n}
            row.update({k: v / n for k, v in sums.items()})
            is_best = False
            if bool(st.val) and ((epoch + 1) % cfg.validate_every == 0 or epoch + 1 == cfg.epochs):
                save_checkpoint(st.last, st.checkpoint(epoch, st.history + [row], pending_val=True))
                is_best = st.validated(row, epoch + 1)
            elif not st.val and row["loss"] < st.best_loss:
                is_best, st.best_loss, st.best_epoch = True, row["loss"], epoch + 1
            st.keep(row, epoch, is_best)
            if not sys.stderr.isatty():  # logs get one line per epoch (the bar only draws on a terminal)
                val = f" val mIoU {row['val_miou']:.3f} mPQ {row['val_mpq']:.3f}" if "val_mpq" in row else ""
                info(f"epoch {epoch + 1}/{cfg.epochs}: loss {row['loss']:.4f}, {row['s_per_it']:.2f} s/it{val}")
            b.update(status=f"epoch {epoch + 1}/{cfg.epochs} loss {row['loss']:.3f}"
                            + (f" val mPQ {row['val_mpq']:.3f}" if "val_mpq" in row else ""))  # fmt: skip


def run_train(
    data_root: str | os.PathLike,
    config_path: str | os.PathLike,
    run_dir: str | os.PathLike,
    resume: bool = False,
    skip: str | None = None,
    epochs: int | None = None,
    max_tiles: int | None = None,
) -> TrainResult:
    """The ``train`` command: load the recipe, apply the command-line overrides, train."""
    from orchard_yield.runtime.progress import info

    overrides = {"model.skip_scheme": skip, "epochs": epochs,
                 "data.max_train_tiles": max_tiles, "data.max_val_tiles": max_tiles}
    cfg = load_train_config(config_path, **overrides)
    res = train(data_root, cfg, run_dir, resume=resume)
    if res.history:
        h = res.history[-1]
        best = f", best val mPQ {100 * res.best_mpq:.1f} (epoch {res.best_epoch})" if res.best_mpq is not None else ""
        info(f"trained {res.epochs_done} epochs, last loss {h.get('loss', float('nan')):.4f}{best}; "
             f"run folder {res.run_dir}")
    return res


