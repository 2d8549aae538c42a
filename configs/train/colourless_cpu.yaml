# Issue 16, colourless model: geometry + LiDAR intensity as input, no RGB. Same recipe and data as
# random_cpu.yaml (`synth --random` writes an `intensity` field for TLS, UGV and UAV tiles; SfM tiles
# have none and read as intensity 0 with the mask feature off).
# NEEDS nn/ support that does not exist yet: `model.input_features` (rgb | geometry |
# geometry+intensity) and the matching feature building in nn/preprocess.prepare_tile; until then
# `orchard-yield train` rejects this file (unknown key) and scripts/build_models.sh skips this model.
#   orchard-yield train --data $ROOT/random --config configs/train/colourless_cpu.yaml --out $RUNS/colourless
seed: 0
epochs: 60
threads: 2
device: auto
validate_every: 2
bn_recalibration_tiles: 24
model:
  input_features: geometry+intensity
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
