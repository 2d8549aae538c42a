# The recipe of the shipped default model (orchard_yield/models/default.pt, docs/model-card.md), sized for
# ~1 h on 2 shared CPU cores: quarter width (1.21 M parameters), k=3 stem, 2 cm voxels, tiles subsampled
# to 40 k points, 20 epochs over 40 synthetic tiles, lr decayed 0.85 per epoch (faster than the
# reference's 0.99: the run is ~50x shorter). Deviation from the reference: var_tree 0.02 instead of 0.5
# (normalised units): synthetic trees stand 0.2-0.4 units apart and with 0.5 the tree embeddings did not
# separate within the budget (val PQ_T 0 after 7 epochs). Optimiser, loss form and augmentations as
# reference.yaml.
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
  var_tree: 0.02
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
