# Second stage of the colourless model (docs/model-card.md, "Colourless model"): the stage-1 weights
# (configs/train/colourless_cpu.yaml, 40 k-point subsamples) fine-tuned at the density the model is
# applied to (150 k-point tiles, no subsampling below that). A geometry-only input depends on point
# density far more than colour does: after stage-1 epoch 1, two val tiles scored mIoU 52.4 / 57.6 when
# subsampled to 40 k points and 47.3 / 48.8 at full density (canopy IoU 80 -> 36 on TLS).
# Same architecture and loss as stage 1 (the init weights must match); fresh optimiser.
#   orchard-yield train --data $ROOT/random --config configs/train/colourless_cpu_finetune.yaml --out $RUNS/colourless_ft
# (run in $RUNS: init is relative to the working folder)
seed: 1
init: colourless/epoch3.pt   # stage 1 after epoch 3 (its last.pt saved as a model file; see the model card)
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
  lr: 0.001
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
