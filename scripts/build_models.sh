#!/usr/bin/env bash
# Rebuild every shipped model from the repository: data generation with fixed seeds, training,
# tuning and evaluation (issue 16). Resumable: finished data sets and trained runs are skipped,
# an interrupted training continues from its last.pt.
#
#   scripts/build_models.sh [data|shipped|random|wide|mixed|fruitless|colourless|verifier|eval|all]   (default: all)
#
# Environment:
#   ROOT   data root (default data/synth-build); RUNS  run folder (default runs/build)
#   SIZE   full (default) or tiny: 1 tile per sensor and split at 3000 points (a smoke test of
#          the data part, seconds per tile; training a tiny set proves nothing)
#   PY     python interpreter (default python); extra `train` options in TRAIN_OPTS (e.g. --epochs 1)
#   SENSORS  subset of "TLS UAV UGV SFM" (smoke tests only; the shipped models use all four)
#
# Data sets (docs/synth.md), HOPS layout <root>/<split>/<SENSOR>/*.ply:
#   $ROOT/shipped     the 0.1.0 default model's data (docs/model-card.md; its `--random` is now
#                     `--random-sensor`)
#   $ROOT/random      synth --random (ranges.yaml): train / val / test, every sensor, with intensity
#   $ROOT/shifted     synth --random --ranges shifted: test only (the held-out ranges)
#   $ROOT/nocolor     the TLS and UGV tiles of $ROOT/random/test again, without colour
#                     (same seeds, same scenes): the colourless test
#   $ROOT/fruitless   synth --random --ranges configs/synth/fruitless.yaml: train / val / test, no fruit anywhere
#   $ROOT/nocolor_fruitless  its TLS and UGV test orchards again, without colour
#   $ROOT/fmix        links: shipped/train + fruitless/train + the first 6 random/train tiles per sensor;
#                     val = fruitless/val + shipped/val (the fruitless experiment's data)
#   $ROOT/vmix        links: the first 10 random/train tiles per sensor + verifier/train + the first 4
#                     fruitless/train tiles; val = random/val + verifier/val + fruitless/val (the fruit verifier's data)
# Models: $RUNS/shipped (the 0.1.0 default.pt recipe), $RUNS/random150 (issue 16 colour model,
# configs/train/random_cpu.yaml), $RUNS/wide/wide.pt (orchard_yield/models/wide.pt: default.pt fine-tuned
# with wider augmentations, configs/train/wide_cpu.yaml), $RUNS/mixed (an experiment: the same on both
# train sets, configs/train/wide_mixed_cpu.yaml), $RUNS/fruitless/fruitless.pt (an experiment: wide.pt
# fine-tuned with fruitless orchards, configs/train/wide_fruitless_cpu.yaml, on $ROOT/fmix; the target
# also makes all of $ROOT/random for its 6 tiles per sensor), $RUNS/colourless (configs/train/colourless_cpu.yaml, input
# geometry + intensity; skipped on an older checkout without `model.input_features`),
# $RUNS/verifier/fruit_verifier.json (the count stage's fruit verifier, orchard_yield/models/fruit_verifier.json:
# gradient-boosted trees on default.pt's apple instances of $ROOT/vmix, tree prior 20; docs/model-card.md
# "Fruit verifier" and "A colour cue that transfers").
set -euo pipefail
cd "$(dirname "$0")/.."

ROOT=$(realpath -m "${ROOT:-data/synth-build}")
RUNS=$(realpath -m "${RUNS:-runs/build}")
SIZE=${SIZE:-full}
PY=${PY:-python}
TRAIN_OPTS=${TRAIN_OPTS:-}
OY="$PY -m orchard_yield.cli"
SENSORS=${SENSORS:-TLS UAV UGV SFM}  # a subset only to smoke-test the script
WHAT=${1:-all}

if [[ $SIZE == tiny ]]; then
  scale() { echo 1; }
  pts() { echo 3000; }
elif [[ $SIZE == full ]]; then
  scale() { echo "$1"; }
  pts() { echo "$1"; }
else
  echo "SIZE must be full or tiny (got '$SIZE')" >&2
  exit 2
fi

