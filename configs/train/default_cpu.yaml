# The recipe of the shipped default model (orchard_yield/models/default.pt), sized for ~1 h on 2 shared CPU
# cores: quarter width (1.21 M parameters), k=3 stem, 2 cm voxels, tiles subsampled to 40 k points,
# 20 epochs over ~40 synthetic tiles, lr decayed 0.85 per epoch (faster than the reference's 0.99 because
# the run is ~80x shorter). Same optimiser, loss and augmentations as reference.yaml.
#   orchard-yield train --data /work/data/synth --config configs/train/default_cpu.yaml --out runs/default
seed: 0
epochs: 20
threads: 2
device: cpu
validate_every: 1
model:
  width: 0.25
  skip_scheme: D
  stem_kernel: 3
  voxel_size: 0.02
optimizer:
  lr: 0.005
  weight_decay: 0.01
scheduler:
  gamma: 0.85
loss:
  class_weights: auto
data:
  max_points: 40000
  max_val_tiles: 2
  cache_tiles: true
