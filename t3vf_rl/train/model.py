"""The model a training run starts from (:func:`build_model`): a preset or an initial checkpoint.

Its own module so that the run (:mod:`t3vf_rl.train.bc`) and the memory estimate made before it
(:mod:`t3vf_rl.train.memory`) build the same model without importing each other.
"""

from __future__ import annotations

import json
from typing import Any

import torch

from t3vf_rl.modules.checkpoint import load_checkpoint
from t3vf_rl.modules.reference import ReferenceVF, ReferenceVFConfig

__all__ = ["build_model"]


def build_model(cfg: Any) -> ReferenceVF:
    """The model the run of ``cfg`` (a :class:`~t3vf_rl.train.bc.TrainConfig`) trains, seeded by ``cfg.seed``,
    or ``cfg.init_checkpoint``'s weights.

    Examples:
        >>> from t3vf_rl.train.bc import TrainConfig
        >>> type(build_model(TrainConfig(preset="tiny"))).__name__
        'ReferenceVF'
    """
    if cfg.init_checkpoint:
        init = load_checkpoint(cfg.init_checkpoint)
        overrides = json.loads(cfg.model_overrides) if cfg.model_overrides else {}
        overrides.update(action_loss_weight=cfg.action_weight, image_loss_weight=cfg.image_weight)
        model = type(init)(type(init.config)(**{**init.config.to_dict(), **overrides}))
        model.load_state_dict(init.state_dict())  # an override that changes a shape fails here
        return model.train()
    if cfg.preset == "default":
        mcfg = ReferenceVFConfig()
    elif cfg.preset == "tiny":
        mcfg = ReferenceVFConfig.tiny(image_size=64, max_instruction_length=64)
    else:
        raise ValueError(f"preset={cfg.preset!r} is unknown; expected 'default' or 'tiny'")
    overrides = json.loads(cfg.model_overrides) if cfg.model_overrides else {}
    overrides.update(action_loss_weight=cfg.action_weight, image_loss_weight=cfg.image_weight)
    mcfg = ReferenceVFConfig(**{**mcfg.to_dict(), **overrides})
    torch.manual_seed(cfg.seed)
    return ReferenceVF(mcfg)
