# Issue 16, an experiment (docs/model-card.md, "Fruitless orchards"): wide.pt fine-tuned on its own data (the
# 0.1.0 synth, `$ROOT/shipped/train`) plus randomised orchards without any fruit
# (`$ROOT/fruitless/train`, synth --random --ranges configs/synth/fruitless.yaml, 8 orchards) and the
# first 6 randomised orchards with fruit (`$ROOT/random/train`), each seen by every sensor, so that
# fruitless orchards do not look like "randomised orchard" to the model: 132 tiles, 6-8 min per epoch
# on 2 cores. Validated on $ROOT/fruitless/val and the 0.1.0 val tiles.
# The augmentations and batchnorm of wide_cpu.yaml; a lower learning rate (3e-4) from wide.pt.
# scripts/build_models.sh fruitless links the data set ($ROOT/fmix) and trains:
#   orchard-yield train --data $ROOT/fmix --config configs/train/wide_fruitless_cpu.yaml --out $RUNS/fruitless
seed: 0
init: wide
epochs: 4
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
  lr: 0.0003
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
