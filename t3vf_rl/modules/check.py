"""Conformance checker for the backbone contract: :func:`check_backbone`, like TorchRL's ``check_env_specs``.

A user who swaps in their own VF-VLA (a :class:`~t3vf_rl.modules.contract.VFBackbone`)
should learn that it breaks the contract from one call, not from an evaluation's
traceback. :func:`check_backbone` runs on that model what the project's own
contract tests assert on its backbones (``tests/modules/test_contract.py``,
``tests/modules/test_backbones.py``, ``tests/modules/test_adapters.py``):

* every contract member present and well-typed (:data:`CONTRACT_MEMBERS`);
* the forward: ``in_keys`` suffice, every ``out_keys`` entry is written, K samples
  ``[*B, K, chunk_size, action_dim]`` from one pass, distinct under
  ``RANDOM`` (and with no interaction type set), equal under ``DETERMINISTIC``;
  ``set_num_samples`` changes K; injected ``ACTION_NOISE_KEY`` honoured, row by row;
* the slots: ``set_num_slots(S)`` gives registered ``[S, ...]`` parameters equal
  to slot 0; a batch equals its rows one at a time; changing slot s moves only
  the rows of slot s, and moves their actions;
* per adaptable group: ``image_loss`` is ``[P]``, finite and differentiable in the
  group; the loss of slot-s pairs gives no gradient to other slots; batched pairs
  equal separate ones; the stored pair inputs give the raw inputs' loss and have
  ``pair_input_specs()``; a step on the group moves nothing else (no parameter,
  no buffer); writing the initial values back through ``.data`` (the trainer's
  reset) restores the forward and the loss exactly.

Every failure is collected as one line naming the member and what was expected,
then :class:`BackboneContractError` lists them all. The runs live in
:mod:`t3vf_rl.modules._check_runs`.

Comparisons of one computation done by different kernels (a batch against its
rows one at a time, the cached loss against the recomputed one) use a tolerance
tied to the dtype (:func:`tolerance`: 1e-4 relative in float32), never
bit-equality: CPUs and batch sizes pick different kernels. Bit-equality is used
only for the same call on the same data (reset, the same injected noise).

Departure from the project's own tests: they also assert, for the reference
model, that no weight outside the group gets gradient; the contract lets a
backbone leave frozen weights to the optimizer, so the checker asserts instead
that an update on the group moves nothing else.

Examples:
    >>> import sys; sys.path.insert(0, "tests")
    >>> from contract_backbone import ContractBackbone
    >>> report = check_backbone(ContractBackbone(image_size=16))
    >>> report.checks[:3]
    ['members', 'slots', 'forward']
    >>> class NoK(ContractBackbone):
    ...     def set_num_samples(self, num_samples):
    ...         raise RuntimeError("not wired")
    >>> check_backbone(NoK(image_size=16))
    Traceback (most recent call last):
    ...
    t3vf_rl.modules.check.BackboneContractError: NoK fails 1 check of the backbone contract:
      set_num_samples: raised RuntimeError: not wired; expected K to change, or ValueError when it cannot
"""

from __future__ import annotations

import copy
import dataclasses
from collections.abc import Sequence
from typing import Any

import torch
from tensordict import TensorDict, TensorDictBase
from torch import nn

from t3vf_rl import keys as K
from t3vf_rl.modules._check_common import SLOTS, _raised, tolerance
from t3vf_rl.modules.contract import VFBackbone
from t3vf_rl.tokenizer import ByteTokenizer

__all__ = ["BackboneContractError", "BackboneReport", "CONTRACT_MEMBERS", "check_backbone", "example_inputs",
           "tolerance"]

#: Every member of the contract and its kind ("method", or a value read as an attribute/property).
CONTRACT_MEMBERS: dict[str, str] = {
    "forward": "method", "in_keys": "value", "out_keys": "value", "num_slots": "value",
    "num_samples": "value", "set_num_samples": "method", "chunk_size": "value", "action_dim": "value",
    "image_size": "value", "action_noise_shape": "value", "reads_action_noise": "value",
    "adaptable_groups": "value", "adapted_parameters": "method", "set_num_slots": "method",
    "image_loss": "method", "pair_input_keys": "value", "pair_input_specs": "method",
    "prepare_group": "method", "check_group": "method",
}
#: Members the runs after the member check cannot do without.
CORE_MEMBERS: tuple[str, ...] = ("forward", "in_keys", "out_keys", "num_slots", "num_samples", "chunk_size",
                                 "action_dim", "adaptable_groups", "adapted_parameters", "set_num_slots",
                                 "image_loss", "pair_input_keys", "pair_input_specs")


