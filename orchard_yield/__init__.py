"""orchard-yield: orchard images and point clouds to per-tree fruit counts and yield reports."""

__version__ = "0.1.0"
