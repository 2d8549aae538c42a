"""One tile through a model (the 15 s budget of a 300 k-point tile on 2 cores): `predict_tile`
wall time split into network and clustering, cold (first call in the process) and warm, for each
HDBSCAN backend side by side, with the tile's PQ / PQ_T against its ground truth; ``--views 1 4`` also
times segment's test-time augmentation (class probabilities over turned copies of the tile, with mIoU).

    python benchmarks/bench_model_tile.py [--points 300000] [--model PATH] [--threads 2] [--views 1 4]

The tile is `synth --sensor TLS --seed 500 --split test` (the model card's timing tile)."""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import machine, table  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--points", type=int, default=300_000)
    ap.add_argument("--model", type=str, default=None)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--backends", nargs="+", default=["hdbscan", "fast_hdbscan"])
    ap.add_argument("--views", nargs="+", type=int, default=[1], help="predict_tile's views (segment --views)")
    args = ap.parse_args()

    import torch

    from orchard_yield.nn.inference import load_model, predict_tile
    from orchard_yield.nn.resolve import default_model_path
    from orchard_yield.synth import generate_tile
    from orchard_yield.training.metrics import PanopticEvaluator

    torch.set_num_threads(args.threads)
    tile, _ = generate_tile(seed=500, sensor="TLS", n_points=args.points, split="test")
    path = Path(args.model) if args.model else default_model_path()
    model, cfg, _ = load_model(path)
    f = tile.fields
    rows = []
    for backend in args.backends:
        c = cfg.model_copy(update={"postprocess": cfg.postprocess.model_copy(update={"backend": backend})})
        for views in args.views:
            for call in ("cold", "warm") if views == args.views[0] else ("warm",):
                t: dict = {}
                w0 = time.perf_counter()
                pred = predict_tile(model, c, tile.xyz, tile.colors, timings=t, views=views)
                wall = time.perf_counter() - w0
                ev = PanopticEvaluator()
                ev.add(f["semantic"], f["instance"], f["tree"], pred["semantic"], pred["instance"], pred["tree"])
                m = ev.result()
                rows.append([backend + (" (model's)" if backend == cfg.postprocess.backend else ""), views, call,
                             f"{wall:.2f}", f"{t['network']:.2f}", f"{t['clustering']:.2f}", f"{t['n_voxels']:,}",
                             f"{100 * m.miou:.1f}", f"{100 * m.pq:.1f}", f"{100 * m.pq_tree:.1f}"])  # fmt: skip
    print(f"machine: {machine()}; model {path.name}; {len(tile):,} points; torch threads {args.threads}")
    print(table(["backend", "views", "call", "wall s", "network s", "clustering s", "voxels", "mIoU", "PQ", "PQ_T"],
                rows))  # fmt: skip


if __name__ == "__main__":
    main()
