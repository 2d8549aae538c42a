# Issue 16, colourless model: geometry + LiDAR intensity as input, no RGB (model.input_features:
# per voxel [intensity / the tile's 99th percentile, intensity-present flag, 1]; docs/model-card.md).
# Same recipe and data as random_cpu.yaml (`synth --random` writes an `intensity` field for TLS, UGV
# and UAV tiles; SfM tiles have none and read as [0, 0, 1], geometry only). It starts from the shipped
# colour model's weights (`init: default`: the same 3 input channels, so the weights load; only the
# meaning of the stem's input changes) with the fine-tuning learning rate.
# Sized for the session that built the shipped colourless.pt (2 CPU cores shared with the colour
# model's training): tiles subsampled to 40 k points (a 150 k-point step took 15-25 s there, < 1 epoch
# of 160 tiles in the time), validated every epoch so that every finished epoch can become best.pt;
# best.pt chosen on the TLS, UAV and UGV val tiles (the first 8 of the sorted list held no UGV);
# stopped by hand after the epochs that fitted (docs/model-card.md, "Colourless model").
#   orchard-yield train --data $ROOT/random --config configs/train/colourless_cpu.yaml --out $RUNS/colourless
seed: 0
init: default
epochs: 12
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
