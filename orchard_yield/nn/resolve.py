"""Which model file and which device: the one place every command (segment, evaluate, tune, train) asks.

Cheap to import: torch is imported only to look for a GPU."""

from __future__ import annotations

import os
from pathlib import Path

from orchard_yield.errors import InputError

MODELS = Path(__file__).resolve().parents[1] / "models"  # packaged with the wheel (pyproject package-data)


def default_model_path() -> Path:
    """The shipped model: ``orchard_yield/models/default.pt``."""
    return MODELS / "default.pt"


def model_path(given: str | os.PathLike | None = None) -> Path:
    """``given`` (``--model``), else the shipped model; one clear line when it is not a file."""
    path = Path(given) if given is not None else default_model_path()
    if path.is_dir():
        raise InputError(f"model {path} is a folder; expected a .pt file")
    if not path.is_file():
        if given is None:
            raise InputError(f"the shipped model {path} is missing", "reinstall, or pass --model PATH to a .pt file")
        raise InputError(f"model file {path} does not exist",
                         "pass --model PATH or train one with `orchard-yield train`")  # fmt: skip
    return path


def device(name: str) -> str:
    """``auto`` → ``cuda`` when torch sees a GPU, else ``cpu``; ``cuda`` without one is one clear line."""
    if name == "cpu":
        return name
    if name not in ("auto", "cuda"):
        raise InputError(f"--device must be auto, cpu or cuda (got '{name}')")
    import torch

    if name == "auto":
        return "cuda" if torch.cuda.is_available() else "cpu"
    if not torch.cuda.is_available():
        raise InputError("--device cuda was asked for but this machine has no usable CUDA GPU", "use --device cpu")
    return name
