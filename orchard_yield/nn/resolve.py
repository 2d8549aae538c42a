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


def colourless_model_path() -> Path:
    """The shipped model for clouds without colour: ``orchard_yield/models/colourless.pt`` (may not exist)."""
    return MODELS / "colourless.pt"


def choose_model(model: str | None, colourless: str | None, has_rgb: bool) -> tuple[Path, str | None]:
    """(checked model file, why) for a cloud with or without colour: ``model`` (``--model``) always; else
    for a cloud without colour the colourless model when there is one (``why`` says so); else the shipped
    model."""
    if model:
        return model_path(model), None
    if not has_rgb:
        p = Path(colourless) if colourless else colourless_model_path()
        if colourless or p.exists():
            return model_path(p), "the cloud has no colour"
    return model_path(None), None


def shipped_model_names() -> list[str]:
    """Names ``--model`` accepts for the model files shipped in ``orchard_yield/models`` (``default``,
    ``colourless``, ``wide``, ...)."""
    return sorted(p.stem for p in MODELS.glob("*.pt"))


def model_path(given: str | os.PathLike | None = None) -> Path:
    """``given`` (``--model``: a file, or the name of a shipped model when no such file exists), else the
    shipped model; one clear line when it is neither."""
    path = Path(given) if given is not None else default_model_path()
    if given is not None and not path.is_file() and path.name == str(given) and (MODELS / f"{given}.pt").is_file():
        path = MODELS / f"{given}.pt"
    if path.is_dir():
        raise InputError(f"model {path} is a folder; expected a .pt file")
    if not path.is_file():
        if given is None:
            raise InputError(f"the shipped model {path} is missing", "reinstall, or pass --model PATH to a .pt file")
        raise InputError(f"model file {path} does not exist",
                         f"pass --model PATH, a shipped model ({', '.join(shipped_model_names())}), "
                         "or train one with `orchard-yield train`")  # fmt: skip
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


def precision(given: str, device: str) -> str:
    """The network precision a segment run uses: float32 or bfloat16; ``auto`` is bfloat16 where a quick
    probe finds it faster on this device (nn.inference), decided once per run."""
    if given != "auto":
        return given
    import torch

    from orchard_yield.nn.inference import _compute_dtype

    return "bfloat16" if _compute_dtype("auto", device) == torch.bfloat16 else "float32"
