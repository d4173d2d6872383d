"""The VF backbone contract: what a Visual-Foresight VLA provides to T3VF.

The paper (Sec. 3.1) writes a VF-VLA as a backbone ``P(l, o_t, q)`` with an
image head ``I_h`` and an action head ``A_h``; ``h_act`` is computed after
``h_img`` (causal order), so the learnable queries ``q`` shape both the foresight
and the action. Every core component (variance, gate, pairing, pair buffer,
query optimizer, TTT loop, the eval runner) talks to a backbone only through
the members below; nothing reads a private attribute or duck-types a config.

1. **A TensorDictModule forward** reading its ``in_keys`` (by default image,
   state, instruction tokens and the adaptation slot) and writing K action
   samples ``[*B, K, chunk_size, action_dim]`` at ``ACTION_SAMPLES_KEY`` from
   *one* backbone pass. Samples are random under ``ExplorationType.RANDOM``
   and collapse to the mode under ``DETERMINISTIC`` (K copies of one sample,
   equal bit for bit: some CPUs' batched kernels round K identical rows
   differently); ``interaction_type()``
   may also be ``None`` (e.g. the Collector's first probing call, or a plain
   ``module(td)``): treat it as random. It may also write a detached prefix
   cache (``PREFIX_CACHE_KEY``) and the foresight (``FORESIGHT_KEY``).
2. **Shapes** the env side and the evaluator need: :attr:`image_size` (the
   square side of the uint8 image it reads; ``None``: any size),
   :attr:`chunk_size`, :attr:`action_dim`, :attr:`num_samples` (K) with
   :meth:`set_num_samples`, and :attr:`action_noise_shape` (the per-env
   standard-normal noise ``[K, chunk_size * action_dim]`` a backbone with
   ``reads_action_noise = True`` takes at ``ACTION_NOISE_KEY`` instead of
   drawing its own, so an evaluator can seed every episode).
3. **Per-slot adapted parameters**: :meth:`adapted_parameters` returns the
   parameters of one named group, each with a leading slot dimension
   ``[num_slots, ...]``; sample i of a batch uses slot ``slot[i]``, and slots never
   mix (so a batched update of S slots equals S separate updates).
   :meth:`set_num_slots` replicates the checkpoint's values into S slots;
   :func:`~t3vf_rl.ttt.recipe.make_t3vf_env` calls it (S = number of envs, or 1
   with a shared slot), so optimizers must be built after it. Queries that live
   as extra rows of a token-embedding table (Mantis' meta queries) become a group
   through :class:`~t3vf_rl.modules.queries.EmbeddingRowQueries`: per-slot copies
   of the selected rows, the rest of the table frozen and shared.
4. **An image loss on stored pairs**: :meth:`image_loss` takes the stored inputs
   of step t (a tensordict with the same layout as the forward's input, batch
   ``[P]``) and the attained ``o_{t+n}`` (uint8 ``[P, 3, H, W]``, exactly as the
   env emits ``IMAGE_KEY``) and returns one loss per pair ``[P]``,
   differentiable with respect to the adapted parameters (the frozen ones are
   excluded by the optimizer, not by the backbone). The loss may be of any form
   the model was trained with: pixel MSE (the reference model), flow matching
   on latents with a random timestep (Mantis), token cross-entropy (F1-VLA).
   Randomness inside it (timesteps, noise) is the backbone's business.
5. :attr:`pair_input_keys`: which keys of step t the pairing transform must
   keep for the loss (raw inputs, or a prefix cache for exact cached updates).
   ``SLOT_KEY`` is needed by the loss (which slot a pair adapts):
   :func:`pairing_keys` adds it when a backbone leaves it out, and
   ``make_t3vf_env`` uses that.
6. **Which loss moves which group**: :meth:`loss_groups` names the adaptable
   groups a loss method has a gradient in (the reference model's image loss
   cannot reach its action queries, which come after the image queries in
   causal order); ``check_group(group, loss="image_loss")`` refuses the others
   and :class:`~t3vf_rl.ttt.TTTTrainer` calls it, with :meth:`check_pair_inputs`
   (the stored pairs hold what the group's loss reads), when it is built.
7. **Non-finite inputs**: a forward given a NaN or inf in a float input it
   reads (the state, a float image) should raise ``NonFiniteError`` (a
   ``ValueError``; :mod:`t3vf_rl.transforms` exports it) naming the key and the
   batch rows, and write nothing; so should one whose action samples come out
   non-finite from finite inputs: a finite but huge input (a state of 1e30)
   overflows inside the model, and the error gives the inputs' magnitudes.
   Finite inputs that stay finite are the model's business (no range check),
   and their outputs are bit-identical with or without the check (it only
   reads: one ``isfinite`` reduction per float tensor, one host sync per
   forward). The losses do not check: a non-finite loss makes the trainer skip
   that slot's update. The reference and HF backbones and the Mantis adapter
   do this (``t3vf_rl._finite.check_forward``). The pipeline does not rely on
   it: :class:`~t3vf_rl.transforms.FiniteCheck` on the env refuses non-finite
   observations and actions whatever the backbone (``make_t3vf_env`` adds it).

:class:`VFBackbone` is the abstract base; ``tests/`` hold a tiny backbone that
satisfies it (and ``tests/contract_backbone.py`` one written only against this
docstring), :mod:`t3vf_rl.modules.reference` the Mantis-shaped model and
:mod:`t3vf_rl.modules.adapters` the wrapper for Mantis-class models.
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

__all__ = ["VFBackbone", "DEFAULT_GROUP", "pairing_keys", "check_input_keys", "default_in_keys"]

#: The parameter group adapted by default: the paper's learnable image queries.
DEFAULT_GROUP = "image_queries"


class VFBackbone(TensorDictModuleBase, abc.ABC):
    """Abstract Visual-Foresight backbone (see the module docstring for the contract).

    Subclasses set ``in_keys``/``out_keys`` and implement :meth:`forward`,
    :meth:`adapted_parameters`, :meth:`set_num_slots`, :meth:`image_loss` and
    the properties ``num_slots``, ``num_samples`` and ``adaptable_groups``; they
    should also implement ``chunk_size``, ``action_dim`` and :meth:`set_num_samples`.
    ``image_size``, ``action_noise_shape``, ``pair_input_keys``, ``pair_input_specs``
    and :meth:`prepare_group` have defaults.

    Contract 0.2 (package 0.2.0) added ``chunk_size``, ``action_dim``,
    ``set_num_samples``, ``image_size`` and ``action_noise_shape``. So that a
    backbone written against 0.1 still instantiates, the first three have
    defaults that read what the 0.1 evaluator read: ``chunk_size`` and
    ``action_dim`` from ``self.config`` (or a plain ``chunk`` / ``action_dim``
    attribute set in ``__init__``), and ``set_num_samples`` assigns
    ``self.num_samples`` where the class allows it (else ``ValueError``: K stays
    fixed). Where none applies, reading the member raises ``NotImplementedError``
    naming it. ``docs/modules.md`` ("Upgrading a backbone") says how to write them;
    :func:`t3vf_rl.modules.check_backbone` checks every member.

    Examples:
        A backbone written against contract 0.1 (a ``config`` with ``chunk_size`` /
        ``action_dim``, a settable ``num_samples``) instantiates and gets the new members:

        >>> from types import SimpleNamespace
        >>> class Old(VFBackbone):
        ...     num_slots, num_samples, adaptable_groups = 1, 5, ("image_queries",)
        ...     def __init__(self):
        ...         super().__init__()
        ...         self.config = SimpleNamespace(chunk_size=4, action_dim=7)
        ...     def adapted_parameters(self, group="image_queries"): return {}
        ...     def set_num_slots(self, num_slots): pass
        ...     def image_loss(self, inputs, target_image, group="image_queries"): return None
        ...     def forward(self, td): return td
        >>> old = Old()
        >>> old.set_num_samples(3)
        >>> old.chunk_size, old.action_dim, old.action_noise_shape
        (4, 7, (3, 28))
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

    def set_num_samples(self, num_samples: int) -> None:
        """Draw ``num_samples`` (K) action samples per forward from now on (raise ``ValueError`` if unsupported).

        Default (contract 0.1 backbones): nothing to do when K is unchanged; else
        assign ``self.num_samples`` (a plain attribute or a property with a setter,
        what the 0.1 evaluator did); a read-only ``num_samples`` keeps K fixed and
        raises ``ValueError``.
        """
        k = int(num_samples)
        if k == int(self.num_samples):
            return
        try:
            self.num_samples = k
        except AttributeError:
            raise ValueError(f"{type(self).__name__} draws K={self.num_samples} samples and implements "
                             f"neither set_num_samples nor a settable num_samples (asked for K={k})") from None
        if int(self.num_samples) != k:
            raise ValueError(f"{type(self).__name__}: num_samples stayed {self.num_samples} after setting it to {k}")

    @property
    def chunk_size(self) -> int:
        """Actions per predicted chunk (the samples' third-last dimension).

        Default (contract 0.1 backbones): ``self.config.chunk_size``, else a
        ``chunk``/``chunk_size`` attribute set on the instance; else ``NotImplementedError``.
        """
        return self._legacy_shape("chunk_size", "chunk")

    @chunk_size.setter
    def chunk_size(self, value: int) -> None:
        self.__dict__["_legacy_chunk_size"] = int(value)  # ``self.chunk_size = 4`` in an old __init__

    @property
    def action_dim(self) -> int:
        """Size of one action.

        Default (contract 0.1 backbones): ``self.config.action_dim``, else an
        ``action_dim`` attribute set on the instance; else ``NotImplementedError``.
        """
        return self._legacy_shape("action_dim")

    @action_dim.setter
    def action_dim(self, value: int) -> None:
        self.__dict__["_legacy_action_dim"] = int(value)  # ``self.action_dim = 7`` in an old __init__

    def _legacy_shape(self, name: str, attribute: str | None = None) -> int:
        """A shape member of a contract-0.1 backbone: from its config, else from a plain attribute."""
        config = self.__dict__.get("config")
        if config is None:
            config = self.__dict__.get("_modules", {}).get("config")  # a config that is an nn.Module
        if config is not None and isinstance(getattr(config, name, None), int):
            return int(getattr(config, name))
        for key in (f"_legacy_{name}", attribute):
            if key is not None and isinstance(self.__dict__.get(key), int):
                return int(self.__dict__[key])
        raise NotImplementedError(
            f"{type(self).__name__}.{name}: not defined; backbone contract 0.2 needs it as a property "
            f"(no config.{name} or attribute to derive it from; see docs/modules.md, 'Upgrading a backbone')")

    @property
    def image_size(self) -> int | None:
        """Side of the square uint8 image ``[3, H, H]`` the forward reads; ``None``: any size."""
        return None

    @property
    def state_dim(self) -> int | None:
        """Size of the float state at ``STATE_KEY`` the forward reads; ``None``: not declared (not checked).

        The evaluator checks it, with :attr:`action_dim`, :attr:`image_size` and
        :attr:`chunk_size`, against the suite's declared shapes before building an env.
        """
        return None

    @property
    def action_noise_shape(self) -> tuple[int, int]:
        """Per-env shape ``(K, chunk_size * action_dim)`` of the noise read at ``ACTION_NOISE_KEY``."""
        return (int(self.num_samples), int(self.chunk_size) * int(self.action_dim))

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

    def prepare_group(self, group: str) -> None:
        """Called before the env is built to adapt ``group``: a backbone may change
        :attr:`pair_input_keys` (e.g. store raw inputs for a group inside a cached prefix).
        The default only checks the name."""
        self.check_group(group)

    def loss_groups(self, loss: str = "image_loss") -> Sequence[str]:
        """The adaptable groups the loss method ``loss`` has a gradient in (adapting any other
        group with it changes nothing). The default claims every group: a backbone that does not
        know says so, and the trainer still never counts an update that moved nothing."""
        return tuple(self.adaptable_groups)

    def check_pair_inputs(self, group: str) -> None:
        """Raise a ``ValueError`` if pairs stored with the current :attr:`pair_input_keys` cannot
        feed the image loss of ``group`` (e.g. :meth:`prepare_group` was not called). The default
        only checks the name."""
        self.check_group(group)

    def check_group(self, group: str, loss: str | None = None) -> None:
        """Raise a clear error for an unknown parameter group, or (``loss`` given) one that
        the loss method ``loss`` cannot move (not in :meth:`loss_groups`)."""
        if group not in self.adaptable_groups:
            raise ValueError(
                f"group={group!r} is not an adaptable parameter group of "
                f"{type(self).__name__}; expected one of {list(self.adaptable_groups)}"
            )
        if loss is not None and group not in self.loss_groups(loss):
            raise ValueError(
                f"group={group!r} cannot be adapted with {type(self).__name__}.{loss}: the loss has "
                f"no gradient in it, so every update would change nothing; {loss} moves "
                f"{list(self.loss_groups(loss))}"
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


def pairing_keys(backbone: VFBackbone) -> list[NestedKey]:
    """``backbone.pair_input_keys`` with ``SLOT_KEY`` added when missing (the loss needs each pair's slot).

    Examples:
        >>> import sys; sys.path.insert(0, "tests")
        >>> from mocks import TinyBackbone
        >>> K.SLOT_KEY in pairing_keys(TinyBackbone())
        True
    """
    keys = list(backbone.pair_input_keys)
    if K.SLOT_KEY not in keys:
        keys.append(K.SLOT_KEY)
    return keys
