"""Geometry on point arrays: voxel grids, sphere fits, and stitching per-tile labels into one cloud."""
