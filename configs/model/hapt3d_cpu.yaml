# CPU-sized HAPT3D: half width (~4.9 M parameters), k=3 stem, 2 cm voxels — trainable on a few CPU cores.
name: hapt3d_cpu
width: 0.5
skip_scheme: D
stem_kernel: 3
voxel_size: 0.02
ground_percentile: 2.0
var_inst: 0.01
var_tree: 0.5
postprocess:
  min_fruit: null
  min_trunk: null
  min_tree: null
  density_fraction: 0.5
