# Issue 16, an experiment (docs/model-card.md, "Fruitless orchards"): wide.pt fine-tuned on its own data (the
# 0.1.0 synth, `$ROOT/shipped/train`) plus randomised orchards without any fruit
# (`$ROOT/fruitless/train`, synth --random --ranges configs/synth/fruitless.yaml, 8 orchards) and the
# first 6 randomised orchards with fruit (`$ROOT/random/train`), each seen by every sensor, so that
# fruitless orchards do not look like "randomised orchard" to the model: 132 tiles, 6-8 min per epoch
# on 2 cores. Validated on $ROOT/fruitless/val and the 0.1.0 val tiles.
# The augmentations and batchnorm of wide_cpu.yaml; a lower learning rate (3e-4) from wide.pt.
# scripts/build_models.sh fruitless links the data set ($ROOT/fmix) and trains:
#   orchard-yield train --data $ROOT/fmix --config configs/train/wide_fruitless_cpu.yaml --out $RUNS/fruitless
extends: wide_cpu.yaml  # the same but for the start, the rate and the data
init: wide
optimizer:
  lr: 0.0003
