"""The VF backbone contract: what a Visual-Foresight VLA provides to T3VF.

The paper (Sec. 3.1) writes a VF-VLA as a backbone ``P(l, o_t, q)`` with an
image head ``I_h`` and an action head ``A_h``; ``h_act`` is computed after
``h_img`` (causal order), so the learnable queries ``q`` shape both the foresight
and the action. T3VF only needs four things from a backbone, and every core
component (variance, gate, pairing, pair buffer, query optimizer, TTT loop)
talks to it through them:

1. **A TensorDictModule forward** reading its ``in_keys`` (by default image,
   state, instruction tokens and the adaptation slot) and writing K action
   samples ``[*B, K, chunk, action_dim]`` at ``ACTION_SAMPLES_KEY`` from *one*
   backbone pass. Samples are random under ``ExplorationType.RANDOM`` and
   collapse to the mode under ``DETERMINISTIC``. It may also write a detached
   prefix cache (``PREFIX_CACHE_KEY``) and the foresight (``FORESIGHT_KEY``).
2. **Per-slot adapted parameters**: :meth:`adapted_parameters` returns the
   parameters of one named group, each with a leading slot dimension
   ``[num_slots, ...]``; sample i of a batch uses slot ``slot[i]``, and slots never
   mix (so a batched update of S slots equals S separate updates).
   :meth:`set_num_slots` replicates the checkpoint's values into S slots.
3. **An image loss on stored pairs**: :meth:`image_loss` takes the stored inputs
   of step t (a tensordict with the same layout as the forward's input) and
   the attained ``o_{t+n}`` and returns one loss per pair, differentiable with
   respect to the adapted parameters (the frozen ones are excluded by the
   optimizer, not by the backbone).
4. :attr:`pair_input_keys`: which keys of step t the pairing transform must
   keep for the loss (raw inputs, or a prefix cache for exact cached updates).

:class:`VFBackbone` is the abstract base; ``tests/`` hold a tiny backbone that
satisfies it, :mod:`t3vf_rl.modules.reference` the Mantis-shaped model.
"""

from __future__ import annotations

import abc
from collections.abc import Sequence

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey
from torch import nn
from torchrl.data import TensorSpec

from t3vf_rl import keys as K

__all__ = ["VFBackbone", "DEFAULT_GROUP"]

#: The parameter group adapted by default: the paper's learnable image queries.
DEFAULT_GROUP = "image_queries"


class VFBackbone(TensorDictModuleBase, abc.ABC):
    """Abstract Visual-Foresight backbone (see the module docstring for the contract).

    Subclasses set ``in_keys``/``out_keys`` and implement :meth:`forward`,
    :meth:`adapted_parameters`, :meth:`set_num_slots`, :meth:`image_loss` and
    the properties ``num_slots``, ``num_samples`` and ``adaptable_groups``.
    """

    in_keys: list[NestedKey]
    out_keys: list[NestedKey]

    #: True when the forward uses ``ACTION_NOISE_KEY`` (if present) as its sampling noise,
    #: so an evaluator can give every episode its own seeded noise.
    reads_action_noise: bool = False

    #: keys of step t the pairing must store; defaults to ``in_keys``.
    @property
    def pair_input_keys(self) -> list[NestedKey]:
        return list(self.in_keys)

    def pair_input_specs(self) -> dict[NestedKey, TensorSpec]:
        """Unbatched specs of pair inputs the *policy* writes (e.g. a prefix cache); the env has no spec for them."""
        return {}

    @property
    @abc.abstractmethod
    def num_slots(self) -> int:
        """Number of adaptation slots S currently allocated."""

    @property
    @abc.abstractmethod
    def num_samples(self) -> int:
        """K, the number of action samples drawn per forward."""

    @property
    @abc.abstractmethod
    def adaptable_groups(self) -> Sequence[str]:
        """Names of the parameter groups that can be adapted at test time."""

    @abc.abstractmethod
    def adapted_parameters(self, group: str = DEFAULT_GROUP) -> dict[str, nn.Parameter]:
        """The parameters of ``group``, each shaped ``[num_slots, ...]``."""

    @abc.abstractmethod
    def set_num_slots(self, num_slots: int) -> None:
        """Allocate ``num_slots`` slots, each initialised from slot 0's (checkpoint) values."""

    @abc.abstractmethod
    def image_loss(
        self, inputs: TensorDictBase, target_image: torch.Tensor, group: str | None = DEFAULT_GROUP
    ) -> torch.Tensor:
        """Per-pair image loss ``[P]`` of the foresight made from ``inputs`` against ``target_image``.

        ``group`` names the parameter group being adapted: a backbone may treat
        every other parameter as a constant (skipping their weight-gradient work);
        ``None`` lets gradient reach everything.
        """

    def check_group(self, group: str) -> None:
        """Raise a clear error for an unknown parameter group."""
        if group not in self.adaptable_groups:
            raise ValueError(
                f"group={group!r} is not an adaptable parameter group of "
                f"{type(self).__name__}; expected one of {list(self.adaptable_groups)}"
            )


def check_input_keys(td: TensorDictBase, keys: Sequence[NestedKey], who: str) -> None:
    """Raise a ``KeyError`` naming the first missing key (used by backbones and losses)."""
    for key in keys:
        if key not in td.keys(include_nested=True):
            raise KeyError(
                f"{who}: missing input key {key!r}; the tensordict has "
                f"{sorted(map(str, td.keys(include_nested=True, leaves_only=True)))}"
            )


def default_in_keys() -> list[NestedKey]:
    """The default backbone inputs: image, state, instruction tokens, slot."""
    return [K.IMAGE_KEY, K.STATE_KEY, K.INSTRUCTION_TOKENS_KEY, K.SLOT_KEY]
