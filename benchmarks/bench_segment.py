"""Segment-stage throughput (points/s) and peak memory per phase: load, voxelize, network, clustering,
stitching, write — on a synthetic orchard tiled like the `tile` stage does.

    python benchmarks/bench_segment.py [--sizes 1000000 10000000] [--predictor network|oracle]
                                       [--model PATH] [--device cpu|cuda] [--quick]

``network``: the HAPT3D network (``--model``, else the shipped model, else a randomly initialised
CPU-sized model: same cost, meaningless labels). ``oracle``: ground-truth labels read back from
the points (no network; measures tiling-independent work: stitching and writing at scale).
``--quick``: 100 k points through the network, 1 M through the oracle.

The phases run as the stage runs them (one tile at a time; stitching and writing through
memmaps of N); peak memory is the process RSS sampled every 5 ms during each phase."""

from __future__ import annotations

import argparse
import contextlib
import json
import shutil
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import machine, table  # noqa: E402

PHASES = ("load", "voxelize", "network", "clustering", "stitching", "write")


class RssSampler:
    """Peak resident memory per named phase (sampled from /proc/self/statm)."""

    def __init__(self) -> None:
        import os

        self.page = os.sysconf("SC_PAGE_SIZE")
        self.phase = "idle"
        self.peak: dict[str, float] = {}
        self._stop = threading.Event()
        self._t = threading.Thread(target=self._run, daemon=True)
        self._t.start()

    def rss_mb(self) -> float:
        with open("/proc/self/statm") as fh:
            return int(fh.read().split()[1]) * self.page / 2**20

    def _run(self) -> None:
        while not self._stop.is_set():
            self.mark()
            time.sleep(0.005)

    def mark(self) -> None:
        r = self.rss_mb()
        if r > self.peak.get(self.phase, 0.0):
            self.peak[self.phase] = r

    def set(self, phase: str) -> None:
        self.mark()
        self.phase = phase
        self.mark()

    def stop(self) -> None:
        self._stop.set()
        self._t.join()


