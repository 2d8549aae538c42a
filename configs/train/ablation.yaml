# Skip-scheme ablation (paper Table IV) on synthetic data: one short CPU recipe, run once per scheme:
#   for s in A B C D; do orchard-yield train --data SYNTH --config configs/train/ablation.yaml --skip $s --out runs/abl_$s; done
seed: 0
epochs: 20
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
data:
  max_points: 40000
  max_train_tiles: 12
  max_val_tiles: 4
  cache_tiles: true
