"""Assembling the pieces: the T3VF env transforms, the policy and the methods of the paper's tables."""

from __future__ import annotations

from dataclasses import dataclass, field

from tensordict.nn import TensorDictSequential
from tensordict.utils import NestedKey
from torchrl.data import TensorSpec
from torchrl.envs import Compose, EnvBase, TransformedEnv

from t3vf_rl.modules.action_variance import ActionVariance
from t3vf_rl.modules.contract import VFBackbone, pairing_keys
from t3vf_rl.transforms import (
    AdaptationSlot,
    DelayedPairing,
    FamiliarityGate,
    FiniteCheck,
    RollingQuantileGate,
    TokenizeInstruction,
)
from t3vf_rl.ttt.config import GateConfig

__all__ = ["GateConfig", "METHODS", "Method", "make_t3vf_env", "make_policy", "method_preset"]


@dataclass
class Method:
    """One row of the paper's tables: whether to adapt and how to gate."""

    name: str
    adapt: bool
    gate: GateConfig = field(default_factory=GateConfig)


#: The methods of Table 1 / Table 2. Every method executes the K-sample mean
#: (same action-selection rule), so only the update differs.
METHODS: tuple[str, ...] = ("base", "ttt", "ttt-fixed", "t3vf", "t3vf-history")


def method_preset(name: str, *, gate: GateConfig | None = None, fixed_threshold: float | None = None) -> Method:
    """The :class:`Method` called ``name`` (``gate`` overrides the gate of ``t3vf``)."""
    if name == "base":
        return Method(name, adapt=False, gate=gate or GateConfig())
    if name == "ttt":
        return Method(name, adapt=True, gate=GateConfig(mode="off"))
    if name == "ttt-fixed":
        if fixed_threshold is None:
            raise ValueError("method 'ttt-fixed' needs fixed_threshold (tau), e.g. chosen on validation episodes")
        return Method(name, adapt=True, gate=GateConfig(mode="fixed", threshold=fixed_threshold))
    if name == "t3vf":
        return Method(name, adapt=True, gate=gate or GateConfig())
    if name == "t3vf-history":
        return Method(name, adapt=True, gate=GateConfig(mode="history"))
    raise ValueError(f"method={name!r} is unknown; expected one of {list(METHODS)}")


def make_t3vf_env(
    base_env: EnvBase,
    backbone: VFBackbone,
    *,
    num_envs: int,
    gap: int = 4,
    gate: GateConfig | None = None,
    shared_slot: bool = False,
    input_specs: dict[NestedKey, TensorSpec] | None = None,
    group: str | None = None,
    check_finite: bool = True,
    familiarity: FamiliarityGate | None = None,
) -> TransformedEnv:
    """Wrap a batched env with the finiteness check, tokens, slots, the gate(s) and the pairing, in that order.

    Calls ``backbone.set_num_slots`` (``num_envs`` slots, or 1 with ``shared_slot``)
    when the count differs, so build optimizers after this call. The pairing
    stores :func:`~t3vf_rl.modules.contract.pairing_keys` (``SLOT_KEY`` added).

    The order matters: the pairing stores the slot and tokens of step t and
    reads the gate's decision for step t from the same step's ``next``; the
    :class:`~t3vf_rl.transforms.FiniteCheck` comes first, so a NaN/inf
    observation is refused before anything stores it and a NaN/inf action right
    before the base env steps it.

    Args:
        base_env: the batched env of ``num_envs`` envs.
        backbone: the VF backbone the policy runs.
        num_envs: N.
        gap: n, the pairing's delay.
        gate: the gate's settings (default: the paper's rolling gate).
        shared_slot: one adaptation slot for all envs.
        input_specs: extra specs of pair inputs the policy writes.
        group: the parameter group a trainer will adapt: ``backbone.prepare_group(group)``
            is called first, so the pairs hold what its loss needs (a prefix group such as
            ``encoder_norm`` needs the raw inputs). ``None``: the backbone as it is.
        check_finite: add the :class:`~t3vf_rl.transforms.FiniteCheck` (default). ``False``
            is the opt-out (the reference backbones still refuse non-finite inputs they read).
        familiarity: an optional :class:`~t3vf_rl.transforms.FamiliarityGate` (ours), placed after the
            variance gate: an episode whose first frame is unfamiliar is rejected at every step.

    Examples:
        >>> import sys; sys.path.insert(0, "tests")
        >>> from mocks import CountingVLAEnv, TinyBackbone
        >>> from torchrl.envs import SerialEnv
        >>> env = make_t3vf_env(SerialEnv(2, CountingVLAEnv), TinyBackbone(num_slots=2), num_envs=2, gap=2)
        >>> sorted(env.reset()["t3vf"].keys())
        ['accept', 'episode_id', 'instruction_tokens', 'pair', 'slot']
    """
    gate = gate or GateConfig()
    if group is not None:
        backbone.prepare_group(group)
    specs = {**backbone.pair_input_specs(), **(input_specs or {})}
    slots = 1 if shared_slot else num_envs
    if backbone.num_slots != slots:
        backbone.set_num_slots(slots)
    return TransformedEnv(
        base_env,
        Compose(
            *([FiniteCheck()] if check_finite else []),
            TokenizeInstruction(num_envs),
            AdaptationSlot(num_envs, shared=shared_slot),
            RollingQuantileGate(
                num_envs,
                mode=gate.mode,
                window=gate.window,
                rho=gate.rho,
                warmup=gate.warmup,
                threshold=gate.threshold,
                interpolation=gate.interpolation,
            ),
            *([familiarity] if familiarity is not None else []),
            DelayedPairing(num_envs, gap=gap, input_keys=pairing_keys(backbone), input_specs=specs),
        ),
    )


def make_policy(backbone: VFBackbone, *, select: str = "mean") -> TensorDictSequential:
    """The T3VF policy: the backbone's K samples, then :class:`ActionVariance` (executes the mean)."""
    return TensorDictSequential(backbone, ActionVariance(select=select))
