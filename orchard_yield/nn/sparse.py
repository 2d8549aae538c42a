"""Pure-PyTorch sparse 3-D convolution: coordinate hashing, cached kernel maps, gather–GEMM convolutions.

Why not a library: MinkowskiEngine/torchsparse need compiled CUDA builds, spconv-CPU races in its scatter,
open3d-ml is pinned to one torch build and ~3x slower (see docs/sparse-conv-notes.md). This module uses
only ``index_select`` and ``mm``, so it runs on CPU and CUDA, in float32 and float64, with any torch >= 2.3.

Design
------
* Coordinates are integer voxel indices ``(N, 3)`` (one scan per manager, batch size 1). Each coordinate set
  is identified by its tensor stride ``s`` (1, 2, 4, ...); coarser sets are ``floor(c / 2s) * 2s``.
* Keys pack (x, y, z) into one int64 (21 bits per axis); neighbours are found with ``torch.searchsorted``
  on the sorted keys. For a kernel column (dx, dy) only the first dz needs a search: the next ones are
  found by one comparison each, because keys are unique integers sorted with z fastest.
* Every convolution is written as "output-stationary" gathers: a table ``(N_out, K)`` holds the input row
  for each kernel offset (a sentinel ``N_in`` points at an appended zero row). A chunk of rows is gathered
  into ``(rows, K*C_in)`` and multiplied by the flattened weights in one GEMM — no scatter-add at all, so
  results are deterministic on CUDA too. Backward re-gathers (the autograd Function saves only the input
  and the weights) and again needs only gathers: the transposed map of a stride-1 conv with odd kernel is
  the same table with the offsets mirrored.
* Down-sampling (k=2, s=2) and transposed up-sampling (k=2, s=2, back to the exact finer coordinates) use
  the parent/child relation: every fine voxel has one parent and one offset in {0,1}^3.
* ``KernelMapCache`` (one per scan) caches coordinate sets and maps per (stride, kernel); the three
  decoders of HAPT3D share it.

Thread note: on shared CPUs set ``OMP_WAIT_POLICY=PASSIVE`` before importing torch (OpenMP spinning makes
single ops 7-70x slower when cores are contended).
"""

from __future__ import annotations

import contextlib
import contextvars
import math
from collections.abc import Iterator
from dataclasses import dataclass

import torch
from torch import nn

_BITS = 21
_OFF = 1 << (_BITS - 1)  # coordinates are stored shifted by +2^20 per axis
_MARGIN = 1 << 10  # room for kernel offsets and coarsening without leaving the field
_MASK = (1 << _BITS) - 1

# Gathered-matrix budget per chunk (elements); ~4k rows of 27x32 measured fastest on Sapphire Rapids.
_CHUNK_ELEMS = 1 << 22


def pack_keys(coords: torch.Tensor) -> torch.Tensor:
    """Pack integer coordinates ``(N, 3)`` into sortable int64 keys (x slowest, z fastest)."""
    c = coords.to(torch.int64)
    if c.numel():
        lo, hi = int(c.min()), int(c.max())
        if lo < -_OFF + _MARGIN or hi >= _OFF - _MARGIN:
            raise ValueError(
                f"voxel coordinates out of range [{-_OFF + _MARGIN}, {_OFF - _MARGIN}): {lo}..{hi}"
            )
    c = c + _OFF
    return (c[:, 0] << (2 * _BITS)) | (c[:, 1] << _BITS) | c[:, 2]


def unpack_keys(keys: torch.Tensor) -> torch.Tensor:
    x = (keys >> (2 * _BITS)) & _MASK
    y = (keys >> _BITS) & _MASK
    z = keys & _MASK
    return torch.stack([x, y, z], 1) - _OFF


def _index_dtype(n: int) -> torch.dtype:
    return torch.int32 if n < (1 << 31) - 1 else torch.int64


