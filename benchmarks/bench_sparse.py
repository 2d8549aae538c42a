"""Benchmark the pure-PyTorch sparse core against open3d-ml SparseConv, and HDBSCAN backends.

Prints one table: a 32->32 k=3 layer and the full HAPT3D network (forward, forward+backward) at 100 k and
400 k voxels of an orchard-like scan, the machine's float32 GEMM rate, and the network's FLOPs so the
ratio to the roofline is visible. ``--quick`` runs only 100 k voxels (and fewer repeats).

    OMP_WAIT_POLICY=PASSIVE python benchmarks/bench_sparse.py --threads 2 [--quick] [--no-network]
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")  # must precede the torch import (see sparse-conv notes)

import numpy as np  # noqa: E402
import torch  # noqa: E402

from orchard_yield.nn.config import ModelConfig  # noqa: E402
from orchard_yield.nn.model import HAPT3D, count_parameters  # noqa: E402
from orchard_yield.nn.sparse import (  # noqa: E402
    KernelMapCache,
    SparseConv,
    SparseConvTranspose,
    SparseTensor,
    compute_dtype,
)


def _scene(r: int, rng: np.random.Generator) -> np.ndarray:
    parts = []
    length = 8 * r
    for t in range(4):
        cx = r + 2 * r * t
        hz = int(1.3 * r)
        g = np.mgrid[-r : r + 1, -r : r + 1, -hz : hz + 1].reshape(3, -1).T
        inside = (g[:, 0] / r) ** 2 + (g[:, 1] / r) ** 2 + (g[:, 2] / (1.3 * r)) ** 2 <= 1
        g = g[inside & (rng.uniform(size=len(g)) < 0.8)]
        parts.append(g + [cx, 0, int(2.6 * r)])
        parts.append(np.mgrid[-2:3, -2:3, 0 : int(1.4 * r)].reshape(3, -1).T + [cx, 0, 0])
    gx, gy = np.mgrid[-r : length + r, -2 * r : 2 * r].reshape(2, -1)
    parts.append(np.c_[gx, gy, np.zeros_like(gx)])
    parts.append(np.c_[gx, gy, -np.ones_like(gx)])
    return np.unique(np.concatenate(parts), axis=0)


def orchard_like_coords(n_target: int, seed: int = 0) -> np.ndarray:
    """Integer voxel coordinates of a row of 4 trees: volumetric canopies (80 % filled, ~21 neighbours
    per voxel at k=3, like the TLS scans of the sparse-conv study), trunks, a 2-voxel ground layer.
    Sized to ``n_target`` voxels by the canopy radius, then trimmed at the row's end (keeps density)."""
    r = max(4, int((n_target / 13.0) ** (1 / 3)))
    while len(_scene(r, np.random.default_rng(seed))) < n_target:
        r += 1
    c = _scene(r, np.random.default_rng(seed))[:n_target]  # sorted by x: drops the far end of the row
    return c.astype(np.int32)


def timeit(fn, reps: int) -> float:
    ts = []
    for _ in range(reps):
        t = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t)
    return statistics.median(ts)


def gemm_rate(m: int, k: int, n: int, reps: int = 3) -> float:
    a, b = torch.randn(m, k), torch.randn(k, n)
    torch.mm(a, b)
    return 2 * m * k * n / timeit(lambda: torch.mm(a, b), reps) / 1e9


def network_flops(model: HAPT3D, batch: dict) -> tuple[float, float]:
    """(useful, executed) FLOPs of one forward pass: useful counts only existing neighbour pairs, executed
    includes the sentinel (zero) rows of the gathered matrices."""
    tot = {"useful": 0.0, "exec": 0.0}

    def hook(mod, inp, out):
        x = inp[0]
        cin, cout = mod.c_in, mod.c_out
        if isinstance(mod, SparseConvTranspose):
            nc = len(x)
            tot["useful"] += 2.0 * len(out) * cin * cout
            tot["exec"] += 2.0 * nc * 8 * cin * cout
        elif mod.stride == 2:
            tot["useful"] += 2.0 * len(x) * cin * cout
            tot["exec"] += 2.0 * len(out) * 8 * cin * cout
        elif mod.kernel == 1:
            tot["useful"] += 2.0 * len(x) * cin * cout
            tot["exec"] += 2.0 * len(x) * cin * cout
        else:
            t = x.cache.table(x.stride, mod.kernel)
            tot["useful"] += 2.0 * float((t < len(x)).sum()) * cin * cout
            tot["exec"] += 2.0 * t.numel() * cin * cout

    hs = [
        m.register_forward_hook(hook)
        for m in model.modules()
        if isinstance(m, SparseConv | SparseConvTranspose)
    ]
    with torch.no_grad():
        model.eval()(batch)
    for h in hs:
        h.remove()
    return tot["useful"], tot["exec"]


