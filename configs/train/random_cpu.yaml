# Issue 16, default (colour) model on randomised orchards (docs/synth.md): the shipped recipe
# (default_cpu.yaml: quarter width, k=3 stem, 2 cm voxels, var_tree 0.02) trained on
# `synth --random` tiles at the density the model is applied to (150 k points instead of 40 k
# subsamples), longer (60 epochs) and resumable (`train --resume`). Written by
# scripts/build_models.sh, which also generates the data; not yet trained (CPU budget).
#   orchard-yield train --data $ROOT/random --config configs/train/random_cpu.yaml --out $RUNS/random
seed: 0
epochs: 60
threads: 2
device: auto
validate_every: 2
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
  lr: 0.005
  weight_decay: 0.01
scheduler:
  gamma: 0.95
loss:
  class_weights: auto
data:
  max_points: 150000
  max_val_tiles: 8
  cache_tiles: true
