"""The adaptive update filter: a rolling-quantile gate on the action variance (paper Sec. 3.3)."""

from __future__ import annotations

import logging
from typing import Literal

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from torchrl.data import Categorical, Composite
from torchrl.envs.transforms import Transform

from t3vf_rl import keys as K
from t3vf_rl.transforms._utils import (
    check_positive_int,
    check_unit_interval,
    flat_per_env,
    reset_mask,
)

__all__ = ["RollingQuantileGate", "GATE_MODES"]

logger = logging.getLogger(__name__)

GateMode = Literal["rolling", "history", "fixed", "off"]
GATE_MODES: tuple[str, ...] = ("rolling", "history", "fixed", "off")
_INTERPOLATIONS = ("linear", "lower", "higher", "midpoint", "nearest")


class RollingQuantileGate(Transform):
    """Accept step t for test-time training iff its action variance is low *relative* to recent steps.

    Reads sigma^2_t (written by :class:`~t3vf_rl.modules.ActionVariance` at time t)
    from the tensordict passed to ``step`` and writes the decision for step t to
    ``("next", *accept_key)``. Put it on the *outer* batched env: policy outputs
    never reach transforms inside ``ParallelEnv`` workers.

    Modes:

    - ``"rolling"`` (default; the paper's Algorithm 1 exactly): per env a window
      V of the last ``window`` variances. While V holds fewer than ``window``
      values, append sigma^2_t and reject; once full, drop the oldest, append
      sigma^2_t and accept iff ``sigma^2_t <= Quantile_rho(V)``.
    - ``"history"`` (the official code): the threshold is the rho-quantile of
      the whole episode's variances so far (sigma^2_t included); every step is
      accepted while fewer than ``warmup`` values were seen before it. The code
      uses ``rho=0.7, warmup=10`` (so ~70-80 % of steps are accepted, against
      ~30 % for the paper's rolling rho=0.3). The history is capped at
      ``history_size`` values (oldest dropped), more than any horizon here.
    - ``"fixed"``: accept iff ``sigma^2_t <= threshold`` (the ablation's fixed filter).
    - ``"off"``: accept every step (unfiltered TTT).

    A missing variance (e.g. :func:`~torchrl.envs.utils.check_env_specs` stepping
    without a policy) rejects the step and leaves the window untouched. The
    windows of the envs flagged by ``"_reset"`` are cleared (V is per episode).

    Args:
        num_envs: number of envs N of the batched env (buffers are ``[N, window]``).
        mode: one of ``"rolling"``, ``"history"``, ``"fixed"``, ``"off"``.
        window: |V| (``rolling``). Defaults to 10.
        rho: the quantile, in (0, 1). Defaults to 0.3 (``rolling``), 0.7 (``history``).
        warmup: ``history`` only: accept-all steps at episode start. Defaults to 10.
        threshold: ``fixed`` only: tau.
        interpolation: quantile interpolation, as :func:`torch.quantile`. Defaults to ``"linear"``.
        history_size: ``history`` only: capacity of the per-episode history.
        variance_key: where sigma^2_t is read.
        accept_key: where the decision is written (in ``next``).

    Examples:
        >>> from tensordict import TensorDict
        >>> gate = RollingQuantileGate(num_envs=1, window=3, rho=0.5)
        >>> decisions = []
        >>> for v in [3.0, 1.0, 2.0, 0.5, 4.0]:
        ...     td = TensorDict({("t3vf", "action_variance"): torch.tensor([v])}, [1])
        ...     decisions.append(gate(td)["t3vf", "accept"].item())
        >>> decisions  # first |V| steps fill the window; then 0.5 <= q(1,2,.5) and 4 > q(2,.5,4)
        [False, False, False, True, False]
    """

    def __init__(
        self,
        num_envs: int = 1,
        *,
        mode: GateMode = "rolling",
        window: int = 10,
        rho: float | None = None,
        warmup: int = 10,
        threshold: float | None = None,
        interpolation: str = "linear",
        history_size: int = 1024,
        variance_key: NestedKey = K.ACTION_VARIANCE_KEY,
        accept_key: NestedKey = K.ACCEPT_KEY,
    ):
        if mode not in GATE_MODES:
            raise ValueError(f"mode={mode!r} is not a gate mode; expected one of {list(GATE_MODES)}")
        check_positive_int("num_envs", num_envs)
        check_positive_int("window", window)
        check_positive_int("history_size", history_size)
        if not isinstance(warmup, int) or warmup < 0:
            raise ValueError(f"warmup={warmup!r} must be an integer >= 0")
        if rho is None:
            rho = 0.7 if mode == "history" else 0.3
        check_unit_interval("rho", rho)
        if interpolation not in _INTERPOLATIONS:
            raise ValueError(
                f"interpolation={interpolation!r} is not supported; expected one of {list(_INTERPOLATIONS)}"
            )
        if mode == "fixed" and (threshold is None or not float(threshold) == float(threshold)):
            raise ValueError(f"threshold={threshold!r}: mode='fixed' needs a finite threshold tau")
        super().__init__(in_keys=[variance_key], out_keys=[accept_key])
        self.num_envs = num_envs
        self.mode = mode
        self.window = window
        self.rho = rho
        self.warmup = warmup
        self.threshold = None if threshold is None else float(threshold)
        self.interpolation = interpolation
        self.variance_key = variance_key
        self.accept_key = accept_key
        capacity = history_size if mode == "history" else window
        # Ring of the last `capacity` variances per env; `count` = values in the ring.
        self.register_buffer("values", torch.zeros(num_envs, capacity))
        self.register_buffer("count", torch.zeros(num_envs, dtype=torch.long))
        self.register_buffer("cursor", torch.zeros(num_envs, dtype=torch.long))
        self._warned_missing = False

    # -- the decision ---------------------------------------------------------------
    def _decide(self, tensordict: TensorDictBase, out: TensorDictBase) -> TensorDictBase:
        variance = tensordict.get(self.variance_key, None)
        batch = out.batch_size
        if variance is None:
            if not self._warned_missing:
                logger.debug("gate: no %s in the step input; rejecting the step", self.variance_key)
                self._warned_missing = True
            out.set(self.accept_key, torch.zeros(batch, dtype=torch.bool, device=self.values.device))
            return out
        var = flat_per_env(variance, self.num_envs, "RollingQuantileGate", self.variance_key)
        var = var.to(self.values.device)  # the dtype is handled by update (it follows the input's precision)
        accept = self.update(var)
        out.set(self.accept_key, accept.reshape(batch))
        return out

    @torch.no_grad()
    def update(self, variance: torch.Tensor) -> torch.Tensor:
        """Push one variance per env ``[N]`` and return the decision ``bool [N]`` (vectorised).

        The window follows the input's precision: float64 variances promote the
        (float32 by default) buffer to float64 once, so values that differ below
        float32 precision are still ranked apart instead of becoming ties.
        """
        if variance.is_floating_point() and variance.dtype != self.values.dtype:
            wider = torch.promote_types(self.values.dtype, variance.dtype)
            if wider != self.values.dtype:
                self.values = self.values.to(wider)  # registered buffer: stays in the state dict
            variance = variance.to(wider)
        if self.mode == "off":
            return torch.ones_like(variance, dtype=torch.bool)
        if self.mode == "fixed":
            return variance <= self.threshold
        rows = torch.arange(self.num_envs, device=variance.device)
        seen_before = self.count.clone()
        capacity = self.values.shape[1]
        self.values[rows, self.cursor] = variance
        self.cursor.copy_((self.cursor + 1) % capacity)
        self.count.copy_(torch.clamp(self.count + 1, max=capacity))
        if self.mode == "rolling":
            # Algorithm 1: the window must have been full *before* this step.
            return (seen_before >= self.window) & (variance <= self._window_quantile())
        # history: quantile over the values seen this episode (unused slots are NaN-masked).
        used = torch.arange(capacity, device=variance.device) < self.count.unsqueeze(1)
        hist = torch.where(used, self.values, torch.full_like(self.values, float("nan")))
        q = torch.nanquantile(hist, self.rho, dim=1, interpolation=self.interpolation)
        return (seen_before < self.warmup) | (variance <= q)

    def _window_quantile(self) -> torch.Tensor:
        """Quantile_rho of each full window; linear interpolation as :func:`torch.quantile`, from one sort."""
        if self.interpolation != "linear":
            return torch.quantile(self.values, self.rho, dim=1, interpolation=self.interpolation)
        ordered = self.values.sort(dim=1).values
        pos = self.rho * (self.window - 1)  # W and rho are fixed: the interpolation points are constants
        lo = int(pos)
        hi = min(lo + 1, self.window - 1)
        return torch.lerp(ordered[:, lo], ordered[:, hi], pos - lo)

    def reset_envs(self, mask: torch.Tensor) -> None:
        """Clear the windows of the envs in ``mask`` (``bool [N]``)."""
        mask = mask.to(self.count.device)
        self.values.masked_fill_(mask.unsqueeze(1), 0.0)
        self.count.masked_fill_(mask, 0)
        self.cursor.masked_fill_(mask, 0)

    # -- TorchRL transform API -------------------------------------------------------
    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        return self._decide(tensordict, next_tensordict)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        # No-env use: decide from the variance in `tensordict`, write the decision there.
        return self._decide(tensordict, tensordict)

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        self.reset_envs(reset_mask(tensordict, self.num_envs))
        tensordict_reset.set(
            self.accept_key,
            torch.zeros(tensordict_reset.batch_size, dtype=torch.bool, device=self.values.device),
        )
        return tensordict_reset

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        observation_spec[self.accept_key] = Categorical(
            2, shape=observation_spec.shape, dtype=torch.bool, device=observation_spec.device
        )
        return observation_spec

    def __repr__(self) -> str:
        return (
            f"{type(self).__name__}(num_envs={self.num_envs}, mode={self.mode!r}, window={self.window}, "
            f"rho={self.rho}, warmup={self.warmup}, threshold={self.threshold})"
        )
