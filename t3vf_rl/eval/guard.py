"""Non-finite observations and actions: the evaluation's name for :class:`NonFiniteError`.

The checks moved down a layer, to where every pipeline gets them:
:class:`t3vf_rl.transforms.FiniteCheck` on the env (observations after each
step and reset, the action before the env steps it; ``make_t3vf_env`` adds it,
so the evaluation runner and a composed TorchRL script refuse the same way) and
the reference/HF backbones' forward. The error itself lives in
``t3vf_rl._finite``; this module keeps ``from t3vf_rl.eval.guard import
NonFiniteError`` working.

Examples:
    >>> from t3vf_rl.transforms import NonFiniteError as FromTransforms
    >>> NonFiniteError is FromTransforms
    True
"""

from __future__ import annotations

from t3vf_rl._finite import NonFiniteError

__all__ = ["NonFiniteError"]