class BackboneContractError(AssertionError):
    """A backbone fails the contract; ``failures`` holds one line per failure (``"member: found; expected ..."``)."""

    def __init__(self, backbone: str, failures: Sequence[str]):
        self.backbone, self.failures = backbone, list(failures)
        n = len(self.failures)
        super().__init__(f"{backbone} fails {n} check{'s' if n != 1 else ''} of the backbone contract:\n"
                         + "\n".join(f"  {line}" for line in self.failures))


@dataclasses.dataclass
class BackboneReport:
    """What :func:`check_backbone` ran on a conforming backbone: the passed checks and notes (skips, zero gradients)."""

    backbone: str
    checks: list[str]
    notes: list[str]

    def __str__(self) -> str:
        lines = [f"{self.backbone} passes the backbone contract ({len(self.checks)} checks: "
                 f"{', '.join(self.checks)})"]
        return "\n".join(lines + [f"  note: {n}" for n in self.notes])


def example_inputs(backbone: VFBackbone, batch_size: int = len(SLOTS), *, state_dim: int = 4,
                   instruction_length: int = 64, image_side: int = 64, seed: int = 0) -> TensorDict:
    """A random batch for ``backbone.in_keys``: uint8 image ``[3, H, H]`` (H: ``image_size``, else
    ``image_side``), float state ``[state_dim]``, byte tokens ``[instruction_length]``, slots ``0, 1, 2, 1, ...``.

    Raises ``KeyError`` naming an input key it cannot make (pass your own batch to :func:`check_backbone`).

    Examples:
        >>> import sys; sys.path.insert(0, "tests")
        >>> from contract_backbone import ContractBackbone
        >>> td = example_inputs(ContractBackbone(image_size=16), 2)
        >>> td["observation", "image"].shape, td["t3vf", "slot"].tolist()
        (torch.Size([2, 3, 16, 16]), [0, 1])
    """
    g = torch.Generator().manual_seed(seed)
    side = backbone.image_size or image_side
    texts = ["push the red cube to the zone", "put the blue block on the plate", "stack green on red"]
    makers = {
        K.IMAGE_KEY: lambda: torch.randint(0, 256, (batch_size, 3, side, side), dtype=torch.uint8, generator=g),
        K.STATE_KEY: lambda: torch.randn(batch_size, state_dim, generator=g),
        K.INSTRUCTION_TOKENS_KEY: lambda: ByteTokenizer(instruction_length)(
            [texts[i % len(texts)] for i in range(batch_size)]),
        K.SLOT_KEY: lambda: torch.tensor([SLOTS[i % len(SLOTS)] for i in range(batch_size)]),
    }
    out = TensorDict({}, batch_size=[batch_size])
    for key in backbone.in_keys:
        if key not in makers:
            raise KeyError(f"cannot make an example for input key {key!r}; pass inputs= (a batch with it)")
        out.set(key, makers[key]())
    return out


def check_backbone(backbone: nn.Module, inputs: TensorDictBase | None = None, *, state_dim: int = 4,
                   instruction_length: int = 64, seed: int = 0, inplace: bool = False) -> BackboneReport:
    """Check ``backbone`` against the whole backbone contract; raise one error listing every failure.

    Args:
        backbone: the model (a :class:`~t3vf_rl.modules.contract.VFBackbone`).
        inputs: an example batch (or one unbatched observation) holding ``in_keys``; the
            slot is set by the checker. Default: :func:`example_inputs` with
            ``state_dim`` and ``instruction_length`` (the tabletop suite's 4 and 64;
            LIBERO's state is 8-D).
        seed: seeds the checker's draws; torch's global RNG is restored afterwards.
        inplace: check ``backbone`` itself (it is left with 3 slots and changed
            values) instead of a deep copy, which doubles the memory: for a large
            model you will not use afterwards (``t3vf-rl check-backbone`` does this).

    Returns:
        a :class:`BackboneReport` (checks run, notes) when everything passes.

    Raises:
        BackboneContractError: one line per failure, naming the member and what was expected.
    """
    from t3vf_rl.modules._check_runs import Checker

    model = backbone if inplace else copy.deepcopy(backbone)
    checker = Checker(model, type(backbone).__name__)
    device = _device(model)
    with torch.random.fork_rng(devices=[device] if device.type == "cuda" else []):
        torch.manual_seed(seed)
        if check_members(checker):
            batch = _batch(checker, inputs, state_dim, instruction_length, seed)
            if batch is not None:
                checker.run(batch.to(device))
    if checker.failures:
        raise BackboneContractError(checker.name, checker.failures)
    return BackboneReport(checker.name, checker.passed, checker.notes)


def _device(model: nn.Module) -> torch.device:
    first = next(iter(model.parameters()), None)
    return first.device if first is not None else torch.device("cpu")