# gen ROOT SPLIT SENSOR TILES SEED POINTS [synth options...]: skipped when its last tile exists
gen() {
  local root=$1 split=$2 sensor=$3 tiles=$4 seed=$5 points=$6
  shift 6
  local s
  s=$(echo "$sensor" | tr '[:upper:]' '[:lower:]')
  local last
  last=$(printf '%04d' $((tiles - 1)))
  if compgen -G "$root/$split/$sensor/synth_*${s}_s${seed}_${last}.ply" >/dev/null; then
    echo "up to date: $root/$split/$sensor seed $seed ($tiles tiles)"
    return
  fi
  $OY synth "$root" --sensor "$sensor" --tiles "$tiles" --seed "$seed" --split "$split" --points "$points" "$@"
}

data_shipped() {  # docs/model-card.md, "Training data" (stage 1 + stage 2)
  local r=$ROOT/shipped
  gen "$r" train TLS "$(scale 20)" 100 "$(pts 100000)"
  for s in $SENSORS; do gen "$r" train "$s" "$(scale 5)" 200 "$(pts 100000)" --random-sensor; done
  gen "$r" val TLS "$(scale 4)" 300 "$(pts 100000)"
  for s in $SENSORS; do gen "$r" test "$s" "$(scale 3)" 400 "$(pts 150000)"; done
  for s in $SENSORS; do
    [[ $s == TLS ]] && continue
    gen "$r" train "$s" "$(scale 8)" 600 "$(pts 100000)" --random-sensor
    gen "$r" train "$s" "$(scale 4)" 700 "$(pts 100000)"
  done
}

data_random() {
  for s in $SENSORS; do
    gen "$ROOT/random" train "$s" "$(scale 40)" 1600 "$(pts 150000)" --random
    gen "$ROOT/random" val "$s" "$(scale 3)" 1610 "$(pts 150000)" --random
    gen "$ROOT/random" test "$s" "$(scale 6)" 1620 "$(pts 150000)" --random
    gen "$ROOT/shifted" test "$s" "$(scale 6)" 1630 "$(pts 150000)" --random --ranges shifted
  done
  for s in $SENSORS; do
    [[ $s == TLS || $s == UGV ]] || continue
    gen "$ROOT/nocolor" test "$s" "$(scale 6)" 1620 "$(pts 150000)" --random --no-color
  done
}

data_verifier() {  # the fruit verifier's data: default scenes (the 0.1.0 synth), docs/model-card.md "Fruit verifier"
  for s in $SENSORS; do
    gen "$ROOT/verifier" train "$s" "$(scale 3)" 21 "$(pts 300000)"
    gen "$ROOT/verifier" val "$s" "$(scale 2)" 11 "$(pts 300000)"
  done
}

data_fruitless() {  # randomised orchards without fruit (configs/synth/fruitless.yaml): train, val, test. One seed
  # per split, so every sensor sees the same orchards (8 / 2 / 4); a seed per sensor (32 train orchards) was no
  # better (docs/model-card.md, "Fruitless orchards")
  local s fl=configs/synth/fruitless.yaml
  for s in $SENSORS; do
    gen "$ROOT/fruitless" train "$s" "$(scale 8)" 1700 "$(pts 150000)" --random --ranges "$fl"
    gen "$ROOT/fruitless" val "$s" "$(scale 2)" 1710 "$(pts 150000)" --random --ranges "$fl"
    gen "$ROOT/fruitless" test "$s" "$(scale 4)" 1720 "$(pts 150000)" --random --ranges "$fl"
  done
  for s in TLS UGV; do  # the same fruitless test orchards without colour (the colourless fruitless check)
    gen "$ROOT/nocolor_fruitless" test "$s" "$(scale 4)" 1720 "$(pts 150000)" --random --ranges "$fl" --no-color
  done
}

link_into() {  # link_into DIR FILE...: a link in DIR (made if needed) to each FILE that exists (unmatched globs skipped)
  local d=$1 f
  shift
  mkdir -p "$d"
  for f in "$@"; do
    if [[ -e $f ]]; then ln -sfn "$f" "$d/$(basename "$f")"; fi
  done
}

