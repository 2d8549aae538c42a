"""Sparse convolution core vs dense torch conv3d / conv_transpose3d (float64) and vs open3d-ml."""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F

from orchard_yield.nn.sparse import (
    KernelMapCache,
    SparseConv,
    SparseConvTranspose,
    SparseTensor,
    _DownConv,
    _SubmConv,
    _UpConv,
    compute_dtype,
    kernel_offsets,
    pack_keys,
    unpack_keys,
)

G = 8  # dense grid edge
SHIFT = -4  # sparse coordinates are dense index + SHIFT (negative coords exercised; even keeps parity)


def _random_grid(seed: int, density: float = 0.35, c: int = 3, shuffle: bool = False):
    g = torch.Generator().manual_seed(seed)
    occ = torch.rand(G, G, G, generator=g) < density
    idx = occ.nonzero()  # sorted x, y, z
    if shuffle:
        idx = idx[torch.randperm(len(idx), generator=g)]
    feats = torch.randn(len(idx), c, generator=g, dtype=torch.float64)
    return idx, feats


def _dense(idx: torch.Tensor, feats: torch.Tensor, size: int) -> torch.Tensor:
    d = torch.zeros(1, feats.shape[1], size, size, size, dtype=feats.dtype)
    d[0, :, idx[:, 0], idx[:, 1], idx[:, 2]] = feats.t()
    return d


def _to_sparse_w(wd: torch.Tensor) -> torch.Tensor:
    """Dense conv3d weight (C_out, C_in, k, k, k) -> ours (K, C_in, C_out)."""
    k = wd.shape[2]
    return wd.permute(2, 3, 4, 1, 0).reshape(k**3, wd.shape[1], wd.shape[0]).contiguous()


def _rel(a: torch.Tensor, b: torch.Tensor) -> float:
    a, b = a.detach(), b.detach()
    return float((a - b).norm() / b.norm().clamp_min(1e-30))


def test_keys_roundtrip_and_order():
    c = torch.tensor([[-5, 3, 2], [0, 0, 0], [7, -1, 9], [0, 0, 1]])
    k = pack_keys(c)
    assert torch.equal(unpack_keys(k), c)
    order = torch.argsort(k)
    lex = sorted(range(len(c)), key=lambda i: tuple(c[i].tolist()))
    assert order.tolist() == lex
    with pytest.raises(ValueError):
        pack_keys(torch.tensor([[1 << 21, 0, 0]]))


