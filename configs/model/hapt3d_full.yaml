# HAPT3D as in the paper / reference implementation: 19,380,908 parameters (skip scheme D, k=5 stem).
# ~33 s per training step on 2 CPU cores at 100 k voxels: train this on a GPU.
name: hapt3d_full
width: 1.0
skip_scheme: D
stem_kernel: 5
voxel_size: 0.01        # metres (the reference's 0.003 normalised units is ~1 cm on a 3-4 m tile)
ground_percentile: 2.0  # robust ground z at inference
var_inst: 0.01
var_tree: 0.5
postprocess:
  min_fruit: null       # null: derived from the tile's voxel density
  min_trunk: null
  min_tree: null
  density_fraction: 0.5
