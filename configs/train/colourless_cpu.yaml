# Issue 16, colourless model: geometry + LiDAR intensity as input, no RGB (model.input_features:
# per voxel [intensity / the tile's 99th percentile, intensity-present flag, 1]; docs/model-card.md).
# Same recipe and data as random_cpu.yaml (`synth --random` writes an `intensity` field for TLS, UGV
# and UAV tiles; SfM tiles have none and read as [0, 0, 1], geometry only). It starts from the shipped
# colour model's weights (`init: default`: the same 3 input channels, so the weights load; only the
# meaning of the stem's input changes) with the fine-tuning learning rate.
# Stage 1 of 2, sized for the session that built the shipped colourless.pt (2 CPU cores shared with
# the colour model's training and other sessions): tiles subsampled to 40 k points (2.8-3.3 s per
# step there), validated every epoch on the TLS, UAV and UGV val tiles (the first 8 of the sorted
# list held no UGV). 3 epochs (12 were planned): at full val density the untuned val mIoU stayed at
# 35-39 (epochs 1-3) while 40 k-point subsamples of the same tiles scored 5-10 points higher, so the
# time went into stage 2 at 150 k points (configs/train/colourless_cpu_finetune.yaml, which starts
# from this run's last weights; scripts/build_models.sh colourless runs both).
#   orchard-yield train --data $ROOT/random --config configs/train/colourless_cpu.yaml --out $RUNS/colourless
seed: 0
init: default
epochs: 3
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
  lr: 0.002
  weight_decay: 0.01
scheduler:
  gamma: 0.95
loss:
  class_weights: auto
data:
  max_points: 40000
  val_sensors: [TLS, UAV, UGV]   # best.pt chosen on the LiDAR sensors (all 9 val tiles; SfM has no intensity)
  max_val_tiles: 9
  cache_tiles: true