def kernel_offsets(kernel: int) -> list[tuple[int, int, int]]:
    """Offsets of a cubic kernel in the order of a dense ``conv3d`` weight ``(kx, ky, kz)``: z fastest.

    Odd kernels are centred (k=3: -1..1); even kernels start at 0 (k=2: 0..1), as in MinkowskiEngine."""
    lo = -((kernel - 1) // 2)
    r = range(lo, lo + kernel)
    return [(a, b, c) for a in r for b in r for c in r]


def _offset_delta(off: tuple[int, int, int], stride: int) -> int:
    return (off[0] * stride << (2 * _BITS)) + (off[1] * stride << _BITS) + off[2] * stride


@dataclass
class CoordSet:
    """One coordinate set of a scan: coordinates, keys, and (when not already sorted) the sort order."""

    coords: torch.Tensor  # (N, 3) int64, multiples of the stride
    keys: torch.Tensor  # (N,) int64 in row order
    sorted_keys: torch.Tensor
    order: torch.Tensor | None  # row of the i-th sorted key; None when rows are sorted

    @property
    def n(self) -> int:
        return int(self.keys.shape[0])

    @staticmethod
    def from_coords(coords: torch.Tensor) -> CoordSet:
        keys = pack_keys(coords)
        if keys.numel() > 1 and bool((keys[1:] > keys[:-1]).all()):
            return CoordSet(coords.to(torch.int64), keys, keys, None)
        sk, order = torch.sort(keys)
        if sk.numel() > 1 and not bool((sk[1:] > sk[:-1]).all()):
            raise ValueError("duplicate voxel coordinates in a sparse tensor")
        return CoordSet(coords.to(torch.int64), keys, sk, order)

    def lookup(self, query: torch.Tensor) -> torch.Tensor:
        """Row index of each query key, or ``n`` (the sentinel) where absent."""
        n = self.n
        if n == 0:
            return torch.full_like(query, 0)
        pos = torch.searchsorted(self.sorted_keys, query).clamp_(max=n - 1)
        found = self.sorted_keys[pos] == query
        rows = pos if self.order is None else self.order[pos]
        return torch.where(found, rows, torch.full_like(rows, n))


@dataclass
class ParentMap:
    """Fine set (stride s) -> coarse set (stride 2s): parent row and offset id (0..7) of each fine voxel,
    and the children table ``(N_coarse, 8)`` with sentinel ``N_fine``."""

    parent: torch.Tensor
    offset: torch.Tensor
    children: torch.Tensor


class KernelMapCache:
    """Coordinate sets and kernel maps of one scan, cached per (stride, kernel). Share it across decoders."""

    def __init__(self, coords: torch.Tensor) -> None:
        if coords.ndim != 2 or coords.shape[1] != 3:
            raise ValueError(f"coords must be (N, 3) integers, got {tuple(coords.shape)}")
        self.device = coords.device
        self.sets: dict[int, CoordSet] = {1: CoordSet.from_coords(coords)}
        self.parents: dict[int, ParentMap] = {}
        self.tables: dict[tuple[int, int], torch.Tensor] = {}
        self.rev_tables: dict[tuple[int, int], torch.Tensor] = {}

    def coord_set(self, stride: int) -> CoordSet:
        if stride not in self.sets:
            if stride < 2 or stride & (stride - 1):
                raise ValueError(f"tensor stride must be a power of two, got {stride}")
            self.parent_map(stride // 2)
        return self.sets[stride]

    def parent_map(self, stride: int) -> ParentMap:
        """Map from the set at ``stride`` to the set at ``2*stride`` (built and cached on first use)."""
        if stride in self.parents:
            return self.parents[stride]
        fine = self.coord_set(stride)
        s2 = 2 * stride
        pc = torch.div(fine.coords, s2, rounding_mode="floor") * s2
        pkeys = pack_keys(pc)
        ukeys, inv = torch.unique(pkeys, sorted=True, return_inverse=True)
        coarse = CoordSet(unpack_keys(ukeys), ukeys, ukeys, None)
        bits = torch.div(fine.coords - pc, stride, rounding_mode="floor")
        off = bits[:, 0] * 4 + bits[:, 1] * 2 + bits[:, 2]
        children = torch.full((coarse.n, 8), fine.n, dtype=_index_dtype(fine.n), device=self.device)
        children[inv, off] = torch.arange(fine.n, dtype=children.dtype, device=self.device)
        self.sets[s2] = coarse
        pm = ParentMap(inv, off, children)
        self.parents[stride] = pm
        return pm

    def table(self, stride: int, kernel: int) -> torch.Tensor:
        """Neighbour table ``(N, K)`` of a stride-1 conv on the set at ``stride``; sentinel ``N``."""
        key = (stride, kernel)
        if key in self.tables:
            return self.tables[key]
        cs = self.coord_set(stride)
        offs = kernel_offsets(kernel)
        n, kk = cs.n, len(offs)
        # int32 rows halve the table's memory and the gathers' index traffic (index_select takes int32).
        cols = torch.empty((kk, n), dtype=_index_dtype(n), device=self.device)  # column-major while building
        if cs.order is None and n:
            # Sorted rows: one search per (dx, dy) column, then walk dz: keys are unique integers sorted with z
            # fastest and no key lies between q and q + stride, so the next position is pos + [found].
            # Odd kernels are symmetric: offset -d is the inverse map of +d, so only half is searched.
            skp = torch.cat([cs.sorted_keys, cs.sorted_keys.new_tensor([torch.iinfo(torch.int64).max])])
            sentinel = torch.full((n,), n, dtype=cols.dtype, device=self.device)
            n_cols = kernel * kernel
            last_col = n_cols // 2 if kernel % 2 else n_cols - 1
            for c in range(last_col + 1):
                q = skp[:n] + _offset_delta(offs[c * kernel], stride)
                pos = torch.searchsorted(skp[:n], q, out_int32=cols.dtype == torch.int32)
                for j in range(kernel):
                    if j:
                        pos = pos + found  # noqa: F821 - set in the previous step
                        q = q + stride
                    found = skp[pos] == q
                    torch.where(found, pos, sentinel, out=cols[c * kernel + j])
            if kernel % 2:
                rows = torch.arange(n, dtype=cols.dtype, device=self.device)
                inv = torch.empty(n + 1, dtype=cols.dtype, device=self.device)
                for o in range((last_col + 1) * kernel, kk):
                    inv.fill_(n)
                    inv.scatter_(0, cols[kk - 1 - o].long(), rows)  # invalid sources land in the dummy slot n
                    cols[o].copy_(inv[:n])
        else:
            for o, off in enumerate(offs):
                cols[o] = cs.lookup(cs.keys + _offset_delta(off, stride))
        t = cols.t().contiguous()
        self.tables[key] = t
        return t

    def reverse_table(self, stride: int, kernel: int) -> torch.Tensor | None:
        """Table of the transposed map (input row -> output row per offset) for even kernels; ``None`` for
        odd kernels, whose transposed map is the table itself with mirrored offsets (flip the weights)."""
        if kernel % 2 == 1:
            return None
        key = (stride, kernel)
        if key not in self.rev_tables:
            t = self.table(stride, kernel)
            n = t.shape[0]
            r = torch.full((n + 1, t.shape[1]), n, dtype=t.dtype, device=t.device)
            rows = torch.arange(n, dtype=t.dtype, device=t.device)
            for k in range(t.shape[1]):
                r[:, k].scatter_(0, t[:, k].long(), rows)  # sentinel sources land in the dummy row n
            r = r[:n].contiguous()
            self.rev_tables[key] = r
        return self.rev_tables[key]


# ----------------------------------------------------------------------------------------------------------
# Gather-GEMM kernels (chunked so the gathered matrix stays small).


def _chunk_rows(k: int, c: int) -> int:
    return max(256, _CHUNK_ELEMS // max(1, k * c))


def _pad(x: torch.Tensor) -> torch.Tensor:
    return torch.cat([x, x.new_zeros(1, x.shape[1])], 0)


def gather_mm(x: torch.Tensor, table: torch.Tensor, w_flat: torch.Tensor) -> torch.Tensor:
    """``out[i] = sum_k x[table[i, k]] @ W[k]`` with ``w_flat = W.reshape(K*C_in, C_out)``; sentinel rows = 0."""
    n_out, k = table.shape
    c_in = x.shape[1]
    out = x.new_empty((n_out, w_flat.shape[1]))
    if n_out == 0:
        return out
    xp = _pad(x)
    rows = _chunk_rows(k, c_in)
    buf = x.new_empty((min(rows, n_out) * k, c_in))
    for s in range(0, n_out, rows):
        e = min(n_out, s + rows)
        idx = table[s:e].reshape(-1)
        b = buf[: idx.numel()]
        torch.index_select(xp, 0, idx, out=b)
        torch.mm(b.view(e - s, k * c_in), w_flat, out=out[s:e])
    return out


def gather_t_mm(x: torch.Tensor, table: torch.Tensor, g: torch.Tensor) -> torch.Tensor:
    """``sum_i gather(x, table)[i]^T g[i]`` -> ``(K*C_in, C_out)``: the weight gradient of ``gather_mm``."""
    n_out, k = table.shape
    c_in = x.shape[1]
    # Accumulated as g^T @ gathered (C_out, K*C_in): measured ~1.6x faster than gathered^T @ g with MKL.
    acc = x.new_zeros((g.shape[1], k * c_in))
    if n_out == 0:
        return acc.t().contiguous()
    xp = _pad(x)
    rows = _chunk_rows(k, c_in)
    buf = x.new_empty((min(rows, n_out) * k, c_in))
    for s in range(0, n_out, rows):
        e = min(n_out, s + rows)
        idx = table[s:e].reshape(-1)
        b = buf[: idx.numel()]
        torch.index_select(xp, 0, idx, out=b)
        acc.addmm_(g[s:e].t(), b.view(e - s, k * c_in))
    return acc.t().contiguous()


def pick_mm(x: torch.Tensor, w: torch.Tensor, src: torch.Tensor, off: torch.Tensor) -> torch.Tensor:
    """``out[i] = x[src[i]] @ W[off[i]]`` for ``W (K, C_in, C_out)``: one GEMM on the sources, then a gather."""
    k, c_in, c_out = w.shape
    h = torch.mm(x, w.permute(1, 0, 2).reshape(c_in, k * c_out))  # (N_src, K*C_out)
    return h.view(-1, c_out).index_select(0, src * k + off)


class _SubmConv(torch.autograd.Function):
    """Stride-1 sparse conv on one coordinate set; saves only input and weights."""

    @staticmethod
    def forward(ctx, x, w, table, rev_table):  # type: ignore[override]
        ctx.save_for_backward(x, w)
        ctx.table, ctx.rev_table = table, rev_table
        k, c_in, c_out = w.shape
        return gather_mm(x, table, w.reshape(k * c_in, c_out))

    @staticmethod
    def backward(ctx, g):  # type: ignore[override]
        x, w = ctx.saved_tensors
        k, c_in, c_out = w.shape
        g = g.contiguous()
        gx = gw = None
        if ctx.needs_input_grad[0]:
            if ctx.rev_table is None:  # odd kernel: mirrored offsets = flipped weights on the same table
                gx = gather_mm(g, ctx.table, w.flip(0).transpose(1, 2).reshape(k * c_out, c_in))
            else:
                gx = gather_mm(g, ctx.rev_table, w.transpose(1, 2).reshape(k * c_out, c_in))
        if ctx.needs_input_grad[1]:
            gw = gather_t_mm(x, ctx.table, g).view(k, c_in, c_out)
        return gx, gw, None, None


class _DownConv(torch.autograd.Function):
    """k=2 s=2 conv: fine -> coarse via the children table."""

    @staticmethod
    def forward(ctx, x, w, pm):  # type: ignore[override]
        ctx.save_for_backward(x, w)
        ctx.pm = pm
        k, c_in, c_out = w.shape
        return gather_mm(x, pm.children, w.reshape(k * c_in, c_out))

    @staticmethod
    def backward(ctx, g):  # type: ignore[override]
        x, w = ctx.saved_tensors
        pm = ctx.pm
        g = g.contiguous()
        gx = gw = None
        if ctx.needs_input_grad[0]:
            gx = pick_mm(g, w.transpose(1, 2), pm.parent, pm.offset)
        if ctx.needs_input_grad[1]:
            gw = gather_t_mm(x, pm.children, g).view_as(w)
        return gx, gw, None


class _UpConv(torch.autograd.Function):
    """Transposed k=2 s=2 conv: coarse -> the exact finer coordinate set."""

    @staticmethod
    def forward(ctx, x, w, pm):  # type: ignore[override]
        ctx.save_for_backward(x, w)
        ctx.pm = pm
        return pick_mm(x, w, pm.parent, pm.offset)

    @staticmethod
    def backward(ctx, g):  # type: ignore[override]
        x, w = ctx.saved_tensors
        pm = ctx.pm
        k, c_in, c_out = w.shape
        g = g.contiguous()
        gx = gw = None
        if ctx.needs_input_grad[0]:
            gx = gather_mm(g, pm.children, w.transpose(1, 2).reshape(k * c_out, c_in))
        if ctx.needs_input_grad[1]:
            # dW[k] = sum_j x[j]^T g[children[j, k]]
            gg = _pad(g)[pm.children.reshape(-1)].view(-1, k * c_out)
            gw = torch.mm(x.t(), gg).view(c_in, k, c_out).permute(1, 0, 2).contiguous()
        return gx, gw, None


# ----------------------------------------------------------------------------------------------------------
# Sparse tensor and modules.


_COMPUTE = contextvars.ContextVar("sparse_compute_dtype", default=None)


@contextlib.contextmanager
def compute_dtype(dtype: torch.dtype | None) -> Iterator[None]:
    """Run the convolutions' gathers and GEMMs in ``dtype`` (e.g. ``torch.bfloat16``; None = the features'
    dtype); inputs and outputs keep their dtype. Meant for inference on CPUs with AMX (or GPUs), where
    bfloat16 was measured 2-5x faster than float32 per layer at ~3e-3 relative error."""
    token = _COMPUTE.set(dtype)
    try:
        yield
    finally:
        _COMPUTE.reset(token)


_TILE_BN = contextvars.ContextVar("sparse_tile_batchnorm", default="running")
TILE_BN_MIN_VOXELS = 16  # below this many voxels at a level, the running statistics are used


@contextlib.contextmanager
def tile_batchnorm(mode: str = "tile") -> Iterator[None]:
    """In eval mode, normalise BatchNorm layers with the statistics of the tile's own voxels instead of
    the running ones from training (test-time normalisation, as AdaBN / "prediction-time BN"): ``mode``
    is a ModelConfig.batchnorm value: every layer ("tile"), only those marked ``in_encoder``
    ("tile-encoder"), or none ("running"). The running statistics are not changed. Levels with fewer
    than ``TILE_BN_MIN_VOXELS`` voxels keep the running ones."""
    from orchard_yield.nn.config import BATCHNORM_MODES

    if mode not in BATCHNORM_MODES:
        raise ValueError(f"tile_batchnorm mode must be one of {', '.join(BATCHNORM_MODES)}, got {mode!r}")
    token = _TILE_BN.set(mode)
    try:
        yield
    finally:
        _TILE_BN.reset(token)


def _operands(x: torch.Tensor, w: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    dt = _COMPUTE.get()
    if dt is None or dt == x.dtype:
        return x, w
    return x.to(dt), w.to(dt)


class SparseTensor:
    """Features ``(N, C)`` on the coordinate set of ``stride`` in ``cache``."""

    __slots__ = ("feats", "stride", "cache")

    def __init__(self, feats: torch.Tensor, stride: int, cache: KernelMapCache) -> None:
        self.feats = feats
        self.stride = stride
        self.cache = cache

    @staticmethod
    def from_coords(coords: torch.Tensor, feats: torch.Tensor) -> SparseTensor:
        if coords.shape[0] != feats.shape[0]:
            raise ValueError("coords and feats must have the same number of rows")
        return SparseTensor(feats, 1, KernelMapCache(coords.to(feats.device)))

    @property
    def coords(self) -> torch.Tensor:
        return self.cache.coord_set(self.stride).coords

    def replace(self, feats: torch.Tensor) -> SparseTensor:
        return SparseTensor(feats, self.stride, self.cache)

    def __len__(self) -> int:
        return int(self.feats.shape[0])


def cat(*tensors: SparseTensor) -> SparseTensor:
    """Channel concatenation of sparse tensors on the same coordinate set."""
    first = tensors[0]
    for t in tensors[1:]:
        if t.cache is not first.cache or t.stride != first.stride:
            raise ValueError("can only concatenate sparse tensors on the same coordinate set")
    return first.replace(torch.cat([t.feats for t in tensors], 1))


def _init_kaiming(w: torch.Tensor, c_out: int, k: int) -> None:
    # Kaiming-normal, fan_out, relu (as the reference); fan_out = C_out * K.
    std = math.sqrt(2.0 / (c_out * k))
    with torch.no_grad():
        w.normal_(0.0, std)


class SparseConv(nn.Module):
    """Sparse 3-D convolution. ``stride=1``: output on the input's coordinates (kernel 1, 2, 3, 5, ...);
    ``stride=2`` (kernel 2): down-sampling to the coarser set. Weight layout ``(K, C_in, C_out)``."""

    def __init__(self, c_in: int, c_out: int, kernel: int = 3, stride: int = 1, bias: bool = False) -> None:
        super().__init__()
        if stride not in (1, 2) or (stride == 2 and kernel != 2):
            raise ValueError("supported: stride 1 with any kernel, or stride 2 with kernel 2")
        if kernel < 1:
            raise ValueError("kernel must be >= 1")
        self.c_in, self.c_out, self.kernel, self.stride = c_in, c_out, kernel, stride
        k3 = kernel**3
        self.weight = nn.Parameter(torch.empty(k3, c_in, c_out))
        self.bias = nn.Parameter(torch.zeros(c_out)) if bias else None
        _init_kaiming(self.weight, c_out, k3)

    def forward(self, x: SparseTensor) -> SparseTensor:
        f, w = _operands(x.feats, self.weight)
        if self.stride == 2:
            pm = x.cache.parent_map(x.stride)
            out = _DownConv.apply(f, w, pm)
            res = SparseTensor(out.to(x.feats.dtype), 2 * x.stride, x.cache)
        elif self.kernel == 1:
            res = x.replace((f @ w[0]).to(x.feats.dtype))
        else:
            t = x.cache.table(x.stride, self.kernel)
            rt = x.cache.reverse_table(x.stride, self.kernel)
            res = x.replace(_SubmConv.apply(f, w, t, rt).to(x.feats.dtype))
        if self.bias is not None:
            res = res.replace(res.feats + self.bias)
        return res

    def extra_repr(self) -> str:
        return f"{self.c_in}, {self.c_out}, kernel={self.kernel}, stride={self.stride}, bias={self.bias is not None}"


class SparseConvTranspose(nn.Module):
    """Transposed k=2 s=2 convolution back onto the exact finer coordinate set of the scan."""

    def __init__(self, c_in: int, c_out: int, kernel: int = 2, stride: int = 2, bias: bool = False) -> None:
        super().__init__()
        if kernel != 2 or stride != 2:
            raise ValueError("transposed sparse conv supports kernel 2, stride 2")
        self.c_in, self.c_out = c_in, c_out
        self.weight = nn.Parameter(torch.empty(8, c_in, c_out))
        self.bias = nn.Parameter(torch.zeros(c_out)) if bias else None
        _init_kaiming(self.weight, c_out, 8)

    def forward(self, x: SparseTensor) -> SparseTensor:
        if x.stride < 2:
            raise ValueError("cannot up-sample a stride-1 sparse tensor")
        fine = x.stride // 2
        pm = x.cache.parent_map(fine)
        f, w = _operands(x.feats, self.weight)
        out = _UpConv.apply(f, w, pm).to(x.feats.dtype)
        if self.bias is not None:
            out = out + self.bias
        return SparseTensor(out, fine, x.cache)

    def extra_repr(self) -> str:
        return f"{self.c_in}, {self.c_out}, kernel=2, stride=2"


class SparseBatchNorm(nn.BatchNorm1d):
    """BatchNorm over the voxels of a sparse tensor (features ``(N, C)``)."""

    def forward(self, x: SparseTensor) -> SparseTensor:  # type: ignore[override]
        mode = _TILE_BN.get()
        if (mode != "running" and not self.training and x.feats.shape[0] >= TILE_BN_MIN_VOXELS
                and (mode == "tile" or getattr(self, "in_encoder", False))):  # fmt: skip
            f = x.feats
            return x.replace(
                torch.nn.functional.batch_norm(f, None, None, self.weight, self.bias, True, 0.0, self.eps)
            )
        if self.training and x.feats.shape[0] < 2:
            # One voxel at a coarse level gives no batch statistics: normalise with the running ones.
            f = x.feats
            return x.replace(
                torch.nn.functional.batch_norm(
                    f, self.running_mean, self.running_var, self.weight, self.bias, False, 0.0, self.eps
                )
            )
        return x.replace(super().forward(x.feats))


class SparseReLU(nn.Module):
    def __init__(self, inplace: bool = True) -> None:
        super().__init__()
        self.inplace = inplace

    def forward(self, x: SparseTensor) -> SparseTensor:
        return x.replace(torch.relu_(x.feats) if self.inplace else torch.relu(x.feats))
