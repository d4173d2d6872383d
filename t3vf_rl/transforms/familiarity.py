"""The first-frame familiarity test: an episode whose first frame looks unlike any clean one takes no update.

Why (ours; not in the paper or the official code): one image update per episode helps on actuation shifts
(rotation, latency: ``docs/adaptation.md`` section 10) and loses on visual ones (camera). The two families
differ in what a single frame shows: a dynamics shift is invisible until the robot moves, a visual shift is
in the very first frame. So the test looks at the reset frame alone, before any pair: its distance to the
nearest of a set of clean reference frames, against a threshold that is a quantile of the same distance on
other clean frames. An episode above it is *unfamiliar*: the transform rejects all its steps, so its pairs
are never valid and no slot adapts on them.

The descriptor of a frame is its ``resolution x resolution`` average-pooled colours plus its high-frequency
energy (the RMS of the frame minus its 3x3 box blur): pooling removes sensor noise, which lives in the high
frequencies, so that term carries it. It weighs as much as all the pooled entries together.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from torchrl.data import Composite, Unbounded
from torchrl.envs.transforms import Transform

from t3vf_rl import keys as K
from t3vf_rl.transforms._utils import check_positive_int, reset_mask

__all__ = ["FamiliarityGate", "frame_descriptor"]


def _as_float_chw(images: torch.Tensor) -> torch.Tensor:
    """uint8 or float images ``[N, 3, H, W]`` (or ``[N, H, W, 3]``) -> float ``[N, 3, H, W]`` in [0, 1]."""
    if images.ndim != 4 or 3 not in (images.shape[1], images.shape[-1]):
        raise ValueError(f"images have shape {tuple(images.shape)}; expected [N, 3, H, W] or [N, H, W, 3]")
    x = images if images.shape[1] == 3 else images.permute(0, 3, 1, 2)
    return x.float() / 255.0 if x.dtype == torch.uint8 else x.float()


def frame_descriptor(images: torch.Tensor, resolution: int = 8) -> torch.Tensor:
    """The familiarity descriptor ``[N, 3 r^2 + 1]`` of frames ``[N, 3, H, W]`` (uint8, or float in [0, 1]).

    Examples:
        >>> frame_descriptor(torch.zeros(2, 3, 64, 64, dtype=torch.uint8), resolution=4).shape
        torch.Size([2, 49])
    """
    check_positive_int("resolution", resolution)
    x = _as_float_chw(images)
    pooled = F.adaptive_avg_pool2d(x, resolution).flatten(1)
    blur = F.avg_pool2d(F.pad(x, (1, 1, 1, 1), mode="replicate"), 3, stride=1)
    energy = (x - blur).pow(2).mean((1, 2, 3)).sqrt()
    return torch.cat([pooled, energy[:, None] * math.sqrt(pooled.shape[1])], 1)


def _distance(desc: torch.Tensor, reference: torch.Tensor) -> torch.Tensor:
    """RMS (per descriptor entry) distance of each row of ``desc`` to its nearest ``reference`` row."""
    return torch.cdist(desc.double(), reference.double()).min(1).values.float() / math.sqrt(desc.shape[1])


class FamiliarityGate(Transform):
    """Reject every step of an episode whose reset frame is farther from clean frames than ``threshold``.

    Put it after the :class:`~t3vf_rl.transforms.RollingQuantileGate` (it ANDs the gate's decision in
    ``("next", *accept_key)``) and before the :class:`~t3vf_rl.transforms.DelayedPairing`. At each reset it
    scores the reset frame of the envs flagged by ``"_reset"`` (all envs when absent) and keeps the score
    per env in a registered buffer until that env's next reset (the verdict is ``score <= threshold``). The score is written to ``score_key`` at
    reset and at every step (``NaN`` before the first reset), so a rollout records it.

    Args:
        num_envs: number of envs N of the batched env.
        reference: descriptors of clean frames ``[M, D]`` (:func:`frame_descriptor`), ``M`` >= 1.
        threshold: the largest familiar score (RMS distance to the nearest reference descriptor).
        resolution: the descriptor's ``r`` (must match ``reference``'s ``D = 3 r^2 + 1``).
        image_key: the frame read at reset.
        accept_key: the gate decision it ANDs (in ``next``).
        score_key: where the score is written.

    Examples:
        >>> from tensordict import TensorDict
        >>> clean = torch.full((4, 3, 16, 16), 100, dtype=torch.uint8)
        >>> gate = FamiliarityGate.calibrate(2, clean, clean, quantile=0.95, resolution=4)
        >>> frames = torch.stack([clean[0], torch.full((3, 16, 16), 250, dtype=torch.uint8)])
        >>> out = gate._reset(TensorDict({}, [2]), TensorDict({"observation": {"image": frames}}, [2]))
        >>> gate.familiar.tolist()
        [True, False]
        >>> step = gate._step(TensorDict({}, [2]), TensorDict({("t3vf", "accept"): torch.ones(2, dtype=torch.bool)}, [2]))
        >>> step["t3vf", "accept"].tolist()
        [True, False]
    """

    def __init__(
        self,
        num_envs: int,
        reference: torch.Tensor,
        threshold: float,
        *,
        resolution: int = 8,
        image_key: NestedKey = K.IMAGE_KEY,
        accept_key: NestedKey = K.ACCEPT_KEY,
        score_key: NestedKey = K.FAMILIARITY_KEY,
    ):
        check_positive_int("num_envs", num_envs)
        check_positive_int("resolution", resolution)
        width = 3 * resolution**2 + 1
        if reference.ndim != 2 or reference.shape[0] < 1 or reference.shape[1] != width:
            raise ValueError(
                f"reference has shape {tuple(reference.shape)}; expected [M >= 1, {width}] "
                f"(frame_descriptor at resolution={resolution})"
            )
        if not isinstance(threshold, (int, float)) or not math.isfinite(threshold) or threshold < 0:
            raise ValueError(f"threshold={threshold!r} must be a finite distance >= 0")
        super().__init__(in_keys=[image_key], out_keys=[score_key])
        self.num_envs = num_envs
        self.threshold = float(threshold)
        self.resolution = resolution
        self.image_key = image_key
        self.accept_key = accept_key
        self.score_key = score_key
        self.register_buffer("reference", reference.detach().float().clone())
        self.register_buffer("score", torch.full((num_envs,), float("nan")))  # NaN until the env's first reset

    @classmethod
    def calibrate(
        cls, num_envs: int, reference_frames: torch.Tensor, clean_frames: torch.Tensor, *,
        quantile: float = 0.95, resolution: int = 8, **kwargs,
    ) -> FamiliarityGate:
        """The gate whose threshold is the ``quantile`` of the scores of ``clean_frames`` (other clean frames
        than the reference's, e.g. a validation set's: a reference frame scores 0 against itself)."""
        if not isinstance(quantile, (int, float)) or not 0.0 < float(quantile) <= 1.0:
            raise ValueError(f"quantile={quantile!r} must be in (0, 1] (a quantile of the clean frames' scores)")
        reference = frame_descriptor(reference_frames, resolution)
        scores = _distance(frame_descriptor(clean_frames, resolution), reference)
        threshold = float(torch.quantile(scores.double(), float(quantile)))
        return cls(num_envs, reference, threshold, resolution=resolution, **kwargs)

    @property
    def familiar(self) -> torch.Tensor:
        """``bool [N]``: each env's episode passed the test (an env not yet reset counts as familiar)."""
        return ~(self.score > self.threshold)

    @torch.no_grad()
    def scores(self, images: torch.Tensor) -> torch.Tensor:
        """The familiarity score ``[N]`` of frames ``[N, 3, H, W]`` (lower is more familiar)."""
        return _distance(frame_descriptor(images, self.resolution).to(self.reference.device), self.reference)

    # -- TorchRL transform API -------------------------------------------------------
    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        mask = reset_mask(tensordict, self.num_envs).to(self.score.device)
        images = tensordict_reset.get(self.image_key, None)
        if images is None:
            raise KeyError(f"FamiliarityGate: the reset output has no {self.image_key!r} (the frame it scores)")
        if mask.any():
            frames = images.reshape(self.num_envs, *images.shape[-3:])[mask.to(images.device)]
            self.score[mask] = self.scores(frames).to(self.score.device)
        tensordict_reset.set(self.score_key, self.score.clone().reshape(tensordict_reset.batch_size))
        return tensordict_reset

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        accept = next_tensordict.get(self.accept_key, None)
        if accept is not None:
            familiar = self.familiar.to(accept.device).reshape(accept.shape)
            next_tensordict.set(self.accept_key, accept & familiar)
        next_tensordict.set(self.score_key, self.score.clone().reshape(next_tensordict.batch_size))
        return next_tensordict

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        raise NotImplementedError("FamiliarityGate is an env transform: it decides at the env's reset")

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        observation_spec[self.score_key] = Unbounded(
            shape=observation_spec.shape, dtype=torch.float32, device=observation_spec.device
        )
        return observation_spec

    def __repr__(self) -> str:
        return (f"{type(self).__name__}(num_envs={self.num_envs}, references={self.reference.shape[0]}, "
                f"threshold={self.threshold:.4g}, resolution={self.resolution})")
