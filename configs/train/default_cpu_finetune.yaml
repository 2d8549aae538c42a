# Second stage of the shipped default model (docs/model-card.md): fine-tune the stage-1 weights
# (configs/train/default_cpu.yaml, its best.pt) on a larger synthetic set with more UAV/UGV/SFM-like
# tiles, with a fresh optimiser, lr 2e-3 decayed 0.95 per epoch, validated on all 4 val tiles every
# 2 epochs. Fruit soft masks use var_inst 0.0002 (sigma ~5 cm) and trunks 0.01 (the reference's value
# for both): measured on training tiles, with var 0.01 even perfectly collapsed apples keep a Lovasz
# loss of 0.87-0.89 (neighbouring apples sit inside each other's masks), so the loss mostly pushes apples
# apart and the learnt offsets scattered them; with 0.0002, collapsing each apple to its centre lowers
# the loss from 0.25-0.28 to 0.14-0.17, and trunks at 0.01 collapse to 0.005-0.02.
# Other settings as stage 1 (the architecture must match the init weights).
#   orchard-yield train --data /work/data/synth --config configs/train/default_cpu_finetune.yaml --out runs/default_ft
# (run from the folder that holds runs/default/best.pt)
seed: 1
epochs: 40
threads: 2
device: cpu
validate_every: 2
bn_recalibration_tiles: 24   # BatchNorm statistics from 24 whole training tiles before each validation
init: runs/default/best.pt
model:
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
  max_val_tiles: 4
  cache_tiles: true
