"""Specs every env of the package shares (the tabletop env, LIBERO's), without importing a simulator.

Examples:
    >>> sorted(done_spec("cpu").keys())
    ['done', 'terminated', 'truncated']
"""

from __future__ import annotations

import torch
from torchrl.data import Categorical, Composite

__all__ = ["done_spec"]


def done_spec(device: torch.device | str | None) -> Composite:
    """``done``/``terminated``/``truncated``, each a ``[1]`` bool, on ``device``."""
    return Composite(
        done=Categorical(2, shape=(1,), dtype=torch.bool, device=device),
        terminated=Categorical(2, shape=(1,), dtype=torch.bool, device=device),
        truncated=Categorical(2, shape=(1,), dtype=torch.bool, device=device),
        device=device,
    )
