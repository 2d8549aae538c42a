#!/usr/bin/env bash
# The main job on the embedded example: UAV photos → reconstruct → tile → segment → count → report.
set -euo pipefail
cd "$(dirname "$0")/.."
OY=.venv/bin/orchard-yield
WS=${DEMO_WORKSPACE:-demo-workspace}/blockA_2026-08-20
export OMP_WAIT_POLICY=PASSIVE
echo "== orchard-yield demo: examples/uav_row (20 synthetic UAV photos with GPS) → $WS"
$OY run examples/uav_row/images -w "$WS" --pipeline pipelines/uav_flight.yaml
echo
echo "== per-tree counts ($WS/count/per_tree.csv):"
.venv/bin/python - "$WS" <<'PY'
import sys, pandas as pd
ws = sys.argv[1]
t = pd.read_csv(f"{ws}/count/per_tree.csv")
cols = [c for c in ("tree_id", "row", "x", "y", "n_fruits", "diameter_mean_mm", "yield_kg") if c in t.columns]
print(t[cols].to_string(index=False) if len(t) else "(no trees found)")
truth = pd.read_csv("examples/uav_row/truth/trees.csv")
print(f"\nground truth of the example: {len(truth)} trees, {int(truth.apples_total.sum())} apples in total")
PY
echo
echo "== report: $WS/report/report.html"
