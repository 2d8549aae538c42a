"""HAPT3D on a pure-PyTorch sparse-convolution core (CPU and CUDA).

Modules: ``sparse`` (sparse tensors, kernel maps, convolutions), ``model`` (HAPT3D), ``losses``,
``config`` (ModelConfig), ``preprocess`` (tile -> voxels), ``inference`` (checkpoints, predict_tile).
Import the submodules directly; this package imports nothing heavy on its own."""

import os as _os
import sys as _sys

# OpenMP spinning slows single ops 7-70x on shared cores; it must be set before torch is imported.
if "torch" not in _sys.modules:
    _os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