def bench_layer(coords: np.ndarray, reps: int, rows: list, label: str) -> None:
    n = len(coords)
    ct = torch.from_numpy(coords)
    t0 = time.perf_counter()
    cache = KernelMapCache(ct)
    table = cache.table(1, 3)
    cache.reverse_table(1, 3)
    t_map = time.perf_counter() - t0
    nbrs = float((table < n).sum(1).float().mean())
    torch.manual_seed(0)
    conv = SparseConv(32, 32, 3)
    x = torch.randn(n, 32)
    xs = SparseTensor(x, 1, cache)
    with torch.no_grad():
        conv(xs)
    fwd = timeit(lambda: conv(xs), reps)

    def fb():
        xg = x.clone().requires_grad_(True)
        conv(SparseTensor(xg, 1, cache)).feats.sum().backward()

    fb()
    fwdbwd = timeit(fb, reps)
    rows.append((f"one 32->32 k=3 layer, {label} ({nbrs:.1f} nbrs/voxel)", "ours (maps cached)", fwd, fwdbwd))
    rows.append((f"  kernel map build, {label}", "ours", t_map, None))
    try:
        import open3d.ml.torch as ml3d
    except Exception as e:  # noqa: BLE001 - any import failure means "not installed here"
        rows.append(
            (f"one 32->32 k=3 layer, {label}", f"open3d-ml: unavailable ({type(e).__name__})", None, None)
        )
        return
    layer = ml3d.layers.SparseConv(32, 32, [3, 3, 3], use_bias=False)
    pos = ct.float() + 0.5
    with torch.no_grad():
        layer(x, pos, pos, 1.0)
    o_f = timeit(lambda: layer(x, pos, pos, 1.0), max(1, reps // 2))

    def ofb():
        xg = x.clone().requires_grad_(True)
        layer(xg, pos, pos, 1.0).sum().backward()

    o_fb = timeit(ofb, max(1, reps // 2))
    rows.append((f"one 32->32 k=3 layer, {label}", "open3d-ml SparseConv 0.20", o_f, o_fb))


def bench_network(
    coords: np.ndarray, cfg: ModelConfig, reps: int, rows: list, label: str, gemm: float
) -> None:
    torch.manual_seed(0)
    model = HAPT3D(cfg)
    n = len(coords)
    batch = {"coords": torch.from_numpy(coords), "feats": torch.rand(n, 3), "positions": torch.rand(n, 3)}
    useful, executed = network_flops(model, batch)
    cache = KernelMapCache(batch["coords"])
    t0 = time.perf_counter()
    for s in (1, 2, 4, 8, 16):
        cache.table(s, 3)
        cache.reverse_table(s, 3)
    cache.table(1, cfg.stem_kernel)
    t_maps = time.perf_counter() - t0
    batch_c = dict(batch, kernel_maps=cache)
    model.eval()

    def fwd():
        with torch.no_grad():
            model(batch_c)

    f = timeit(fwd, reps)
    with torch.no_grad():
        ref = model(batch_c)

    def fwd_bf16():
        with torch.no_grad(), compute_dtype(torch.bfloat16):
            return model(batch_c)

    t = time.perf_counter()
    out_bf = fwd_bf16()
    f_bf = time.perf_counter() - t
    err = float((out_bf["semantic_logits"] - ref["semantic_logits"]).norm() / ref["semantic_logits"].norm())
    agree = float((out_bf["semantic_logits"].argmax(1) == ref["semantic_logits"].argmax(1)).float().mean())
    model.train()

    def fb():
        out = model(batch_c)
        (out["semantic_logits"].sum() + out["tree_embed"].sum() + out["inst_embed"].sum()).backward()

    fbt = timeit(fb, reps)
    name = f"HAPT3D w={cfg.width} stem k={cfg.stem_kernel} ({count_parameters(model) / 1e6:.2f} M), {label}"
    rows.append((name, "ours (maps cached)", f, fbt))
    rows.append((f"  same, convs in bfloat16 (logit rel. err {err:.1e}, argmax agree {100 * agree:.2f} %)",
                 "ours, compute_dtype(bfloat16)", f_bf, None))  # fmt: skip
    rows.append((f"  all kernel maps, {label}", "ours", t_maps, None))
    rows.append((
        f"  forward FLOPs {label}: {useful / 1e9:.0f} G useful / {executed / 1e9:.0f} G executed",
        f"{useful / f / 1e9:.0f} / {executed / f / 1e9:.0f} GFLOP/s = {100 * executed / f / 1e9 / gemm:.0f} % of GEMM",
        None, None,
    ))  # fmt: skip


def bench_hdbscan(rows: list) -> None:
    rng = np.random.default_rng(0)
    centres = rng.uniform(0, 1, (150, 3))
    x = np.concatenate([c + rng.normal(0, 0.004, (60, 3)) for c in centres] + [rng.uniform(0, 1, (3000, 3))])
    from orchard_yield.nn.postprocess import hdbscan_labels

    t = time.perf_counter()
    import hdbscan  # noqa: F401

    rows.append(("  import hdbscan", "", time.perf_counter() - t, None))
    a = hdbscan_labels(x, 30, "hdbscan")
    ta = timeit(lambda: hdbscan_labels(x, 30, "hdbscan"), 2)
    rows.append((f"HDBSCAN {len(x)} pts, {a.max()} clusters", "hdbscan", ta, None))
    try:
        t = time.perf_counter()
        import fast_hdbscan  # noqa: F401

        t_imp = time.perf_counter() - t
        t = time.perf_counter()
        b = hdbscan_labels(x, 30, "fast_hdbscan")
        t_first = time.perf_counter() - t
        tb = timeit(lambda: hdbscan_labels(x, 30, "fast_hdbscan"), 2)
        from sklearn.metrics import adjusted_rand_score

        ari = adjusted_rand_score(a, b)
        rows.append(("  import fast_hdbscan (numba; cached after 1st run)", "", t_imp, None))
        rows.append((f"  fast_hdbscan first call (JIT), ARI vs hdbscan {ari:.4f}", "", t_first, None))
        rows.append((f"HDBSCAN {len(x)} pts, {b.max()} clusters", "fast_hdbscan", tb, None))
    except ImportError:
        rows.append(("HDBSCAN", "fast_hdbscan: not installed", None, None))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--quick", action="store_true", help="100 k voxels only, fewer repeats")
    ap.add_argument("--no-network", action="store_true", help="skip the full-network rows")
    ap.add_argument("--hdbscan", action="store_true", help="also compare hdbscan and fast_hdbscan")
    ap.add_argument("--width", type=float, default=1.0)
    ap.add_argument("--network-max", type=int, default=400_000, help="largest scan for the full-network rows")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    reps = 3 if args.quick else 5
    rows: list = []
    g_big = gemm_rate(2048, 2048, 2048)
    g_dec = gemm_rate(100_000, 224, 96)
    print(
        f"torch {torch.__version__}, {args.threads} threads, OMP_WAIT_POLICY={os.environ.get('OMP_WAIT_POLICY')}"
    )
    print(f"float32 GEMM: 2048^3 {g_big:.0f} GFLOP/s; 100k x 224 x 96 {g_dec:.0f} GFLOP/s")
    sizes = [100_000] if args.quick else [100_000, 400_000]
    for n in sizes:
        coords = orchard_like_coords(n)
        label = f"{len(coords) / 1000:.0f} k voxels"
        bench_layer(coords, reps, rows, label)
        if not args.no_network and n <= args.network_max:
            cfg = ModelConfig(width=args.width, stem_kernel=5)
            bench_network(coords, cfg, 1, rows, label, g_big)
    if args.hdbscan:
        bench_hdbscan(rows)

    def fmt(v):
        return "" if v is None else f"{v:.3f} s"

    print()
    print("| case | implementation | forward | forward + backward |")
    print("|---|---|---|---|")
    for case, impl, f, fb in rows:
        print(f"| {case} | {impl} | {fmt(f)} | {fmt(fb)} |")
    load = os.getloadavg()
    print(f"\nload average during run: {load[0]:.1f} / {load[1]:.1f} (shared machine: timings are noisy)")
    sys.stdout.flush()


if __name__ == "__main__":
    main()
