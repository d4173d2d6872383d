"""Model factories for the LIBERO suites: models sized for LIBERO's state and action.

A model factory is what ``--checkpoint module:function`` calls; it lives with the
models, not with the suite. The LIBERO sizes are repeated here as
:data:`LIBERO_STATE_DIM` / :data:`LIBERO_ACTION_DIM` because ``t3vf_rl.modules``
may not import the evaluator (``t3vf_rl.eval.suites.libero``, the suite and its
env); ``tests/modules/test_libero_factory.py`` checks they equal the suite's
``STATE_DIM`` / ``ACTION_DIM``. Moved from the LIBERO suite unchanged (same
seed, same weights).

>>> m = reference_backbone(image_size=32)
>>> (m.config.state_dim, m.action_dim, m.image_size)
(8, 7, 32)
"""

from __future__ import annotations

import torch

from t3vf_rl.modules.reference import ReferenceVF, ReferenceVFConfig

__all__ = ["LIBERO_STATE_DIM", "LIBERO_ACTION_DIM", "reference_backbone"]

#: LIBERO's proprioceptive state (eef xyz, axis-angle, two gripper joints) and action (delta pose + gripper) sizes.
LIBERO_STATE_DIM, LIBERO_ACTION_DIM = 8, 7


def reference_backbone(image_size: int = 128) -> ReferenceVF:
    """An untrained reference model sized for LIBERO (8-D state, 7-D action): ``--checkpoint t3vf_rl.modules.libero:reference_backbone``."""
    torch.manual_seed(0)
    return ReferenceVF(
        ReferenceVFConfig(image_size=image_size, state_dim=LIBERO_STATE_DIM, action_dim=LIBERO_ACTION_DIM)
    )
