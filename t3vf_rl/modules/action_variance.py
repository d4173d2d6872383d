"""The K-sample action-variance estimate (paper Sec. 3.3, Algorithm 1 line 6)."""

from __future__ import annotations

from typing import Literal

from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey

from t3vf_rl import keys as K
from t3vf_rl._variance import check_options, executed_and_variance

__all__ = ["ActionVariance"]


class ActionVariance(TensorDictModuleBase):
    """Executed action and sigma^2 from K action samples; the last module of a T3VF policy.

    Reads samples ``[*B, K, chunk, action_dim]`` (or ``[*B, K, action_dim]``) and writes

    - the executed action: the sample mean ``a_bar = (1/K) sum_k a_k`` (the paper)
      or the first sample (``select="first"``, as the official code's no-TTT
      baseline does — a confound when comparing methods, kept for that comparison);
      the full chunk goes to ``chunk_key`` and its step ``execute_index`` to ``action_key``;
    - ``sigma^2 = (1/K) sum_k ||a_k - a_bar||_2^2`` over all chunk x action elements,
      one value per env (the paper's formula; the official code averages the
      per-element variance instead: same ranking, other scale — ``reduction="mean"``).

    Args:
        samples_key: where the K samples are read.
        action_key: executed action ``[*B, action_dim]``.
        chunk_key: executed chunk ``[*B, chunk, action_dim]`` (``None`` to skip).
        variance_key: sigma^2 ``[*B]``.
        select: ``"mean"`` (paper) or ``"first"``.
        reduction: ``"sum"`` (paper: squared L2 norm) or ``"mean"`` (official code).
        execute_index: which chunk step is executed now (0: receding horizon).
        has_chunk: whether the samples carry a chunk dimension.

    :class:`~t3vf_rl.transforms.ActionVarianceTransform` computes the same on the env side.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> samples = torch.tensor([[[[0.0, 0.0]]], [[[2.0, 0.0]]]]).transpose(0, 1)  # [1, K=2, 1, 2]
        >>> td = TensorDict({("t3vf", "action_samples"): samples}, batch_size=[1])
        >>> td = ActionVariance()(td)
        >>> td["action"].tolist(), td["t3vf", "action_variance"].tolist()
        ([[1.0, 0.0]], [1.0])
    """

    def __init__(
        self,
        *,
        samples_key: NestedKey = K.ACTION_SAMPLES_KEY,
        action_key: NestedKey = K.ACTION_KEY,
        chunk_key: NestedKey | None = K.ACTION_CHUNK_KEY,
        variance_key: NestedKey = K.ACTION_VARIANCE_KEY,
        select: Literal["mean", "first"] = "mean",
        reduction: Literal["sum", "mean"] = "sum",
        execute_index: int = 0,
        has_chunk: bool = True,
    ):
        super().__init__()
        check_options(select, reduction, execute_index)
        self.samples_key = samples_key
        self.action_key = action_key
        self.chunk_key = chunk_key if has_chunk else None
        self.variance_key = variance_key
        self.select = select
        self.reduction = reduction
        self.execute_index = execute_index
        self.has_chunk = has_chunk
        self.in_keys = [samples_key]
        self.out_keys = [action_key, variance_key] + ([self.chunk_key] if self.chunk_key else [])

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        samples = tensordict.get(self.samples_key, None)
        if samples is None:
            raise KeyError(f"ActionVariance: missing samples key {self.samples_key!r}")
        action, chunk, variance = executed_and_variance(
            samples, key=self.samples_key, who="ActionVariance", has_chunk=self.has_chunk, select=self.select,
            reduction=self.reduction, execute_index=self.execute_index)
        if self.chunk_key is not None:
            tensordict.set(self.chunk_key, chunk)
        tensordict.set(self.action_key, action)
        tensordict.set(self.variance_key, variance)
        return tensordict
