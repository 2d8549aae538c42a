# Issue 16, default (colour) model on randomised orchards (docs/synth.md): the shipped recipe
# (default_cpu.yaml: quarter width, k=3 stem, 2 cm voxels, var_tree 0.02) trained on
# `synth --random` tiles at the density the model is applied to (150 k points instead of 40 k
# subsamples), resumable (`train --resume`). It starts from the shipped model's weights
# (`init: default`, itself rebuilt by `scripts/build_models.sh shipped`) with the fine-tuning
# learning rate, so that the CPU budget goes into adapting to the wider orchards rather than
# relearning the classes. Run by scripts/build_models.sh, which also generates the data.
# Sized for the session that built it (2 CPU cores shared with the colourless model's training): a
# 150 k-point step took 15-25 s there (< 1 epoch of 160 tiles in the time), so tiles are subsampled to
# 40 k points and every epoch is validated (all 12 val tiles) so that each finished epoch can become
# best.pt; stopped by hand after the epochs that fitted (docs/model-card.md).
#   orchard-yield train --data $ROOT/random --config configs/train/random_cpu.yaml --out $RUNS/random
seed: 0
init: default
epochs: 12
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
  lr: 0.002
  weight_decay: 0.01
scheduler:
  gamma: 0.95
loss:
  class_weights: auto
data:
  max_points: 40000
  max_val_tiles: 12
  cache_tiles: true
