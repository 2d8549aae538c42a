"""Read + tile + voxelize throughput, side by side with Open3D's voxel_down_sample on the same cloud.

    python benchmarks/bench_tile.py [--sizes 1000000 10000000] [--voxel 0.02]
"""

from __future__ import annotations

import argparse
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import machine, table  # noqa: E402


def make_orchard_like(n: int, seed: int = 0):
    from orchard_yield.cloud import PointCloud

    rng = np.random.default_rng(seed)
    # rows of canopy blobs over a ground plane, UTM-sized coordinates
    side = np.sqrt(n / 25_000.0) * 10.0
    xyz = rng.random((n, 3)) * [side, side, 3.5] + [361000.0, 5621000.0, 110.0]
    rgb = rng.integers(0, 256, (n, 3)).astype(np.uint8)
    return PointCloud.from_absolute(xyz, rgb, {"semantic": rng.integers(0, 6, n)})


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--sizes", type=int, nargs="+", default=[1_000_000, 10_000_000])
    ap.add_argument("--voxel", type=float, default=0.02)
    ap.add_argument("--tile-size", type=float, default=8.0)
    args = ap.parse_args()

    import open3d as o3d

    from orchard_yield.geometry.voxel import voxelize
    from orchard_yield.io import read_cloud, write_cloud
    from orchard_yield.stages.tile import TileOptions, run_tile

    rows = []
    tmp = Path(tempfile.mkdtemp(prefix="bench_tile_"))
    try:
        for n in args.sizes:
            cloud = make_orchard_like(n)
            src = tmp / f"c{n}.laz"
            write_cloud(src, cloud)
            t0 = time.perf_counter()
            c = read_cloud(src)
            t_read = time.perf_counter() - t0
            t0 = time.perf_counter()
            run_tile(src, tmp / f"ws{n}", TileOptions.build(tile_size=args.tile_size))
            t_tile = time.perf_counter() - t0
            t0 = time.perf_counter()
            v = voxelize(c.xyz, args.voxel)
            t_vox = time.perf_counter() - t0
            pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(c.xyz))
            pcd.colors = o3d.utility.Vector3dVector(c.rgb / 255.0)
            t0 = time.perf_counter()
            down = pcd.voxel_down_sample(args.voxel)
            t_o3d = time.perf_counter() - t0
            rows.append([f"{n:,}", f"{n / t_read / 1e6:.2f}", f"{n / t_tile / 1e6:.2f}", f"{n / t_vox / 1e6:.2f}",
                         f"{n / t_o3d / 1e6:.2f}", f"{len(v):,}", f"{len(down.points):,}"])  # fmt: skip
            shutil.rmtree(tmp / f"ws{n}")
            src.unlink()
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    print(f"machine: {machine()}; voxel {args.voxel} m; tile {args.tile_size} m; M points/s")
    print(table(["points", "read LAZ", "tile stage (read+tile+voxelize, LAZ)", "voxelize (ours, with point map)",
                 "Open3D voxel_down_sample", "voxels (ours)", "voxels (Open3D)"], rows))  # fmt: skip


if __name__ == "__main__":
    main()
