"""HAPT3D losses: weighted cross-entropy + offset losses with Gaussian soft masks and the Lovász hinge.

total = CE + L_inst (fruit/trunk, var 0.01) + L_tree (trees = trunk + fruits, var 0.5), all weights 1."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F

from orchard_yield.labels import APPLE, NUM_CLASSES, TRUNK, VOID

# Reference class weights (total / count over the HOPS training set) for [void, ground, canopy, fruit, trunk, pole].
REFERENCE_CLASS_WEIGHTS = (1.0, 2.021, 2.164, 57.866, 77.478, 102.966)

_MAX_MASK_ELEMS = 1 << 22  # instances x candidate voxels per vectorised chunk


def class_weights_from_counts(counts: Sequence[int] | np.ndarray) -> np.ndarray:
    """w_k = total / count_k over the training set (void and absent classes get weight 1)."""
    c = np.asarray(counts, dtype=np.float64)
    total = c[1:].sum()
    w = np.ones(len(c))
    present = c > 0
    w[present] = total / c[present]
    w[VOID] = 1.0
    return w


def lovasz_grad(gt_sorted: torch.Tensor) -> torch.Tensor:
    """Gradient of the Lovász extension of the Jaccard loss w.r.t. sorted errors (rows = instances)."""
    g = gt_sorted.to(torch.float64) if gt_sorted.dtype == torch.bool else gt_sorted
    gts = g.sum(-1, keepdim=True)
    inter = gts - g.cumsum(-1)
    union = gts + (1 - g).cumsum(-1)
    jac = 1.0 - inter / union
    return torch.cat([jac[..., :1], jac[..., 1:] - jac[..., :-1]], -1)


def lovasz_binary(errors: torch.Tensor, gt: torch.Tensor) -> torch.Tensor:
    """Binary Lovász extension of the Jaccard loss for non-negative ``errors`` (..., n), ``gt`` bool (..., n)."""
    e_sorted, perm = torch.sort(errors, dim=-1, descending=True)
    g_sorted = torch.gather(gt.to(errors.dtype), -1, perm)
    return (e_sorted * lovasz_grad(g_sorted)).sum(-1)


def soft_mask_lovasz(
    embed: torch.Tensor, ids: torch.Tensor, candidates: torch.Tensor, var: float
) -> tuple[torch.Tensor, int]:
    """Sum over instances (ids > 0 among ``candidates``) of the Lovász loss of |g - phi|, with
    phi_i = exp(-||e_i - c_j||^2 / (2 var)) and c_j the mean embedding of instance j. Only candidate
    voxels (same GT class as the instance) enter: phi is 0 elsewhere and so is g, so they add nothing."""
    cand = torch.nonzero(candidates).squeeze(1)
    if cand.numel() == 0:
        return embed.sum() * 0.0, 0
    e = embed[cand]
    lab = ids[cand]
    uniq, inv = torch.unique(lab, return_inverse=True)
    keep = uniq > 0
    if not bool(keep.any()):
        return embed.sum() * 0.0, 0
    n_u = int(uniq.numel())
    sums = e.new_zeros((n_u, e.shape[1])).index_add_(0, inv, e)
    cnt = torch.bincount(inv, minlength=n_u).to(e.dtype)
    centroids = (sums / cnt[:, None])[keep]
    inst_rows = torch.nonzero(keep).squeeze(1)
    total = embed.sum() * 0.0
    step = max(1, _MAX_MASK_ELEMS // max(1, int(e.shape[0])))
    for s in range(0, int(inst_rows.numel()), step):
        rows = inst_rows[s : s + step]
        c = centroids[s : s + step]
        d2 = ((e[None, :, :] - c[:, None, :]) ** 2).sum(-1)
        phi = torch.exp(-d2 / (2.0 * var))
        g = inv[None, :] == rows[:, None]
        total = total + lovasz_binary((g.to(phi.dtype) - phi).abs(), g).sum()
    return total, int(inst_rows.numel())


def _labels(batch: Any, name: str) -> torch.Tensor:
    v = batch[name] if isinstance(batch, dict) else getattr(batch, name)
    if v is None:
        raise ValueError(f"the batch has no '{name}' labels")
    return torch.as_tensor(v)


def hapt3d_loss(
    outputs: dict[str, torch.Tensor],
    batch: Any,
    class_weights: Sequence[float] | torch.Tensor | None = None,
    var_inst: float = 0.01,
    var_tree: float = 0.5,
    var_trunk: float | None = None,
) -> tuple[torch.Tensor, dict[str, float]]:
    """(total, {"semantic", "instance", "tree", "n_instances", "n_trees"}). ``batch`` has per-voxel
    ``semantic`` (0 = void, ignored), ``instance`` and ``tree`` ids; ``class_weights`` defaults to the
    reference weights. ``var_trunk`` (default ``var_inst``, as the reference) is the trunks' variance."""
    logits = outputs["semantic_logits"]
    dev = logits.device
    sem = _labels(batch, "semantic").to(dev).long()
    inst = _labels(batch, "instance").to(dev).long()
    tree = _labels(batch, "tree").to(dev).long()
    w = torch.as_tensor(
        REFERENCE_CLASS_WEIGHTS if class_weights is None else class_weights, dtype=logits.dtype, device=dev
    )
    if w.numel() != logits.shape[1] or logits.shape[1] != NUM_CLASSES:
        raise ValueError(f"need {NUM_CLASSES} logits and class weights, got {logits.shape[1]} / {w.numel()}")
    if bool((sem != VOID).any()):
        # F.cross_entropy's mean reduction already divides by the sum of the targets' weights.
        ce = F.cross_entropy(logits, sem, weight=w, ignore_index=VOID)
    else:
        ce = logits.sum() * 0.0
    fruit, trunk = sem == APPLE, sem == TRUNK
    li_f, nf = soft_mask_lovasz(outputs["inst_embed"], torch.where(fruit, inst, 0), fruit, var_inst)
    li_t, nt = soft_mask_lovasz(outputs["inst_embed"], torch.where(trunk, inst, 0), trunk,
                                var_inst if var_trunk is None else var_trunk)
    n_inst = nf + nt
    l_inst = (li_f + li_t) / max(1, n_inst)
    thing = fruit | trunk
    lt, n_trees = soft_mask_lovasz(outputs["tree_embed"], torch.where(thing, tree, 0), thing, var_tree)
    l_tree = lt / max(1, n_trees)
    total = ce + l_inst + l_tree
    parts = {
        "semantic": float(ce.detach()),
        "instance": float(l_inst.detach()),
        "tree": float(l_tree.detach()),
        "n_instances": n_inst,
        "n_trees": n_trees,
    }
    return total, parts
