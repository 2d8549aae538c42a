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
echo "== per-tree counts ($WS/count/per_tree.csv), found vs true:"
.venv/bin/python examples/compare_truth.py "$WS"
echo
echo "== report: $WS/report/report.html"
