"""Delayed predicted-attained pairing (paper Sec. 3.2): inputs of step t meet o_{t+n}."""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.utils import NestedKey
from torchrl.data import Categorical, Composite, TensorSpec, Unbounded
from torchrl.envs.transforms import Transform

from t3vf_rl import keys as K
from t3vf_rl.transforms._utils import check_positive_int, reset_mask

__all__ = ["DelayedPairing"]


class DelayedPairing(Transform):
    """Keep the model inputs of the last ``gap`` steps per env and pair them with o_{t+n}.

    At step t the model sees o_t (and whatever else ``input_keys`` names: state,
    instruction tokens, adaptation slot, a prefix cache written by the policy...)
    and predicts o_hat_{t+n}. This transform stores those inputs in a ring of
    ``gap`` entries per env and, in the step whose *next* observation is
    o_{t+n}, writes the pair to ``("next", *pair_key)``::

        pair: {inputs: {<input_keys of step t>}, target_image: o_{t+n},
               valid: accepted at t and same episode, age: steps since t}

    The gate's decision for step t is read from the same step's ``next``
    (put the gate *before* this transform in a :class:`~torchrl.envs.Compose`);
    with ``accept_key=None`` every step counts as accepted. Pairs never cross
    resets: the rings of envs flagged in ``"_reset"`` are emptied, so the first
    ``gap`` steps of an episode emit invalid pairs. Everything is vectorised over
    envs (one global ring position, since all envs of a batched env step together).

    Buffers are allocated up front, from the parent env's observation spec (or
    ``input_specs`` for keys the env does not produce, such as a policy-written
    prefix cache). A key missing from a step's input (no policy, e.g. in
    :func:`~torchrl.envs.utils.check_env_specs`) is stored as zeros and its pair
    is invalid when the accept flag is missing too.

    Args:
        num_envs: N, the number of envs of the batched env.
        gap: n, the foresight gap. Defaults to 4.
        input_keys: the step-t keys a pair must carry (what ``backbone.image_loss``
            needs: ``backbone.pair_input_keys``). Defaults to image, state,
            instruction tokens and slot.
        input_specs: unbatched specs for input keys the env's observation spec lacks.
        image_key: the observation whose value at t+n is the target.
        accept_key: the gate decision (``None``: accept all).
        pair_key: root of the emitted pair.

    Examples:
        >>> from tensordict import TensorDict
        >>> from torchrl.data import Unbounded
        >>> spec = {("observation", "image"): Unbounded((1,), dtype=torch.uint8)}
        >>> pairing = DelayedPairing(num_envs=1, gap=2, input_keys=[("observation", "image")],
        ...                          input_specs=spec, accept_key=None)
        >>> out = []
        >>> for t in range(4):
        ...     td = TensorDict({("observation", "image"): torch.tensor([[t]], dtype=torch.uint8),
        ...                      ("next", "observation", "image"): torch.tensor([[t + 1]], dtype=torch.uint8)}, [1])
        ...     pair = pairing(td)["next", "t3vf", "pair"]
        ...     out.append((pair["inputs", "observation", "image"].item(), pair["target_image"].item(), pair["valid"].item()))
        >>> out  # (input at t, target o_{t+2}) from the second step on
        [(0, 1, False), (0, 2, True), (1, 3, True), (2, 4, True)]
    """

    def __init__(
        self,
        num_envs: int = 1,
        *,
        gap: int = 4,
        input_keys: Sequence[NestedKey] | None = None,
        input_specs: Mapping[NestedKey, TensorSpec] | None = None,
        image_key: NestedKey = K.IMAGE_KEY,
        accept_key: NestedKey | None = K.ACCEPT_KEY,
        pair_key: NestedKey = K.PAIR_KEY,
    ):
        check_positive_int("num_envs", num_envs)
        check_positive_int("gap", gap)
        if input_keys is None:
            input_keys = [K.IMAGE_KEY, K.STATE_KEY, K.INSTRUCTION_TOKENS_KEY, K.SLOT_KEY]
        input_keys = [k if isinstance(k, str) else tuple(k) for k in input_keys]
        if not input_keys:
            raise ValueError("input_keys=[] : a pair needs at least one input key")
        if len(set(input_keys)) != len(input_keys):
            raise ValueError(f"input_keys={input_keys!r} has duplicates")
        super().__init__(in_keys=list(input_keys), out_keys=[pair_key])
        self.num_envs = num_envs
        self.gap = gap
        self.input_keys = input_keys
        self.input_specs = {
            (k if isinstance(k, str) else tuple(k)): v for k, v in (input_specs or {}).items()
        }
        self.image_key = image_key
        self.accept_key = accept_key
        self.pair_key = pair_key
        self.register_buffer("filled", torch.zeros(num_envs, dtype=torch.long))
        self.register_buffer("position", torch.zeros((), dtype=torch.long))
        self.register_buffer("accepted", torch.zeros(gap, num_envs, dtype=torch.bool))
        self._allocated = False
        if all(k in self.input_specs for k in input_keys) and image_key in self.input_specs:
            self._allocate(self.input_specs)

    # -- buffers -----------------------------------------------------------------------
    @staticmethod
    def _name(i: int) -> str:
        return f"ring_{i}"

    def _allocate(self, specs: Mapping[NestedKey, TensorSpec]) -> None:
        """Allocate one ``[gap, N, *shape]`` ring per input key (a step's entry is contiguous)."""
        for i, key in enumerate(self.input_keys):
            spec = specs[key]
            self.register_buffer(
                self._name(i),
                torch.zeros((self.gap, self.num_envs, *spec.shape), dtype=spec.dtype, device=spec.device),
            )
        self._allocated = True

    def _unbatched_specs(self) -> dict[NestedKey, TensorSpec]:
        """Specs of the input keys, without the env batch dims."""
        specs: dict[NestedKey, TensorSpec] = {}
        parent_obs = self.parent.full_observation_spec if self.parent is not None else None
        batch_dims = len(self.parent.batch_size) if self.parent is not None else 0
        for key in list(self.input_keys) + [self.image_key]:
            if key in self.input_specs:
                specs[key] = self.input_specs[key]
            elif parent_obs is not None and key in parent_obs.keys(True, True):
                spec = parent_obs[key]
                specs[key] = spec[(0,) * batch_dims] if batch_dims else spec
            else:
                raise KeyError(
                    f"DelayedPairing: no spec for input key {key!r}: it is not in the env's observation "
                    "spec; pass its unbatched spec in input_specs (e.g. for a policy-written prefix cache)"
                )
        return specs

    def _ensure_allocated(self) -> None:
        if not self._allocated:
            self._allocate(self._unbatched_specs())

    def _load_from_state_dict(self, state_dict, prefix, local_metadata, strict, missing_keys, unexpected_keys, error_msgs):  # noqa: E501
        # Rings are sized from specs; allocate them from the checkpoint when not yet attached.
        if not self._allocated and all(prefix + self._name(i) in state_dict for i in range(len(self.input_keys))):
            for i in range(len(self.input_keys)):
                t = state_dict[prefix + self._name(i)]
                self.register_buffer(self._name(i), torch.zeros_like(t))
            self._allocated = True
        super()._load_from_state_dict(state_dict, prefix, local_metadata, strict, missing_keys, unexpected_keys, error_msgs)  # noqa: E501

    def ring(self, key: NestedKey) -> torch.Tensor:
        """The ``[gap, N, *shape]`` ring of ``key``."""
        self._ensure_allocated()
        return getattr(self, self._name(self.input_keys.index(key if isinstance(key, str) else tuple(key))))

    # -- the pairing --------------------------------------------------------------------
    @torch.no_grad()
    def _pair(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        self._ensure_allocated()
        batch = next_tensordict.batch_size
        n = self.num_envs
        pos = int(self.position)
        # 1. store the inputs of step t at the current ring position.
        for i, key in enumerate(self.input_keys):
            ring = getattr(self, self._name(i))
            value = tensordict.get(key, None)
            if value is None:
                ring[pos].zero_()
            else:
                ring[pos] = value.reshape(ring.shape[1:])
        if self.accept_key is None:
            accepted = torch.ones(n, dtype=torch.bool, device=self.accepted.device)
        else:
            acc = next_tensordict.get(self.accept_key, None)
            accepted = (
                torch.zeros(n, dtype=torch.bool, device=self.accepted.device)
                if acc is None
                else acc.reshape(n).to(self.accepted.device, torch.bool)
            )
        self.accepted[pos] = accepted
        self.filled.add_(1)
        # 2. the oldest entry (step t+1-n) meets o_{t+1}: that is the pair (inputs_{t'}, o_{t'+n}).
        oldest = (pos + 1) % self.gap
        self.position.fill_((pos + 1) % self.gap)
        complete = self.filled >= self.gap
        age = torch.clamp(self.filled, max=self.gap)
        inputs = TensorDict({}, batch_size=batch, device=next_tensordict.device)
        for i, key in enumerate(self.input_keys):
            ring = getattr(self, self._name(i))
            inputs.set(key, ring[oldest].clone().reshape((*batch, *ring.shape[2:])))
        target = next_tensordict.get(self.image_key, None)
        if target is None:
            raise KeyError(f"DelayedPairing: the next observation has no {self.image_key!r}")
        pair = TensorDict(
            {
                "inputs": inputs,
                "target_image": target,
                "valid": (complete & self.accepted[oldest]).reshape(batch),
                "age": age.reshape(batch),
            },
            batch_size=batch,
        )
        next_tensordict.set(self.pair_key, pair)
        return next_tensordict

    def reset_envs(self, mask: torch.Tensor) -> None:
        """Empty the rings of the envs in ``mask`` (``bool [N]``): pairs never cross resets."""
        mask = mask.to(self.filled.device)
        self.filled.masked_fill_(mask, 0)
        self.accepted.masked_fill_(mask.unsqueeze(0), False)

    def _empty_pair(self, batch: torch.Size, device) -> TensorDict:
        specs = self._unbatched_specs() if self.parent is not None else None
        inputs = TensorDict({}, batch_size=batch, device=device)
        for i, key in enumerate(self.input_keys):
            ring = getattr(self, self._name(i))
            inputs.set(key, torch.zeros((*batch, *ring.shape[2:]), dtype=ring.dtype, device=ring.device))
        image = specs[self.image_key] if specs is not None else self.input_specs[self.image_key]
        return TensorDict(
            {
                "inputs": inputs,
                "target_image": image.zero(batch),
                "valid": torch.zeros(batch, dtype=torch.bool),
                "age": torch.zeros(batch, dtype=torch.long),
            },
            batch_size=batch,
        )

    # -- TorchRL transform API -------------------------------------------------------------
    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        return self._pair(tensordict, next_tensordict)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        # No-env use: `tensordict` holds step t and its "next" entry.
        next_td = tensordict.get("next")
        self._pair(tensordict, next_td)
        return tensordict

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        self._ensure_allocated()
        self.reset_envs(reset_mask(tensordict, self.num_envs))
        tensordict_reset.set(self.pair_key, self._empty_pair(tensordict_reset.batch_size, tensordict_reset.device))
        return tensordict_reset

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        batch = observation_spec.shape
        specs = self._unbatched_specs()
        self._ensure_allocated()
        inputs = Composite(shape=batch, device=observation_spec.device)
        for key in self.input_keys:
            inputs[key] = specs[key].expand(*batch, *specs[key].shape).clone()
        image = specs[self.image_key]
        observation_spec[self.pair_key] = Composite(
            inputs=inputs,
            target_image=image.expand(*batch, *image.shape).clone(),
            valid=Categorical(2, shape=batch, dtype=torch.bool, device=observation_spec.device),
            age=Unbounded(shape=batch, dtype=torch.long, device=observation_spec.device),
            shape=batch,
            device=observation_spec.device,
        )
        return observation_spec

    def __repr__(self) -> str:
        return f"{type(self).__name__}(num_envs={self.num_envs}, gap={self.gap}, input_keys={self.input_keys})"
