"""``--checkpoint`` to a model: a shipped name or directory, or ``module:function``."""

from __future__ import annotations

from pathlib import Path

from torch import nn

from t3vf_rl.eval._objects import import_object
from t3vf_rl.validation import ConfigError

__all__ = ["load_backbone"]


def load_backbone(checkpoint: str, device: str = "cpu") -> nn.Module:
    """A shipped checkpoint name or directory (:func:`t3vf_rl.modules.load_checkpoint`), or ``module:function``."""
    if ":" in checkpoint and not Path(checkpoint).exists():
        obj = import_object(checkpoint, "--checkpoint")
        model = obj() if callable(obj) else obj
    else:
        from t3vf_rl.modules.checkpoint import CheckpointError, load_checkpoint

        try:
            model = load_checkpoint(checkpoint, map_location=device)
        except CheckpointError as err:
            raise ConfigError(f"--checkpoint: {err}") from None
    return model.to(device).eval()
