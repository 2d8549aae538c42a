"""Labeled synthetic orchards in the HOPS layout (issue 3): scene meshes, sensor simulation by ray
casting, rendered images with COLMAP truth, previews.

``generate_tile(seed, sensor, n_points)`` -> (PointCloud with semantic/instance/tree, trees table);
``generate(out, ...)`` writes tiles; ``images.render_views(scene, kind, ...)`` renders views."""

from orchard_yield.synth.generate import generate, generate_tile, tile_scene, trees_table
from orchard_yield.synth.scene import Scene, build_scene
from orchard_yield.synth.sensors import SENSOR_NAMES, simulate

__all__ = ["SENSOR_NAMES", "Scene", "build_scene", "generate", "generate_tile", "simulate", "tile_scene", "trees_table"]
