# Issue 16, an experiment (not shipped; docs/model-card.md, "The wide model"): the shipped model fine-tuned
# on the 0.1.0 synth and the randomised orchards together (`$ROOT/mixed`: both train splits, random/val to
# validate; scripts/build_models.sh mixed), with the augmentations of wide_cpu.yaml, wider than the reference's: down to a
# quarter of the points (the shifted sensors are 0.2-0.3x as dense), stronger brightness, contrast and
# saturation changes, a per-channel gain (tinted light), 10 % grey tiles and point noise. Validated, and
# meant to be applied, with `batchnorm: tile-encoder` (docs/model-card.md, "Test-time normalisation").
# random_cpu.yaml (randomised tiles only, the reference augmentations) narrowed the model to the
# training ranges (shifted mIoU 47.6 -> 37.1); this recipe keeps the narrow data beside the wide one and
# widens the augmentations instead. Whole tiles up to 150 k points; 2.1-2.8 s per step on 2 cores, an epoch
# of 236 tiles 8-11 min (subsampling makes most steps shorter than a whole tile). Run 2026-12-18 for 2 of 4 epochs: worse on the shifted split each epoch, stopped.
#   orchard-yield train --data $ROOT/mixed --config configs/train/wide_mixed_cpu.yaml --out $RUNS/mixed
seed: 0
init: default
epochs: 4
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
  batchnorm: tile-encoder
optimizer:
  lr: 0.001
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
  max_val_tiles: 12
  cache_tiles: true
