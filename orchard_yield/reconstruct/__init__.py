"""Images → metric coloured point cloud with pycolmap Structure-from-Motion (the `reconstruct` stage)."""

from .stage import ReconstructOptions, run_reconstruct

__all__ = ["ReconstructOptions", "run_reconstruct"]
