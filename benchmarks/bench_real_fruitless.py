"""False fruits on real clouds without fruit: the forest scans under ``../shared/data/clouds`` (issue 16).

    python benchmarks/bench_real_fruitless.py WORK [--data ../shared/data/clouds] [--model M]
        [--colourless-model C] [--tag NAME]

Every ``*.laz`` there is a conifer forest (lidR, spanner; see that folder's README): no apple anywhere,
so every fruit the count stage reports is a false one. Each cloud runs as a user runs it
(``segment -w WORK/<tag>/<name> CLOUD`` then ``count --per-tree``; coloured clouds get the colour model,
the others the colourless one, as ``segment`` chooses), and the table gives the fruits counted, the
trees found and the fruits per 100 m² of the cloud's ground (its xy bounding box). Resumable: finished
stages are skipped."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import cli, machine, table  # noqa: E402

HERE = Path(__file__).resolve().parents[1]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("work", type=Path)
    ap.add_argument("--data", type=Path, default=HERE.parent / "shared" / "data" / "clouds")
    ap.add_argument("--model", type=Path)
    ap.add_argument("--colourless-model", type=Path)
    ap.add_argument("--tag", default="shipped")
    a = ap.parse_args()
    import laspy

    clouds = sorted(a.data.glob("**/*.laz"))
    if not clouds:
        raise SystemExit(f"no .laz clouds under {a.data}")
    rows = []
    for path in clouds:
        ws = a.work / a.tag / path.stem
        opts = (["--model", str(a.model)] if a.model else []) + (
            ["--colourless-model", str(a.colourless_model)] if a.colourless_model else [])
        cli("segment", "-w", str(ws), str(path), *opts)
        cli("count", "-w", str(ws), "--per-tree")
        summary = json.loads((ws / "count" / "summary.json").read_text())
        seg = json.loads((ws / "segment" / "manifest.json").read_text())
        with laspy.open(path) as f:
            h = f.header
        area = float((h.maxs[0] - h.mins[0]) * (h.maxs[1] - h.mins[1]))
        choice = seg.get("extra", {}).get("model_choice") or {}
        choice = Path(choice["model"]).name if "model" in choice else "colour model"
        rows.append([path.name, h.point_count, choice, summary.get("trees"), summary.get("fruits"),
                     f"{100.0 * summary.get('fruits', 0) / max(area, 1e-9):.2f}", f"{area:.0f}"])
        print(rows[-1], flush=True)
    print(f"\n{a.tag}: {a.model or 'shipped model'}, {a.colourless_model or 'shipped colourless model'}; {machine()}")
    print(table(["cloud", "points", "model", "trees", "false fruits", "per 100 m²", "area m²"], rows))


if __name__ == "__main__":
    main()
