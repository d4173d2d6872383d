"""The K-sample action variance as a TorchRL transform (paper Sec. 3.3, Algorithm 1 line 6)."""

from __future__ import annotations

from typing import Literal

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from torchrl.data import Composite, Unbounded
from torchrl.envs.transforms import Transform

from t3vf_rl import keys as K
from t3vf_rl._variance import check_options, executed_and_variance

__all__ = ["ActionVarianceTransform"]


class ActionVarianceTransform(Transform):
    """K action samples -> executed action and sigma^2, on the env side; equals :class:`~t3vf_rl.modules.ActionVariance`.

    With this transform on the *outer* batched env the policy can end with the
    backbone alone (it writes only the K samples):

    - inverse (before the base env steps): the executed action — the sample
      mean (the paper) or the first sample — is written to ``action_key``
      (and the chunk to ``chunk_key``), so the env executes it;
    - step: sigma^2_t = (1/K) sum_k ||a_k - a_bar||^2 is written to the step-t
      tensordict the later transforms see (put :class:`RollingQuantileGate`
      after this one) and to ``("next", variance_key)`` (the value of the
      transition t -> t+1, like the gate's decision);
    - outside an env, ``transform(td)`` writes all three, exactly as the module.

    Steps without samples (``check_env_specs``, a random policy) pass the given
    action through and write sigma^2 = NaN (the gate then rejects the step).
    The math is the module's (one shared kernel), so both forms give identical values.

    Args:
        samples_key: the K samples ``[*B, K, chunk, action_dim]`` (or ``[*B, K, action_dim]``).
        action_key: executed action ``[*B, action_dim]``.
        chunk_key: executed chunk (``None`` to skip).
        variance_key: sigma^2 ``[*B]``.
        select: ``"mean"`` (paper) or ``"first"``.
        reduction: ``"sum"`` (paper) or ``"mean"`` (official code).
        execute_index: which chunk step is executed now.
        has_chunk: whether the samples carry a chunk dimension.

    Examples:
        >>> from tensordict import TensorDict
        >>> samples = torch.tensor([[[[0.0, 0.0]]], [[[2.0, 0.0]]]]).transpose(0, 1)  # [1, K=2, 1, 2]
        >>> td = ActionVarianceTransform()(TensorDict({("t3vf", "action_samples"): samples}, [1]))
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
        check_options(select, reduction, execute_index)
        chunk_key = chunk_key if has_chunk else None
        # forward direction (env outputs): sigma^2 only; the executed action/chunk are inverse outputs
        super().__init__(in_keys=[samples_key], out_keys=[variance_key], in_keys_inv=[samples_key],
                         out_keys_inv=[action_key] + ([chunk_key] if chunk_key is not None else []))
        self.samples_key = samples_key
        self.action_key = action_key
        self.chunk_key = chunk_key
        self.variance_key = variance_key
        self.select = select
        self.reduction = reduction
        self.execute_index = execute_index
        self.has_chunk = has_chunk

    def _compute(self, samples: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        return executed_and_variance(samples, key=self.samples_key, who=type(self).__name__,
                                     has_chunk=self.has_chunk, select=self.select, reduction=self.reduction,
                                     execute_index=self.execute_index)

    # -- no-env use: the module's behaviour -------------------------------------------------
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        samples = tensordict.get(self.samples_key, None)
        if samples is None:
            raise KeyError(f"{type(self).__name__}: missing samples key {self.samples_key!r}")
        action, chunk, variance = self._compute(samples)
        tensordict.set(self.action_key, action)
        tensordict.set(self.variance_key, variance)
        if self.chunk_key is not None:
            tensordict.set(self.chunk_key, chunk)
        return tensordict

    # -- env use -------------------------------------------------------------------------------
    def _inv_call(self, tensordict: TensorDictBase) -> TensorDictBase:
        samples = tensordict.get(self.samples_key, None)
        if samples is not None:  # else: a random/expert action was given; pass it through
            action, chunk, _ = self._compute(samples)
            tensordict.set(self.action_key, action.to(tensordict.get(self.action_key, action).dtype))
            if self.chunk_key is not None:
                tensordict.set(self.chunk_key, chunk)
        return tensordict

    def _variance(self, tensordict: TensorDictBase, batch: torch.Size) -> torch.Tensor:
        samples = tensordict.get(self.samples_key, None)
        if samples is None:
            return torch.full(batch, float("nan"), device=tensordict.device)
        return self._compute(samples)[2].reshape(batch)

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        variance = self._variance(tensordict, next_tensordict.batch_size)
        if tensordict.get(self.samples_key, None) is not None:
            tensordict.set(self.variance_key, variance)  # read by the gate later in the Compose
        next_tensordict.set(self.variance_key, variance)
        return next_tensordict

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        batch = tensordict_reset.batch_size
        tensordict_reset.set(self.variance_key, torch.full(batch, float("nan"), device=tensordict_reset.device))
        return tensordict_reset

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        observation_spec[self.variance_key] = Unbounded(
            shape=observation_spec.shape, dtype=torch.float32, device=observation_spec.device
        )
        return observation_spec

    def transform_input_spec(self, input_spec: Composite) -> Composite:
        return input_spec  # the action spec is unchanged: the samples are a policy output, not an env input
