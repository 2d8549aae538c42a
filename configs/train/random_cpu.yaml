# Issue 16, default (colour) model on randomised orchards (docs/synth.md): the shipped recipe
# (default_cpu.yaml: quarter width, k=3 stem, 2 cm voxels, var_tree 0.02) trained on
# `synth --random` tiles at the density the model is applied to (150 k points instead of 40 k
# subsamples), resumable (`train --resume`). It starts from the shipped model's weights
# (`init: default`, itself rebuilt by `scripts/build_models.sh shipped`) with the fine-tuning
# learning rate, so that the CPU budget goes into adapting to the wider orchards rather than
# relearning the classes. Run by scripts/build_models.sh, which also generates the data.
# Whole 150 k-point tiles (no subsampling): a first run at 40 k-point subsamples stayed flat at val
# mIoU ~50 for 3 epochs on the full-density val tiles (docs/model-card.md), as the colourless model's
# stage 1 did. A 150 k-point step takes ~4 s on 2 cores (an epoch of 160 tiles ~11 min); every epoch
# is validated (all 12 val tiles) so that each finished epoch can become best.pt. Run 2026-12-16: stopped
# after 6 epochs (val mIoU flat at 50-56); tuned, better than default.pt on random/test (63.6 vs 59.6 mIoU)
# but worse on the shifted split (37.1 vs 47.6): not shipped (docs/model-card.md, "Generalisation gap").
#   orchard-yield train --data $ROOT/random --config configs/train/random_cpu.yaml --out $RUNS/random150
seed: 0
init: default
epochs: 8
threads: 2
device: auto
validate_every: 1
bn_recalibration_tiles: 24
model:
  width: 0.25
  skip_scheme: D
  stem_kernel: 3
  voxel_size: 0.02
  var_tree: 0.02
  var_inst: 0.0002
  var_trunk: 0.01
optimizer:
  lr: 0.001
  weight_decay: 0.01
scheduler:
  gamma: 0.9
loss:
  class_weights: auto
data:
  max_points: 150000
  max_val_tiles: 12
  cache_tiles: true
