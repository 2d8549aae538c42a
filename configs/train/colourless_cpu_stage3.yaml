# An experiment, not shipped (docs/model-card.md, "Colourless model", "A third stage"): stage 2
# (configs/train/colourless_cpu_finetune.yaml) stopped after 2 of its 4 epochs with val mIoU still rising
# (43.7 -> 44.4), so the tuned stage-2 model (colourless_ft/tuned.pt = orchard_yield/models/colourless.pt:
# its weights, BatchNorm statistics recalibrated) trained on at the same density, lr continuing stage 2's
# decay (1e-3 x 0.9^2). Fresh optimiser; same architecture and loss. Val mIoU rose to 46.4 (epoch 4), but
# tuned as colourless.pt was, the colourless test tiles fell: TLS / UGV 66.5 / 57.1 -> 62.3 / 45.6.
#   cd $RUNS && orchard-yield train --data $ROOT/random --config configs/train/colourless_cpu_stage3.yaml --out colourless_s3
# (init is relative to the working folder)
extends: colourless_cpu_finetune.yaml  # the same but for the seed, the start and the rate
seed: 2
init: colourless_ft/tuned.pt
optimizer:
  lr: 0.00081
