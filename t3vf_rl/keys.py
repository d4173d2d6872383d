"""The key layout of t3vf_rl: TorchRL's VLA schema plus one ``"t3vf"`` namespace.

Every component takes its keys as keyword arguments; these constants are only
the shared defaults, so a user with a different layout passes their own keys.

Observation/action keys come from :mod:`torchrl.data.vla`::

    TensorDict(
        observation: {image: uint8 [*B, 3, H, W], state: float [*B, state_dim]},
        language_instruction: str (NonTensorData),
        action: float [*B, action_dim],                 # executed action
        vla_action: {chunk: float [*B, chunk, action_dim]},  # executed (mean) chunk
        t3vf: {
            instruction_tokens: int64 [*B, L],          # byte tokens of the instruction
            slot: int64 [*B],                           # adaptation slot of each env
            action_samples: float [*B, K, chunk, action_dim],
            action_variance: float [*B],                # sigma^2_t of Sec. 3.3
            action_noise: float [*B, K, chunk * action_dim],  # optional seeded sampler noise
            prefix_cache: float [*B, ...],              # optional detached prefix K/V
            foresight: uint8/float [*B, 3, H, W],       # optional predicted o_{t+n}
            accept: bool [*B],                          # gate decision for step t
            pair: {                                     # emitted at the step observing o_{t+n}
                inputs: {<the model inputs of step t, under their own keys>},
                target_image: uint8 [*B, 3, H, W],      # attained o_{t+n}
                valid: bool [*B],                       # accepted at t and same episode
                age: int64 [*B],                        # steps since t (== n when valid)
            },
        },
        next: {...},
    )

The gate and the pairing are environment transforms: what they compute for the
transition t -> t+1 is written in ``next`` (``("next", "t3vf", "accept")`` is the
decision for step t; ``("next", "t3vf", "pair", ...)`` the pair completed by
o_{t+1}).
"""

from __future__ import annotations

from tensordict.utils import NestedKey
from torchrl.data.vla import (
    ACTION_CHUNK_KEY,
    ACTION_KEY,
    IMAGE_KEY,
    INSTRUCTION_KEY,
    OBSERVATION_KEY,
    STATE_KEY,
)

__all__ = [
    "OBSERVATION_KEY",
    "IMAGE_KEY",
    "STATE_KEY",
    "INSTRUCTION_KEY",
    "ACTION_KEY",
    "ACTION_CHUNK_KEY",
    "T3VF_KEY",
    "INSTRUCTION_TOKENS_KEY",
    "SLOT_KEY",
    "ACTION_SAMPLES_KEY",
    "ACTION_VARIANCE_KEY",
    "ACTION_NOISE_KEY",
    "PREFIX_CACHE_KEY",
    "FORESIGHT_KEY",
    "ACCEPT_KEY",
    "FAMILIARITY_KEY",
    "PAIR_KEY",
    "PAIR_INPUTS_KEY",
    "PAIR_TARGET_KEY",
    "PAIR_VALID_KEY",
    "PAIR_AGE_KEY",
    "EPISODE_ID_KEY",
    "SUCCESS_KEY",
    "pair_input_key",
]

#: Root of every key this library adds.
T3VF_KEY: str = "t3vf"

#: Byte-level tokens of the language instruction (see :class:`~t3vf_rl.transforms.TokenizeInstruction`).
INSTRUCTION_TOKENS_KEY: NestedKey = (T3VF_KEY, "instruction_tokens")
#: Adaptation slot each env's queries live in (env i -> slot i, or a shared slot 0).
SLOT_KEY: NestedKey = (T3VF_KEY, "slot")

#: K action samples from one backbone pass, ``[*B, K, chunk, action_dim]``.
ACTION_SAMPLES_KEY: NestedKey = (T3VF_KEY, "action_samples")
#: sigma^2_t = (1/K) sum_k ||a_k - a_bar||^2, one value per env.
ACTION_VARIANCE_KEY: NestedKey = (T3VF_KEY, "action_variance")
#: Optional standard-normal action noise ``[*B, K, chunk * action_dim]`` a backbone that
#: declares ``reads_action_noise = True`` uses instead of drawing its own (per-episode seeding).
ACTION_NOISE_KEY: NestedKey = (T3VF_KEY, "action_noise")
#: Detached prefix keys/values of the act-time forward (prefix-cached updates).
PREFIX_CACHE_KEY: NestedKey = (T3VF_KEY, "prefix_cache")
#: The model's foresight o_hat_{t+n} (optional, for visualisation).
FORESIGHT_KEY: NestedKey = (T3VF_KEY, "foresight")

#: Gate decision for step t (written in ``next`` by the gate transform).
ACCEPT_KEY: NestedKey = (T3VF_KEY, "accept")

#: First-frame familiarity score of the env's episode (:class:`~t3vf_rl.transforms.FamiliarityGate`).
FAMILIARITY_KEY: NestedKey = (T3VF_KEY, "familiarity")

#: Root of a predicted-attained pair (written in ``next`` by the pairing transform).
PAIR_KEY: NestedKey = (T3VF_KEY, "pair")
#: Sub-tensordict with the stored model inputs of step t, under their own keys.
PAIR_INPUTS_KEY: NestedKey = (T3VF_KEY, "pair", "inputs")
#: The attained observation o_{t+n}.
PAIR_TARGET_KEY: NestedKey = (T3VF_KEY, "pair", "target_image")
#: True iff step t was accepted and t, t+n belong to the same episode.
PAIR_VALID_KEY: NestedKey = (T3VF_KEY, "pair", "valid")
#: Steps elapsed between the stored inputs and the target (== n for a full ring).
PAIR_AGE_KEY: NestedKey = (T3VF_KEY, "pair", "age")

#: Index of the episode an env is running (into the episode list it was given).
EPISODE_ID_KEY: NestedKey = (T3VF_KEY, "episode_id")

#: Boolean task-success flag written by the environments.
SUCCESS_KEY: NestedKey = "success"


def _as_tuple(key: NestedKey) -> tuple[str, ...]:
    return (key,) if isinstance(key, str) else tuple(key)


def pair_input_key(key: NestedKey, pair_inputs_key: NestedKey = PAIR_INPUTS_KEY) -> tuple[str, ...]:
    """Where the pairing stores input ``key`` inside a pair.

    Examples:
        >>> pair_input_key(("observation", "image"))
        ('t3vf', 'pair', 'inputs', 'observation', 'image')
    """
    return _as_tuple(pair_inputs_key) + _as_tuple(key)
