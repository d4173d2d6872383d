"""The adapted groups of the Mantis-shaped backbones: which loss moves which group, what a group's pairs hold.

A mixin of :class:`~t3vf_rl.modules.reference.ForesightVLABase` (kept out of
``_base.py``), implementing the contract's group members:

* :meth:`loss_groups` declares which adaptable groups each loss has a gradient
  in. ``image_loss`` (L_img) reads only the image queries' final states, and
  the action queries come after them in causal order, so L_img does not depend
  on ``action_queries``: adapting them with it changes nothing. ``action_loss``
  reaches every group (the action queries read the image queries).
  ``tests/modules/test_groups.py`` checks the declaration against the actual
  gradients of both backbones.
* :meth:`prepare_group` / :meth:`check_pair_inputs`: a prefix group
  (:data:`PREFIX_GROUPS`) changes the prefix, so its loss must recompute the
  prefix from the raw inputs, which the pairs hold only after ``prepare_group``
  (with ``cache_prefix`` on they hold the detached prefix cache, a constant).
"""

from __future__ import annotations

from collections.abc import Sequence

from tensordict.utils import NestedKey

from t3vf_rl import keys as K

__all__ = ["PREFIX_GROUPS", "AdaptedGroups"]

#: Adapted groups that live in the prefix: their image loss recomputes the prefix from the raw inputs.
PREFIX_GROUPS: tuple[str, ...] = ("encoder_norm",)
#: Groups after the image queries in causal order: the image loss has no gradient in them.
_AFTER_IMAGE_QUERIES: tuple[str, ...] = ("action_queries",)


class AdaptedGroups:
    """Group members of the VF contract for the backbones of ``ForesightVLABase``.

    Examples:
        >>> from t3vf_rl.modules import ReferenceVF, ReferenceVFConfig
        >>> model = ReferenceVF(ReferenceVFConfig.tiny())
        >>> "action_queries" in model.loss_groups("image_loss"), "action_queries" in model.loss_groups("action_loss")
        (False, True)
        >>> model.check_pair_inputs("encoder_norm")
        Traceback (most recent call last):
        ...
        ValueError: group='encoder_norm' adapts the prefix: ...
        >>> model.prepare_group("encoder_norm"); model.check_pair_inputs("encoder_norm")
    """

    #: Also store the raw inputs in each pair (needed to adapt a prefix group with the cache on).
    store_raw_inputs: bool = False

    def prepare_group(self, group: str) -> None:
        """Make :attr:`pair_input_keys` hold what adapting ``group`` needs (call before building envs)."""
        self.check_group(group)
        self.store_raw_inputs = group in PREFIX_GROUPS

    def loss_groups(self, loss: str = "image_loss") -> Sequence[str]:
        """The adaptable groups ``loss`` (``"image_loss"`` or ``"action_loss"``) has a gradient in."""
        if loss == "image_loss":
            return tuple(g for g in self.adaptable_groups if g not in _AFTER_IMAGE_QUERIES)
        return tuple(self.adaptable_groups)

    def check_pair_inputs(self, group: str) -> None:
        """Raise a ``ValueError`` if the pairs, as :attr:`pair_input_keys` now stores them, cannot adapt ``group``."""
        self.check_group(group)
        keys: list[NestedKey] = list(self.pair_input_keys)
        raw = (K.IMAGE_KEY, K.STATE_KEY, K.INSTRUCTION_TOKENS_KEY)
        if group in PREFIX_GROUPS and any(k not in keys for k in raw):
            raise ValueError(
                f"group={group!r} adapts the prefix: its image loss needs the raw inputs (image, state, "
                f"tokens) in every pair, but the pairing stores {keys}; call "
                f"backbone.prepare_group({group!r}) before building the env (or pass group={group!r} "
                "to make_t3vf_env)"
            )
