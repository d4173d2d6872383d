"""LIBERO-Plus-style perturbations: seven dimensions x five levels, train/eval pools.

An episode is named by an :class:`EpisodeSpec` ``(task, dimension, level, seed)``.
:func:`sample_episode` turns it into an :class:`EpisodeConfig`: everything the
simulator needs to set up that episode. Determinism and pairing:

* the *base* scene (object jitter) depends only on ``(task, seed)``, so a
  perturbed episode and the clean episode of the same seed differ only in what
  the perturbation changes;
* each dimension draws from its own generator seeded by
  ``(seed, dimension, level, pool)`` (CRC32 of the strings, not Python's salted
  ``hash``), so results are identical across runs and processes and
  composing dimensions (``"camera+light"``) gives each the same draw it has alone.

Magnitudes. A level ``L`` draws a continuous magnitude ``m``: in the eval pool
``m ~ U(L - 0.25, L + 0.25)``, in the train pool ``m ~ U(L - 0.75, L - 0.25)``.
The intervals interleave, so train and eval magnitudes never coincide, and
``m`` grows with ``L`` in both. Categorical choices (textures, colours,
paraphrase vocabulary, noise kinds, distractor shapes) come from disjoint
train/eval lists. Per dimension (``m`` ~ level):

========== ==================================================================
camera     orbit yaw +-12 deg*m, elevation +-2.5 deg*m, distance x(1+0.07 m),
           roll +-2 deg*m (L5: ~60 deg yaw, 1.35x distance, 10 deg roll)
robot      start offset 2.2 cm*m in a random 3-D direction, opening 1-0.09 m
language   L1 verb synonym; L2 + noun synonyms; L3 + colour/target synonyms and
           reordering; L4 indirect goal-state phrasing in a verbose request;
           L5 + a distractor clause
light      key-light intensity x(1 +- 0.13 m), colour tint 0.15 m, direction
           tilt 9 deg*m, specular 0.06 m, ambient x(1 +- 0.1 m); extra lights
           on at L>=3 (one) and L=5 (two)
background wall changes at L>=1, floor at L>=2, table at L>=3; a changed
           surface is tinted towards a pool colour (blend 0.2 m for wall and
           floor, 0.06 m for the table) below its texture level (wall 2,
           floor 4, table 5) and textured from the pool at or above it
noise      one kind per episode, redrawn every step; severity m: Gaussian noise
           sigma 6 m, Gaussian blur sigma 0.45 m px, motion blur 1+1.2 m px,
           fog 0.13 m, zoom blur 4 m % (eval); speckle, box blur, motion blur
           at other angles, haze (train)
layout     L distractor objects, and every object/target region shifted by
           1.2 cm*m in its own direction (L5: 5 distractors, ~6 cm shifts)
========== ==================================================================
"""

from t3vf_rl.envs.dynamics import DYNAMICS_DIMENSIONS
from t3vf_rl.envs.perturbations._camera import CameraPose, axis_quat, camera_pose, quat_mul
from t3vf_rl.envs.perturbations._language import _VOCAB, paraphrase  # noqa: F401 (tests read _VOCAB)
from t3vf_rl.envs.perturbations._noise import _NOISE_KINDS, EVAL_NOISE_KINDS, apply_noise  # noqa: F401
from t3vf_rl.envs.perturbations._sampling import sample_episode
from t3vf_rl.envs.perturbations._spec import (
    ALL_DIMENSIONS,
    DIMENSIONS,
    LEVELS,
    POOLS,
    EpisodeConfig,
    EpisodeSpec,
    _magnitude,  # noqa: F401 (tests read it)
    random_sign,
    validate_dimension,
)

__all__ = [
    "DIMENSIONS",
    "DYNAMICS_DIMENSIONS",
    "ALL_DIMENSIONS",
    "LEVELS",
    "POOLS",
    "EVAL_NOISE_KINDS",
    "EpisodeSpec",
    "EpisodeConfig",
    "CameraPose",
    "sample_episode",
    "camera_pose",
    "apply_noise",
    "axis_quat",
    "paraphrase",
    "quat_mul",
    "random_sign",
    "validate_dimension",
]


