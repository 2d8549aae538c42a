# A CPU-sized recipe (2 cores): quarter width, 2 cm voxels, k=3 stem, tiles subsampled to
# 60 k points, 30 epochs. Same optimiser, schedule and augmentations as reference.yaml.
seed: 0
epochs: 30
threads: 2
device: cpu
validate_every: 5
model:
  width: 0.25
  skip_scheme: D
  stem_kernel: 3
  voxel_size: 0.02
optimizer:
  lr: 0.005
  weight_decay: 0.01
scheduler:
  gamma: 0.99
loss:
  class_weights: auto
data:
  max_points: 60000
  max_val_tiles: 4
  cache_tiles: true