data_fmix() {  # $ROOT/fmix: links to shipped/train, fruitless/train and the first 6 random/train tiles per sensor;
  # val: fruitless/val and shipped/val (no copies; made afresh, so a SENSORS subset leaves no other sensor's links)
  local w=$ROOT/fmix s
  rm -rf "$w/train" "$w/val"
  for s in $SENSORS; do
    local r=("$ROOT/random/train/$s"/*.ply)  # sorted, zero-padded tile numbers
    link_into "$w/train/$s" "$ROOT/shipped/train/$s"/*.ply "$ROOT/fruitless/train/$s"/*.ply "${r[@]:0:6}"
    link_into "$w/val/$s" "$ROOT/fruitless/val/$s"/*.ply "$ROOT/shipped/val/$s"/*.ply
  done
}

data_vmix() {  # $ROOT/vmix: links to the first 10 random/train tiles per sensor, verifier/train and the first 4
  # fruitless/train tiles; val: random/val, verifier/val and fruitless/val (made afresh, as data_fmix)
  local w=$ROOT/vmix s
  rm -rf "$w/train" "$w/val"
  for s in $SENSORS; do
    local r=("$ROOT/random/train/$s"/*.ply) f=("$ROOT/fruitless/train/$s"/*.ply)
    link_into "$w/train/$s" "${r[@]:0:10}" "$ROOT/verifier/train/$s"/*.ply "${f[@]:0:4}"
    link_into "$w/val/$s" "$ROOT/random/val/$s"/*.ply "$ROOT/verifier/val/$s"/*.ply "$ROOT/fruitless/val/$s"/*.ply
  done
}

data_mixed() {  # $ROOT/mixed: links to the shipped and randomised train tiles, random/val (no copies)
  local w=$ROOT/mixed s
  for s in $SENSORS; do
    link_into "$w/train/$s" "$ROOT/shipped/train/$s"/*.ply "$ROOT/random/train/$s"/*.ply
    link_into "$w/val/$s" "$ROOT/random/val/$s"/*.ply
  done
}

trained() { [[ -f $1/best.pt && -f $1/.done ]]; }

train_run() {  # train_run DATA CONFIG OUT
  local data=$1 cfg=$2 out=$3
  if trained "$out"; then echo "up to date: $out"; return; fi
  local resume=()
  [[ -f $out/last.pt ]] && resume=(--resume)
  # shellcheck disable=SC2086
  $OY train --data "$data" --config "$cfg" --out "$out" "${resume[@]}" $TRAIN_OPTS
  touch "$out/.done"
}

model_shipped() {  # stage 1, stage 2 (init: runs/default/best.pt, relative), tune
  local r=$RUNS/shipped
  mkdir -p "$r"
  train_run "$ROOT/shipped" configs/train/default_cpu.yaml "$r/runs/default"
  (cd "$r" && train_run "$ROOT/shipped" "$OLDPWD/configs/train/default_cpu_finetune.yaml" runs/default_ft)
  [[ -f $r/default.pt ]] || $OY tune --data "$ROOT/shipped" --model "$r/runs/default_ft/best.pt" --out "$r/default.pt" --bn-tiles 40
}

model_random() {
  train_run "$ROOT/random" configs/train/random_cpu.yaml "$RUNS/random150"
  [[ -f $RUNS/random150/tuned.pt ]] || $OY tune --data "$ROOT/random" --model "$RUNS/random150/best.pt" --out "$RUNS/random150/tuned.pt" --bn-tiles 40
}

carried() {  # carried RUN SETTINGS OUT: RUN/last.pt as a model file with SETTINGS' tuned settings (once)
  [[ -f $3 ]] || PYTHONPATH=.${PYTHONPATH:+:$PYTHONPATH} $PY scripts/carry_settings.py "$1/last.pt" "$2" "$3"
}

model_wide() {  # models/wide.pt: configs/train/wide_cpu.yaml, then default.pt's tuned settings carried over
  train_run "$ROOT/shipped" configs/train/wide_cpu.yaml "$RUNS/wide"
  carried "$RUNS/wide" orchard_yield/models/default.pt "$RUNS/wide/wide.pt"
}

model_fruitless() {  # the experiment of configs/train/wide_fruitless_cpu.yaml, then wide.pt's settings carried over
  train_run "$ROOT/fmix" configs/train/wide_fruitless_cpu.yaml "$RUNS/fruitless"
  carried "$RUNS/fruitless" orchard_yield/models/wide.pt "$RUNS/fruitless/fruitless.pt"
}

model_mixed() {  # the experiment of configs/train/wide_mixed_cpu.yaml (not shipped)
  train_run "$ROOT/mixed" configs/train/wide_mixed_cpu.yaml "$RUNS/mixed"
}

SKIPPED=0
model_colourless() {
  if ! $PY -c "import sys; from orchard_yield.nn.config import ModelConfig; sys.exit('input_features' not in ModelConfig.model_fields)"; then
    echo "skipped: the colourless model needs model.input_features in orchard_yield/nn/config.py (issue 16)" >&2
    SKIPPED=1
    return
  fi
  # stage 1 at 40 k points (3 epochs), its last weights as a model file, stage 2 at 150 k points
  # (docs/model-card.md, "Colourless model"); tuned on the LiDAR val tiles
  train_run "$ROOT/random" configs/train/colourless_cpu.yaml "$RUNS/colourless"
  [[ -f $RUNS/colourless/epoch3.pt ]] || $PY -c "
import sys, torch
from orchard_yield.nn.inference import save_model
from orchard_yield.nn.model import HAPT3D
from orchard_yield.training.train import TrainConfig
ck = torch.load(sys.argv[1], map_location='cpu', weights_only=True)
cfg = TrainConfig.model_validate(ck['config'])
m = HAPT3D(cfg.model)
m.load_state_dict(ck['model'])
save_model(sys.argv[2], m, cfg.model, extra={'epoch': ck['epoch'], 'class_weights': ck['class_weights'], 'seed': cfg.seed})
" "$RUNS/colourless/last.pt" "$RUNS/colourless/epoch3.pt"
  (cd "$RUNS" && train_run "$ROOT/random" "$OLDPWD/configs/train/colourless_cpu_finetune.yaml" colourless_ft)
  [[ -f $RUNS/colourless_ft/tuned.pt ]] || $OY tune --data "$ROOT/random" --model "$RUNS/colourless_ft/best.pt" \
    --out "$RUNS/colourless_ft/tuned.pt" --sensor TLS --sensor UAV --sensor UGV --bn-tiles 24
}

model_verifier() {  # tile -> segment with the shipped default.pt on every tile of $ROOT/vmix (resumable), the fit,
  # Platt on val, the operating point where the count stage's fruit F1 on val peaks with the tree prior on
  local out=$RUNS/verifier/fruit_verifier.json
  [[ -f $out ]] && { echo "up to date: $out"; return; }
  mkdir -p "$RUNS/verifier"
  $PY -m orchard_yield.training.fruit_verifier train --data "$ROOT/vmix" --work "$RUNS/verifier/work" \
    --out "$out" --platt-on val --tree-prior 20 --kind trees
}

evaluate_all() {  # in-distribution, shifted and colourless test sets, per model present
  for m in "$RUNS/shipped/default.pt" "$RUNS/random150/tuned.pt" "$RUNS/wide/wide.pt" "$RUNS/colourless_ft/tuned.pt"; do
    [[ -f $m ]] || continue
    local name
    name=$(basename "$(dirname "$m")")
    for set in random shifted nocolor; do
      local out=$RUNS/eval/$name/$set
      [[ -f $out/evaluation.json ]] && continue
      $OY evaluate --data "$ROOT/$set" --split test --model "$m" --out "$out"
    done
  done
}

case $WHAT in
  data) data_shipped; data_random; data_fruitless; data_verifier; data_vmix ;;
  shipped) data_shipped; model_shipped ;;
  random) data_random; model_random ;;
  wide) data_shipped; model_wide ;;
  mixed) data_shipped; data_random; data_mixed; model_mixed ;;
  fruitless) data_shipped; data_random; data_fruitless; data_fmix; model_fruitless ;;
  colourless) data_random; model_colourless ;;
  verifier) data_random; data_fruitless; data_verifier; data_vmix; model_verifier ;;
  eval) evaluate_all ;;
  all) data_shipped; data_random; data_fruitless; data_verifier; data_vmix; model_shipped; model_random; model_wide; model_colourless; model_verifier; evaluate_all ;;
  *) echo "usage: $0 [data|shipped|random|wide|mixed|fruitless|colourless|verifier|eval|all]" >&2; exit 2 ;;
esac
if [[ $SKIPPED == 1 ]]; then exit 3; fi
