"""Found vs true, tree by tree, for the embedded example (`make demo`).

The example's truth (``truth/trees.csv``) is in the synthetic scene's frame; the reconstructed cloud
is georeferenced from the photos' GPS. The photos' GPS positions are the scene's camera centres
(``orchard_yield.synth.images`` wrote them), so a similarity fit of those centres onto the
reconstructed camera centres maps the true trunks into the cloud's frame.

    python examples/compare_truth.py WORKSPACE
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pandas as pd

HERE = Path(__file__).resolve().parent / "uav_row"


def scene_camera_centres() -> dict[str, np.ndarray]:
    from orchard_yield.synth.images import GPS_ORIGIN

    lat0, lon0, alt0 = GPS_ORIGIN
    r = 6378137.0
    g = pd.read_csv(HERE / "images" / "gps.csv")
    x = np.radians(g["lon"] - lon0) * r * np.cos(np.radians(lat0))
    y = np.radians(g["lat"] - lat0) * r
    return {n: np.array([a, b, c - alt0]) for n, a, b, c in zip(g["name"], x, y, g["alt"])}


def similarity(src: np.ndarray, dst: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
    """Umeyama: scale, rotation, translation with dst ≈ s·R·src + t."""
    ms, md = src.mean(0), dst.mean(0)
    a, b = src - ms, dst - md
    u, d, vt = np.linalg.svd(b.T @ a / len(src))
    e = np.eye(3)
    e[2, 2] = np.sign(np.linalg.det(u @ vt))
    rot = u @ e @ vt
    s = float(np.trace(np.diag(d) @ e) / (a**2).sum(1).mean())
    return s, rot, md - s * rot @ ms


def main(ws: Path) -> None:
    import pycolmap
    from scipy.optimize import linear_sum_assignment

    rec = pycolmap.Reconstruction(str(ws / "reconstruct" / "sparse"))
    offset = np.array(json.loads((ws / "reconstruct" / "report.json").read_text()).get("offset", [0, 0, 0]), float)
    scene = scene_camera_centres()
    names = [im.name for im in rec.images.values() if im.name in scene]
    if len(names) < 3:
        print("(too few registered photos to compare with the truth)")
        return
    got = np.array([rec.images[i].projection_center() for i in rec.images if rec.images[i].name in scene]) + offset
    src = np.array([scene[n] for n in names])
    s, rot, t = similarity(src, got)
    truth = pd.read_csv(HERE / "truth" / "trees.csv")
    tb = truth[["trunk_base_x", "trunk_base_y", "trunk_base_z"]].to_numpy() @ (s * rot).T + t
    pt = pd.read_csv(ws / "count" / "per_tree.csv")
    spacing = float(np.median(np.diff(np.sort(truth["trunk_base_x"])))) * s
    rows = []
    match = {}
    if len(pt):
        d = np.hypot(tb[:, None, 0] - pt["x"].to_numpy()[None], tb[:, None, 1] - pt["y"].to_numpy()[None])
        ti, pi = linear_sum_assignment(d)
        match = {int(a): int(b) for a, b in zip(ti, pi) if d[a, b] <= spacing / 2}
    for k, tr in truth.iterrows():
        j = match.get(k)
        found = pt.iloc[j] if j is not None else None
        rows.append({
            "true tree": int(tr["tree_id"]), "found as": int(found["tree_id"]) if found is not None else "-",
            "position error m": round(float(np.hypot(*(tb[k, :2] - found[["x", "y"]].to_numpy(float)))), 2)
            if found is not None else "-",
            "fruits found": int(found["n_fruits"]) if found is not None else 0,
            "fruits visible (true)": int(tr["apples_visible"]), "apples on the tree (true)": int(tr["apples_total"]),
            "kg found": round(float(found["yield_kg"]), 1) if found is not None else 0.0,
        })  # fmt: skip
    print(pd.DataFrame(rows).to_string(index=False))
    # the photos also see the neighbouring rows and the row's continuation (trees without truth): compare
    # inside the labelled trees' strip (their row ± 1 m, first to last trunk ± half a spacing)
    u = (tb[-1, :2] - tb[0, :2]) / np.linalg.norm(tb[-1, :2] - tb[0, :2])
    rel = pt[["x", "y"]].to_numpy(float) - tb[0, :2] if len(pt) else np.zeros((0, 2))
    along, across = rel @ u, rel @ np.array([-u[1], u[0]])
    length = float((tb[-1, :2] - tb[0, :2]) @ u)
    inside = (along >= -spacing / 2) & (along <= length + spacing / 2) & (np.abs(across) <= 1.0)
    rows_in = pt.loc[inside, "row"].nunique() if len(pt) else 0
    print(f"\nin the labelled strip: {int(inside.sum())} trees in {rows_in} row(s) found, the example has "
          f"{len(truth)} in 1; {len(match)} of them matched a true trunk within half a spacing")
    print(f"whole cloud: {len(pt)} trees in {pt['row'].nunique() if len(pt) else 0} rows (the photos see the "
          f"neighbouring rows and the row's continuation, which have no truth); true trunks mapped into the "
          f"cloud with the photos' GPS (similarity scale {s:.3f})")  # fmt: skip
    seen, total = int(truth["apples_visible"].sum()), int(truth["apples_total"].sum())
    found = int(sum(r["fruits found"] for r in rows))
    from orchard_yield.stages.count import fruit_mass_g

    kg_true = float((truth["apples_total"] * fruit_mass_g(truth["mean_apple_diameter_m"].to_numpy())).sum() / 1000)
    kg_found = float(sum(r["kg found"] for r in rows))
    sized = pt["diameter_tree_mm"].iloc[[match[k] for k in sorted(match)]].to_numpy(float) if match else []
    print(f"fruit: {found} found on the labelled trees; the photos show {seen} of their {total} apples with at "
          f"least 5 pixels in some image; {kg_found:.1f} kg found against about {kg_true:.1f} kg on them "
          f"(true mean diameter {1000 * truth['mean_apple_diameter_m'].mean():.0f} mm"
          + (f", found {np.nanmean(sized):.0f} mm)" if len(sized) and np.isfinite(sized).any() else ")"))
    if seen < 0.1 * total:  # e.g. from 20 m at 640x480 a 63 mm apple is about 2 pixels across
        print("  so this example shows the flow and the trees, not a fruit count: counting fruit from the air "
              "needs a lower flight or a finer camera")  # fmt: skip


if __name__ == "__main__":
    main(Path(sys.argv[1]))
