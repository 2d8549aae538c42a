"""A training checkpoint as a model file with another model's tuned inference settings.

    python scripts/carry_settings.py RUN/last.pt SETTINGS.pt OUT.pt [--tau 0.75] [--batchnorm tile-encoder]

The weights and BatchNorm statistics come from the checkpoint (``train`` recomputes the statistics before
each validation, so the ``last.pt`` of a validated epoch holds recalibrated ones); the clustering settings
(``postprocess``: offset scales, backend, fruit operating point) come from SETTINGS (the model it was
fine-tuned from); the prior correction is recomputed from the checkpoint's own class weights,
``semantic_bias = -tau * log w``. Used by scripts/build_models.sh for ``models/wide.pt``, which is
fine-tuned from default.pt and keeps its tuned settings (docs/model-card.md, "The wide model")."""

from __future__ import annotations

import argparse

import numpy as np

from orchard_yield.nn.config import ModelConfig
from orchard_yield.nn.inference import load_model, save_model
from orchard_yield.nn.model import HAPT3D
from orchard_yield.training.train import TrainConfig, load_checkpoint


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("checkpoint")
    ap.add_argument("settings")
    ap.add_argument("out")
    ap.add_argument("--tau", type=float, default=0.75, help="prior-correction strength (default.pt's tuned value)")
    ap.add_argument("--batchnorm", default=None, help="override model.batchnorm (default: the training config's)")
    a = ap.parse_args()
    ck = load_checkpoint(a.checkpoint)
    cfg = TrainConfig.model_validate(ck["config"])
    _, settings, _ = load_model(a.settings)
    # as `tune` writes it; train.class_weights are >= 1 (void and absent classes 1)
    bias = tuple(float(b) for b in -a.tau * np.log(np.asarray(ck["class_weights"], dtype=float)))
    update = {"semantic_bias": bias, "postprocess": settings.postprocess}
    if a.batchnorm:
        update["batchnorm"] = a.batchnorm
    mc = ModelConfig.model_validate({**cfg.model.model_dump(), **update})  # validated: a bad --batchnorm fails here
    model = HAPT3D(mc)
    model.load_state_dict(ck["model"])
    save_model(a.out, model, mc, extra={"epoch": ck["epoch"], "class_weights": ck["class_weights"],
                                        "seed": cfg.seed, "tau": a.tau, "settings_from": str(a.settings)})
    print(f"wrote {a.out}: epoch {ck['epoch']}, batchnorm {mc.batchnorm}")


if __name__ == "__main__":
    main()
