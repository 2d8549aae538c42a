# The HAPT3D reference recipe (paper + released code; see hapt3d-facts.md "Training"):
# full width (19.4 M parameters at skip scheme D), AdamW lr 5e-3, weight decay 0.01,
# ExponentialLR gamma 0.99 per epoch, 500 epochs, batch 1 (whole tiles), the paper's augmentations.
# Meant for real HOPS on a GPU: orchard-yield train --data HOPS --config configs/train/reference.yaml --out runs/ref
seed: 0
epochs: 500
batch_size: 1
device: auto
deterministic: true
validate_every: 1
model:
  width: 1.0
  skip_scheme: D
  stem_kernel: 5
  voxel_size: 0.01      # metres; the reference's 0.003 normalised units is about 1 cm on a 3-4 m tile
optimizer:
  name: adamw
  lr: 0.005
  weight_decay: 0.01
scheduler:
  name: exponential
  gamma: 0.99
loss:
  class_weights: auto   # w_k = total / count_k over the training set
augment:
  enabled: true
  subsample: [0.6, 1.0]
  scale: [0.8, 1.2]
  rotate_z_deg: 180
  tilt_deg: 15
  shear: 0.2
  color_scale: [0.8, 1.2]
  color_shift: 0.2
  hue_shift: 0.15
  saturation_shift: 0.15
  elastic_granularity_m: [0.01, 0.1]
  elastic_magnitude: 2.0
data:
  cache_tiles: false    # ~1 M-point tiles: read each step
