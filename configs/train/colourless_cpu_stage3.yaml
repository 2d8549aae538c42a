# An experiment, not shipped (docs/model-card.md, "Colourless model", "A third stage"): stage 2
# (configs/train/colourless_cpu_finetune.yaml) stopped after 2 of its 4 epochs with val mIoU still rising
# (43.7 -> 44.4), so the tuned stage-2 model (colourless_ft/tuned.pt = orchard_yield/models/colourless.pt:
# its weights, BatchNorm statistics recalibrated) trained on at the same density, lr continuing stage 2's
# decay (1e-3 x 0.9^2). Fresh optimiser; same architecture and loss. Val mIoU rose to 46.4 (epoch 4), but
# tuned as colourless.pt was, the colourless test tiles fell: TLS / UGV 66.5 / 57.1 -> 62.3 / 45.6.
#   cd $RUNS && orchard-yield train --data $ROOT/random --config configs/train/colourless_cpu_stage3.yaml --out colourless_s3
# (init is relative to the working folder)
seed: 2
init: colourless_ft/tuned.pt
epochs: 4
threads: 2
device: auto
validate_every: 1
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
  lr: 0.00081
  weight_decay: 0.01
scheduler:
  gamma: 0.9
loss:
  class_weights: auto
data:
  max_points: 150000
  val_sensors: [TLS, UAV, UGV]
  max_val_tiles: 9
  cache_tiles: true