def orchard(n: int, seed: int = 0, encode: bool = False):
    """A synthetic orchard of about ``n`` points: rows of trees (trunk, canopy, apples) over ground,
    UTM-sized coordinates. With ``encode`` the colours carry the labels (for the oracle)."""
    from orchard_yield.cloud import PointCloud
    from orchard_yield.labels import APPLE, CANOPY, GROUND, TRUNK

    rng = np.random.default_rng(seed)
    per_tree = 25_000
    n_trees = max(4, n // per_tree)
    rows = max(1, int(round(np.sqrt(n_trees / 6))))
    per_row = int(np.ceil(n_trees / rows))
    xs, ys = np.meshgrid(np.arange(per_row) * 1.0 + 0.5, np.arange(rows) * 3.5 + 1.0, indexing="ij")
    centres = np.stack([xs.ravel(), ys.ravel()], axis=1)[:n_trees]
    k = len(centres)
    n_ground = int(0.35 * n)
    n_trunk, n_apple_pts = int(0.05 * n / k), 60
    n_apples = max(1, int(0.08 * n / k / n_apple_pts))
    n_canopy = max(1, n // k - n_trunk - n_apples * n_apple_pts - n_ground // k)
    parts = []
    lo, hi = centres.min(axis=0) - 1.0, centres.max(axis=0) + 1.0
    g = rng.uniform(lo, hi, (n_ground, 2))
    parts.append((np.c_[g, 0.05 * np.sin(g[:, 0])], np.full(n_ground, GROUND), 0, 0))
    inst = 0
    for t, (cx, cy) in enumerate(centres, start=1):
        inst += 1
        a = rng.uniform(0, 2 * np.pi, n_trunk)
        trunk = np.c_[cx + 0.04 * np.cos(a), cy + 0.04 * np.sin(a), rng.uniform(0.05, 1.5, n_trunk)]
        parts.append((trunk, np.full(n_trunk, TRUNK), inst, t))
        d = rng.normal(size=(n_canopy, 3))
        d *= rng.uniform(0.3, 0.7, (n_canopy, 1)) / np.linalg.norm(d, axis=1, keepdims=True)
        parts.append((d * [1, 1, 1.4] + [cx, cy, 2.0], np.full(n_canopy, CANOPY), 0, 0))
        for _ in range(n_apples):
            inst += 1
            c = np.array([cx, cy, 2.0]) + rng.uniform(-0.6, 0.6, 3) * [1, 1, 1.2]
            s = rng.normal(size=(n_apple_pts, 3))
            s *= 0.04 / np.linalg.norm(s, axis=1, keepdims=True)
            parts.append((c + s, np.full(n_apple_pts, APPLE), inst, t))
    xyz = np.concatenate([p[0] for p in parts])
    sem = np.concatenate([p[1] for p in parts]).astype(np.int64)
    ins = np.concatenate([np.full(len(p[0]), p[2]) for p in parts]).astype(np.int64)
    tre = np.concatenate([np.full(len(p[0]), p[3]) for p in parts]).astype(np.int64)
    if encode:
        v = (sem << 21) | ((ins % 2048) << 10) | (tre % 1024)
        rgb = np.stack([(v >> 16) & 255, (v >> 8) & 255, v & 255], axis=1).astype(np.uint8)
    else:
        from orchard_yield.labels import CLASS_COLORS

        rgb = np.clip(CLASS_COLORS[sem] + rng.normal(0, 20, (len(sem), 3)), 0, 255).astype(np.uint8)
    return PointCloud.from_absolute(xyz + [361000.0, 5621000.0, 110.0], rgb)


def oracle(xyz_local, rgb, ground_z=None):
    """Ground truth from the colours (see ``orchard(encode=True)``), ids as the tile sees them."""
    v = (rgb[:, 0].astype(np.int64) << 16) | (rgb[:, 1].astype(np.int64) << 8) | rgb[:, 2]
    sem = (v >> 21).astype(np.int32)
    return {"semantic": sem, "confidence": np.ones(len(sem), np.float32),
            "instance": ((v >> 10) & 2047).astype(np.int32), "tree": (v & 1023).astype(np.int32)}  # fmt: skip


def bench_one(n: int, predictor: str, model_path: Path | None, device: str, tmp: Path) -> dict:
    from orchard_yield.geometry.stitch import TilePos, compact_labels, stitch
    from orchard_yield.io import write_cloud
    from orchard_yield.runtime.files import load_npz, save_npz
    from orchard_yield.stages.segment import SegmentOptions, _write_outputs
    from orchard_yield.stages.tile import TileOptions, load_tile, run_tile

    cloud = orchard(n, encode=predictor == "oracle")
    n = len(cloud)
    src = tmp / "cloud.ply"
    write_cloud(src, cloud)
    del cloud
    ws = tmp / "ws"
    t0 = time.perf_counter()
    run_tile(src, ws, TileOptions())
    t_tile = time.perf_counter() - t0
    import pandas as pd

    tiles = pd.read_parquet(ws / "tile" / "tiles.parquet").sort_values("tile_id").to_dict("records")
    net = None
    if predictor == "network":
        import torch

        from orchard_yield.nn.inference import load_model
        from orchard_yield.nn.postprocess import cluster_instances
        from orchard_yield.nn.preprocess import prepare_tile

        net = load_model(model_path, device)
    rss = RssSampler()
    secs = dict.fromkeys(PHASES, 0.0)

    @contextlib.contextmanager
    def phase(name: str):
        rss.set(name)
        t = time.perf_counter()
        try:
            yield
        finally:
            secs[name] += time.perf_counter() - t
            rss.set("idle")

    units = tmp / "units"
    units.mkdir()
    files = [ws / "tile" / r["file"] for r in tiles]
    voxels = 0
    t_all = time.perf_counter()
    for k, f in enumerate(files):
        with phase("load"):
            tile = load_tile(f)
        if net is not None:
            model, cfg, _ = net
            with phase("voxelize"):
                batch = prepare_tile(tile["xyz"], tile["rgb"], cfg)
            voxels += batch.n_voxels
            with phase("network"), torch.inference_mode():
                out = model(batch.to(device))
                prob = torch.softmax(out["semantic_logits"].float(), 1)
                conf, cls = prob[:, 1:].max(1)
                sem_v, conf_v = (cls + 1).to(torch.int32).cpu().numpy(), conf.cpu().numpy()
                ie, te = out["inst_embed"].float().cpu().numpy(), out["tree_embed"].float().cpu().numpy()
                del out, prob
            with phase("clustering"):
                vox_xyz = batch.positions.numpy().astype(np.float64) * batch.scale + batch.centre
                inst_v, tree_v, _ = cluster_instances(sem_v, ie, te, vox_xyz, cfg.postprocess)
            inv = batch.inverse.numpy()
            pred = {"semantic": sem_v[inv], "confidence": conf_v[inv], "instance": inst_v[inv], "tree": tree_v[inv]}
        else:
            with phase("network"):
                pred = oracle(tile["xyz"], tile["rgb"])
        unit = {"point_index": tile["point_index"], "border_distance": tile["border_distance"],
                "semantic": pred["semantic"].astype(np.int32), "confidence": pred["confidence"].astype(np.float32),
                "instance": compact_labels(pred["instance"]), "tree": compact_labels(pred["tree"])}  # fmt: skip
        with phase("write"):
            save_npz(units / f"{k}.npz", **unit)
        del tile, pred, unit
    mm_dir = tmp / "mm"
    mm_dir.mkdir()

    def mm(name, dtype, shape):
        return np.lib.format.open_memmap(mm_dir / f"{name}.npy", mode="w+", dtype=dtype, shape=shape)

    with phase("stitching"):
        out = {k: mm(k, dt, (n,)) for k, dt in (("semantic", np.int32), ("confidence", np.float32),
               ("instance", np.int32), ("tree", np.int32), ("owner", np.int32), ("best", np.float32))}  # fmt: skip
        xyz_mm, rgb_mm = mm("xyz", np.float64, (n, 3)), mm("rgb", np.uint8, (n, 3))
        xyz_mm[:] = np.nan

        def on_owned(k, unit, mine):
            t = load_tile(files[k])
            idx = unit["point_index"][mine]
            xyz_mm[idx] = t["xyz"][mine] + t["offset"]
            rgb_mm[idx] = t["rgb"][mine]

        rep = stitch([TilePos(r["tile_id"], int(r["i"]), int(r["j"])) for r in tiles],
                     lambda k: load_npz(units / f"{k}.npz"), n, out, on_owned=on_owned)  # fmt: skip
    outdir = tmp / "out"
    outdir.mkdir()
    with phase("write"):
        res = _write_outputs(outdir, n, out, xyz_mm, rgb_mm, SegmentOptions())
    total = time.perf_counter() - t_all
    rss.stop()
    return {"points": n, "tiles": len(tiles), "voxels": voxels, "tile_s": t_tile, "total_s": total,
            "secs": secs, "peak_mb": {p: rss.peak.get(p, float("nan")) for p in PHASES},
            "objects": rep.objects, "instances": len(res["_table"]), "predictor": predictor}  # fmt: skip


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--sizes", type=int, nargs="+", default=[1_000_000, 10_000_000])
    ap.add_argument("--predictor", choices=["network", "oracle"], default="network")
    ap.add_argument("--model", type=Path, default=None)
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--quick", action="store_true", help="100 k points with the network, 1 M with the oracle")
    ap.add_argument("--json", type=Path, default=None, help="also write the results as JSON")
    args = ap.parse_args()
    runs = [(n, args.predictor) for n in args.sizes]
    if args.quick:
        runs = [(100_000, "network"), (1_000_000, "oracle")]
    model_note = ""
    model_path = args.model
    tmp_model = None
    if any(p == "network" for _, p in runs) and model_path is None:
        from orchard_yield.nn.resolve import default_model_path

        model_path = default_model_path()
        if not model_path.exists():
            import torch

            from orchard_yield.nn.config import load_model_config
            from orchard_yield.nn.inference import save_model
            from orchard_yield.nn.model import HAPT3D

            torch.manual_seed(0)
            cfg = load_model_config(Path(__file__).resolve().parents[1] / "configs" / "model" / "hapt3d_cpu.yaml")
            tmp_model = Path(tempfile.mkdtemp(prefix="bench_seg_model_"))
            model_path = tmp_model / "random.pt"
            save_model(model_path, HAPT3D(cfg), cfg)
            model_note = " (no shipped model: randomly initialised hapt3d_cpu.yaml weights, same cost)"
    print(f"machine: {machine()}; device {args.device}; model {model_path}{model_note}")
    rows, results = [], []
    for n, pred in runs:
        tmp = Path(tempfile.mkdtemp(prefix="bench_seg_"))
        try:
            r = bench_one(n, pred, model_path, args.device, tmp)
        finally:
            shutil.rmtree(tmp, ignore_errors=True)
        results.append(r)
        for p in PHASES:
            s = r["secs"][p]
            rate = f"{r['points'] / s:,.0f}" if s > 0 else "-"
            rows.append([f"{r['points']:,}", pred, p, f"{s:.2f}", rate, f"{r['peak_mb'][p]:,.0f}"])
        rows.append([f"{r['points']:,}", pred, "**total**", f"{r['total_s']:.2f}",
                     f"{r['points'] / r['total_s']:,.0f}", f"{max(r['peak_mb'].values()):,.0f}"])  # fmt: skip
        print(f"{r['points']:,} points, {r['tiles']} tiles, tile stage {r['tile_s']:.1f} s, "
              f"{r['objects']} objects, {r['instances']} instance rows", flush=True)  # fmt: skip
    print(table(["points", "predictor", "phase", "seconds", "points/s", "peak RSS MiB"], rows))
    if args.json:
        args.json.write_text(json.dumps(results, indent=2, default=float))
    if tmp_model is not None:
        shutil.rmtree(tmp_model, ignore_errors=True)


if __name__ == "__main__":
    main()
