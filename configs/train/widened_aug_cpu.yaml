# Issue 16, the second "wide" recipe: the shipped model fine-tuned on its own data (the 0.1.0 synth,
# `$ROOT/shipped`) with only the augmentations widened, as in wide_cpu.yaml (a quarter of the points,
# stronger brightness / contrast / saturation, per-channel gain, 10 % grey tiles, point noise). It
# separates what the augmentations do from what the randomised tiles do (wide_cpu.yaml changes both).
# Low learning rate (5e-4), validated with batchnorm tile-encoder. ~1.5 s per step on 2 cores, 76 tiles.
#   orchard-yield train --data $ROOT/shipped --config configs/train/widened_aug_cpu.yaml --out $RUNS/widened_aug
seed: 0
init: default
epochs: 10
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
  batchnorm: tile-encoder
optimizer:
  lr: 0.0005
  weight_decay: 0.01
scheduler:
  gamma: 0.9
loss:
  class_weights: auto
augment:
  subsample: [0.25, 1.0]
  color_scale: [0.6, 1.4]
  color_shift: 0.25
  saturation_shift: 0.25
  channel_gain: 0.2
  grayscale_p: 0.1
  point_noise_m: 0.01
data:
  max_points: 150000
  cache_tiles: true
