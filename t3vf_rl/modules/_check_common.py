"""What :func:`t3vf_rl.modules.check_backbone` and its runs share: the batch's slots, the tolerance, two helpers.

Kept apart so that ``check``, ``_check_runs`` and ``_check_group`` import it and
not each other (no import circle). Moved from ``check.py`` and ``_check_runs.py`` unchanged.

>>> SLOTS, NUM_SLOTS
((0, 1, 2, 1, 0, 2), 3)
>>> _diff(torch.ones(3), torch.ones(3))
0.0
"""

from __future__ import annotations

import torch

__all__ = ["SLOTS", "NUM_SLOTS", "tolerance"]

#: Rows of the checker's batch and their slots (3 slots, each used twice: batched slots meet).
SLOTS: tuple[int, ...] = (0, 1, 2, 1, 0, 2)
NUM_SLOTS = 3


def tolerance(dtype: torch.dtype) -> float:
    """Relative tolerance between two kernels' results of one computation: 1e-4 in float32 (~840 ulps), <= 5e-2.

    Examples:
        >>> tolerance(torch.float32), tolerance(torch.bfloat16)
        (0.0001, 0.05)
    """
    return round(min(5e-2, 840 * torch.finfo(dtype).eps), 6)


def _diff(a: torch.Tensor, b: torch.Tensor) -> float:
    """Largest difference of ``a`` and ``b``, relative to ``b``'s scale (at least 1)."""
    a, b = a.detach().double(), b.detach().double()
    return float((a - b).abs().max()) / max(1.0, float(b.abs().max())) if a.numel() else 0.0


def _raised(err: BaseException) -> str:
    text = " ".join(str(err).split("\n")[0].split())[:300]
    return f"raised {type(err).__name__}" + (f": {text}" if text else "")
