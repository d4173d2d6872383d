"""The K-sample variance kernel shared by the module and the transform forms (paper Sec. 3.3).

Private: :class:`t3vf_rl.modules.ActionVariance` (end of a policy) and
:class:`t3vf_rl.transforms.ActionVarianceTransform` (on the env) both call it,
so the two are equal by construction; it sits outside both packages so the
transforms import nothing from ``modules``.
"""

from __future__ import annotations

import torch
from tensordict.utils import NestedKey


def check_options(select: str, reduction: str, execute_index: int) -> None:
    if select not in ("mean", "first"):
        raise ValueError(f"select={select!r} is not supported; expected 'mean' or 'first'")
    if reduction not in ("sum", "mean"):
        raise ValueError(f"reduction={reduction!r} is not supported; expected 'sum' or 'mean'")
    if execute_index < 0:
        raise ValueError(f"execute_index={execute_index} must be >= 0")


def executed_and_variance(
    samples: torch.Tensor, *, key: NestedKey, who: str, has_chunk: bool, select: str, reduction: str,
    execute_index: int,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """``(action [*B, A], chunk [*B, C, A] or the action, sigma^2 [*B])`` of samples ``[*B, K, (C,) A]``.

    sigma^2 = (1/K) sum_k ||a_k - a_bar||^2 over all chunk x action elements
    (``reduction="sum"``, the paper) or their mean (``"mean"``, the official code).
    """
    event_dims = 3 if has_chunk else 2  # K, (chunk,) action_dim
    if samples.dim() < event_dims:
        raise ValueError(
            f"{who}: samples at {key!r} have shape {tuple(samples.shape)}; "
            f"expected [*B, K, {'chunk, ' if has_chunk else ''}action_dim]"
        )
    k_dim = samples.dim() - event_dims
    num_k = samples.shape[k_dim]
    if num_k < 2:
        raise ValueError(f"{who}: K={num_k} samples at {key!r}; the variance needs K >= 2")
    mean = samples.mean(k_dim)
    sq = (samples - mean.unsqueeze(k_dim)).pow(2).flatten(k_dim + 1)  # [*B, K, chunk*A]
    per_sample = sq.sum(-1) if reduction == "sum" else sq.mean(-1)
    variance = per_sample.mean(-1)
    chunk = mean if select == "mean" else samples.select(k_dim, 0)
    if not has_chunk:
        return chunk, chunk, variance
    if execute_index >= chunk.shape[-2]:
        raise ValueError(f"execute_index={execute_index} is outside the chunk of length {chunk.shape[-2]}")
    return chunk[..., execute_index, :], chunk, variance
