"""PNG previews of a labeled tile: top and side views coloured by class, plus a side view in RGB."""

from __future__ import annotations

import os

import numpy as np

from orchard_yield.cloud import PointCloud
from orchard_yield.labels import CLASS_COLORS, CLASS_NAMES
from orchard_yield.runtime.files import atomic_path


def write_preview(path: str | os.PathLike, cloud: PointCloud, title: str = "", max_points: int = 150_000) -> None:
    """Top (x-y) and side (x-z) views coloured by ``semantic``, and the side view in RGB."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Patch

    n = len(cloud)
    idx = np.arange(n)
    if n > max_points:
        idx = np.sort(np.random.default_rng(0).choice(n, max_points, replace=False))
    xyz = cloud.xyz[idx]
    sem = cloud.fields["semantic"][idx]
    cls = CLASS_COLORS[sem] / 255.0
    rgb = cloud.colors[idx] / 255.0
    # draw small classes (apples, trunks, poles) last so they stay visible
    order = np.argsort(np.isin(sem, (3, 4, 5)), kind="stable")
    xr = np.ptp(xyz[:, 0]) or 1.0
    fig, axes = plt.subplots(3, 1, figsize=(12, 3 + 9 * (np.ptp(xyz[:, 2]) + 2 * np.ptp(xyz[:, 1])) / xr / 1.2),
                             gridspec_kw={"height_ratios": [np.ptp(xyz[:, 1]), np.ptp(xyz[:, 2]), np.ptp(xyz[:, 2])]})
    top = np.argsort(xyz[:, 2], kind="stable")  # higher points drawn over lower ones
    top = top[np.argsort(np.isin(sem[top], (3, 4, 5)), kind="stable")]
    side = np.argsort(-xyz[:, 1], kind="stable")  # viewer at -y: nearer points drawn last
    axes[0].scatter(xyz[top, 0], xyz[top, 1], c=cls[top], s=0.4, linewidths=0)
    axes[0].set_ylabel("y (m), top view")
    axes[1].scatter(xyz[side, 0], xyz[side, 2], c=cls[side], s=0.4, linewidths=0)
    axes[1].scatter(xyz[order][-1:, 0], xyz[order][-1:, 2], s=0)
    axes[1].set_ylabel("z (m), side view")
    axes[2].scatter(xyz[side, 0], xyz[side, 2], c=rgb[side], s=0.4, linewidths=0)
    axes[2].set_ylabel("z (m), RGB")
    for ax in axes:
        ax.set_aspect("equal")
        ax.set_facecolor("white")
    axes[2].set_xlabel("x (m)")
    axes[0].legend(handles=[Patch(color=CLASS_COLORS[k] / 255.0, label=CLASS_NAMES[k]) for k in range(1, 6)],
                   loc="upper right", fontsize=7, ncol=5)
    if title:
        axes[0].set_title(title, fontsize=9)
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=110, format="png", metadata={"Software": None})
    plt.close(fig)