def _batch(checker: Any, inputs: TensorDictBase | None, state_dim: int, length: int,
           seed: int) -> TensorDictBase | None:
    """The checker's batch of ``len(SLOTS)`` rows: made, or the user's rows cycled, with the slots set."""
    model = checker.model
    if inputs is None:
        try:
            return example_inputs(model, state_dim=state_dim, instruction_length=length, seed=seed)
        except KeyError as err:
            checker.fail("in_keys", err.args[0], "keys the checker can make (image, state, tokens, slot)")
            return None
    rows = inputs.unsqueeze(0) if inputs.batch_dims == 0 else inputs.reshape(-1)
    batch = rows[torch.arange(len(SLOTS)) % rows.shape[0]].clone()
    batch.set(K.SLOT_KEY, torch.tensor(SLOTS))
    missing = [k for k in model.in_keys if k not in batch.keys(include_nested=True)]
    if missing:
        checker.fail("in_keys", f"{missing} missing from inputs=", "a batch holding every input key")
        return None
    return batch


def _positive_int(value: Any) -> bool:
    return isinstance(value, int) and not isinstance(value, bool) and value >= 1


def _member_problem(model: Any, name: str, value: Any) -> str | None:
    """What is wrong with ``value`` as contract member ``name`` (``None``: nothing)."""
    if CONTRACT_MEMBERS[name] == "method":
        return None if callable(value) else f"is a {type(value).__name__}; expected a method"
    if name in ("in_keys", "out_keys", "pair_input_keys"):
        if isinstance(value, (str, tuple)) or not isinstance(value, Sequence) or not value:
            return f"is {value!r}; expected a non-empty list of keys"
        if name == "in_keys" and K.SLOT_KEY not in value:
            return f"lacks SLOT_KEY {K.SLOT_KEY!r}; expected it: each row names the adaptation slot it uses"
        if name == "out_keys" and K.ACTION_SAMPLES_KEY not in value:
            return f"lacks ACTION_SAMPLES_KEY {K.ACTION_SAMPLES_KEY!r}; expected the K action samples"
        return None
    if name in ("num_slots", "num_samples", "chunk_size", "action_dim"):
        return None if _positive_int(value) else f"is {value!r}; expected an int >= 1"
    if name == "image_size":
        return None if value is None or _positive_int(value) else f"is {value!r}; expected None or an int >= 1"
    if name == "reads_action_noise":
        return None if isinstance(value, bool) else f"is {value!r}; expected a bool"
    if name == "adaptable_groups":
        ok = isinstance(value, Sequence) and not isinstance(value, str) and value
        return None if ok and all(isinstance(g, str) for g in value) else \
            f"is {value!r}; expected a non-empty sequence of group names"
    if name == "action_noise_shape":
        try:
            want = (int(model.num_samples), int(model.chunk_size) * int(model.action_dim))
        except Exception:  # noqa: BLE001 - the shape members are reported on their own
            return None
        got = tuple(value) if isinstance(value, (tuple, list, torch.Size)) else value
        return None if got == want else f"is {value!r}; expected (num_samples, chunk_size * action_dim) = {want}"
    return None


def check_members(checker: Any) -> bool:
    """Every contract member present and well-typed; False when a member the runs need is broken."""
    model, before = checker.model, len(checker.failures)
    if not isinstance(model, VFBackbone):
        checker.fail("backbone", f"is a {type(model).__name__}",
                     "a subclass of t3vf_rl.modules.contract.VFBackbone (its defaults and check_group)")
    broken = set()
    for name in CONTRACT_MEMBERS:
        try:
            value = getattr(model, name)
        except Exception as err:  # noqa: BLE001 - any failure to read a member is the finding
            checker.fail(name, _raised(err))
            broken.add(name)
            continue
        problem = _member_problem(model, name, value)
        if problem:
            checker.fail(name, problem)
            broken.add(name)
    if "pair_input_specs" not in broken:
        try:
            specs = model.pair_input_specs()
            if not isinstance(specs, dict):
                checker.fail("pair_input_specs()", f"returned a {type(specs).__name__}",
                             "a dict of unbatched TensorSpecs keyed like pair_input_keys")
                broken.add("pair_input_specs")
        except Exception as err:  # noqa: BLE001
            checker.fail("pair_input_specs()", _raised(err), "a dict of unbatched TensorSpecs")
            broken.add("pair_input_specs")
    if len(checker.failures) == before:
        checker.passed.append("members")
    skipped = sorted(broken & set(CORE_MEMBERS))
    if skipped:
        checker.notes.append(f"the runs (forward, slots, image loss) were skipped: they need {skipped}")
    return not skipped