@pytest.mark.parametrize("kernel", [1, 2, 3, 5])
@pytest.mark.parametrize("shuffle", [False, True])
def test_subm_conv_matches_dense(kernel: int, shuffle: bool):
    idx, x = _random_grid(kernel + 10 * shuffle, shuffle=shuffle)
    c_in, c_out = 3, 4
    wd = torch.randn(c_out, c_in, kernel, kernel, kernel, dtype=torch.float64)
    lo = -((kernel - 1) // 2)
    hi = lo + kernel - 1
    xd = _dense(idx, x, G).requires_grad_(True)
    yd = F.conv3d(F.pad(xd, (-lo, hi, -lo, hi, -lo, hi)), wd)
    ref = yd[0, :, idx[:, 0], idx[:, 1], idx[:, 2]].t()
    conv = SparseConv(c_in, c_out, kernel).double()
    with torch.no_grad():
        conv.weight.copy_(_to_sparse_w(wd))
    xs = x.clone().requires_grad_(True)
    out = conv(SparseTensor.from_coords(idx + SHIFT, xs)).feats
    assert _rel(out, ref) <= 1e-6
    r = torch.randn_like(ref)
    (ref * r).sum().backward()
    (out * r).sum().backward()
    gx_ref = xd.grad[0, :, idx[:, 0], idx[:, 1], idx[:, 2]].t()
    assert _rel(xs.grad, gx_ref) <= 1e-6
    wd = wd.requires_grad_(True)
    yd2 = F.conv3d(F.pad(_dense(idx, x, G), (-lo, hi, -lo, hi, -lo, hi)), wd)
    wd_grad = torch.autograd.grad((yd2[0, :, idx[:, 0], idx[:, 1], idx[:, 2]].t() * r).sum(), wd)[0]
    assert _rel(conv.weight.grad, _to_sparse_w(wd_grad)) <= 1e-6


def test_gradcheck_subm_and_strided():
    idx, x = _random_grid(3, density=0.3, c=2)
    cache = KernelMapCache(idx + SHIFT)
    conv3 = SparseConv(2, 2, 3).double()
    down = SparseConv(2, 3, 2, stride=2).double()
    up = SparseConvTranspose(3, 2).double()

    def f(feats, w3, wd, wu):
        a = _SubmConv.apply(feats, w3, cache.table(1, 3), cache.reverse_table(1, 3))
        b = _DownConv.apply(a, wd, cache.parent_map(1))
        return _UpConv.apply(b, wu, cache.parent_map(1))

    args = (
        x.clone().requires_grad_(True),
        conv3.weight.detach().clone().requires_grad_(True),
        down.weight.detach().clone().requires_grad_(True),
        up.weight.detach().clone().requires_grad_(True),
    )
    assert torch.autograd.gradcheck(f, args, eps=1e-6, atol=1e-7)


def test_strided_transposed_chain_matches_dense():
    """fine -> down (k2 s2) -> conv k3 and k2 at stride 2 -> up (k2 s2) back onto the fine coordinates."""
    idx, x = _random_grid(7, density=0.4)
    torch.manual_seed(0)
    wdn = torch.randn(5, 3, 2, 2, 2, dtype=torch.float64)
    w3 = torch.randn(5, 5, 3, 3, 3, dtype=torch.float64)
    w2 = torch.randn(4, 5, 2, 2, 2, dtype=torch.float64)
    wup = torch.randn(4, 2, 2, 2, 2, dtype=torch.float64)  # conv_transpose3d layout (C_in, C_out, k, k, k)

    xd = _dense(idx, x, G).requires_grad_(True)
    a = F.conv3d(xd, wdn, stride=2)  # (G/2)^3; only coarse cells with an active child are "active"
    cidx = torch.unique(idx // 2, dim=0)
    mask = torch.zeros(1, 1, G // 2, G // 2, G // 2, dtype=torch.float64)
    mask[0, 0, cidx[:, 0], cidx[:, 1], cidx[:, 2]] = 1
    b = F.conv3d(F.pad(a * mask, (1, 1, 1, 1, 1, 1)), w3) * mask
    c = F.conv3d(F.pad(b, (0, 1, 0, 1, 0, 1)), w2) * mask
    d = F.conv_transpose3d(c, wup, stride=2)
    ref = d[0, :, idx[:, 0], idx[:, 1], idx[:, 2]].t()

    xs = x.clone().requires_grad_(True)
    mods = [
        SparseConv(3, 5, 2, stride=2),
        SparseConv(5, 5, 3),
        SparseConv(5, 4, 2),
        SparseConvTranspose(4, 2),
    ]
    mods = [m.double() for m in mods]
    with torch.no_grad():
        mods[0].weight.copy_(_to_sparse_w(wdn))
        mods[1].weight.copy_(_to_sparse_w(w3))
        mods[2].weight.copy_(_to_sparse_w(w2))
        mods[3].weight.copy_(wup.permute(2, 3, 4, 0, 1).reshape(8, 4, 2))
    s = SparseTensor.from_coords(idx + SHIFT, xs)
    for m in mods:
        s = m(s)
    assert s.stride == 1 and torch.equal(s.coords, (idx + SHIFT).long())
    assert _rel(s.feats, ref) <= 1e-6
    r = torch.randn_like(ref)
    (ref * r).sum().backward()
    (s.feats * r).sum().backward()
    assert _rel(xs.grad, xd.grad[0, :, idx[:, 0], idx[:, 1], idx[:, 2]].t()) <= 1e-6


def test_coarse_sets_and_cache_shared():
    idx, _ = _random_grid(5)
    cache = KernelMapCache(idx + SHIFT)
    cs2 = cache.coord_set(2)
    expect = torch.unique(torch.div(idx + SHIFT, 2, rounding_mode="floor") * 2, dim=0)
    assert torch.equal(cs2.coords, expect)
    assert cache.table(1, 3) is cache.table(1, 3)
    assert cache.coord_set(16).n >= 1


def test_bfloat16_compute_close_to_float32():
    idx, x = _random_grid(12, c=8)
    torch.manual_seed(0)
    conv = SparseConv(8, 8, 3)
    s = SparseTensor.from_coords(idx, x.float())
    ref = conv(s).feats
    with compute_dtype(torch.bfloat16):
        out = conv(s).feats
    assert out.dtype == torch.float32 and 0 < _rel(out, ref) < 2e-2


def test_float32_matches_float64():
    idx, x = _random_grid(11)
    conv = SparseConv(3, 4, 3)
    out32 = conv(SparseTensor.from_coords(idx, x.float())).feats
    out64 = conv.double()(SparseTensor.from_coords(idx, x)).feats
    assert _rel(out32.double(), out64) < 1e-5


def test_matches_open3d_sparseconv():
    ml3d = pytest.importorskip("open3d.ml.torch")
    k = 3
    offs = kernel_offsets(k)
    # Delta inputs: one active voxel at the origin, one-hot kernel entry m -> find which offset m is.
    perm = []
    origin = torch.zeros(1, 3) + 0.5
    outs = torch.tensor(offs, dtype=torch.float32) + 0.5
    for m in range(k**3):
        layer = ml3d.layers.SparseConv(1, 1, [k, k, k], use_bias=False)
        with torch.no_grad():
            layer.kernel.zero_()
            layer.kernel.view(-1)[m] = 1.0
        y = layer(torch.ones(1, 1), origin, outs, 1.0)
        hit = int(torch.nonzero(y[:, 0]).item())
        # our out[p] = sum_d in[p + d] W[d]; input at 0 reaches output p through d = -p
        perm.append(offs.index(tuple(-v for v in offs[hit])))
    assert sorted(perm) == list(range(k**3))

    idx, x = _random_grid(13, c=4)
    x = x.float()
    conv = SparseConv(4, 5, k)
    layer = ml3d.layers.SparseConv(4, 5, [k, k, k], use_bias=False)
    with torch.no_grad():
        layer.kernel.copy_(conv.weight[perm].reshape(k, k, k, 4, 5))
    pos = idx.float() + 0.5
    ref = layer(x, pos, pos, 1.0)
    out = conv(SparseTensor.from_coords(idx, x)).feats
    assert _rel(out.double(), ref.double()) < 1e-5
