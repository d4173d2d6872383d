"""Shared helpers of the per-env transforms: argument checks and reset masks."""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey


def check_positive_int(name: str, value: int) -> int:
    """Return ``value`` or raise a ``ValueError`` naming ``name``."""
    if isinstance(value, bool) or not isinstance(value, int) or value < 1:
        raise ValueError(f"{name}={value!r} must be an integer >= 1")
    return value


def check_unit_interval(name: str, value: float) -> float:
    """Return ``value`` or raise unless 0 < value < 1."""
    if not isinstance(value, (int, float)) or not 0.0 < float(value) < 1.0:
        raise ValueError(f"{name}={value!r} must be in the open interval (0, 1)")
    return float(value)


def flat_per_env(value: torch.Tensor, num_envs: int, name: str, key: NestedKey) -> torch.Tensor:
    """Flatten a per-env value ``[*B]`` (or ``[*B, 1]``) to ``[num_envs]``.

    Raises a ``ValueError`` naming the key when the batch does not match the
    transform's ``num_envs`` (the buffers are sized up front).
    """
    flat = value.reshape(-1)
    if flat.numel() != num_envs:
        raise ValueError(
            f"{name}: {key!r} holds {flat.numel()} values (shape {tuple(value.shape)}) but the "
            f"transform was built with num_envs={num_envs}"
        )
    return flat


def reset_mask(tensordict: TensorDictBase, num_envs: int, reset_key: NestedKey = "_reset") -> torch.Tensor:
    """Which envs are being reset, ``bool [num_envs]`` (all of them when ``"_reset"`` is absent)."""
    reset = tensordict.get(reset_key, None)
    if reset is None:
        return torch.ones(num_envs, dtype=torch.bool, device=tensordict.device)
    return flat_per_env(reset, num_envs, "reset", reset_key).bool()
