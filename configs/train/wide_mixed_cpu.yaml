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
extends: wide_cpu.yaml  # the same but for the rate, validation every epoch and 12 val tiles
validate_every: 1
optimizer:
  lr: 0.001
data:
  max_val_tiles: 12
