"""Episode videos: attained frames beside the model's foresight, before and after adaptation.

Layout of every frame at step t (left to right):

1. the attained observation o_t;
2. the foresight o_hat_t predicted n steps earlier by the *adapted* queries
   (what the method actually used);
3. for adapting methods, the foresight of the same inputs under the
   checkpoint's unadapted queries (what the base model would have predicted).

Low-resolution foresight is upsampled (nearest) to the frame size. Files are
mp4 through imageio-ffmpeg, or GIF when no ffmpeg is available; imageio is
imported only when a video is written (``pip install 't3vf-rl[video]'``).
"""

from __future__ import annotations

import logging
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torch import nn

from t3vf_rl import keys as K

__all__ = ["FrameRecorder", "compose_frames", "write_video"]

logger = logging.getLogger(__name__)


def _to_uint8(image: torch.Tensor) -> torch.Tensor:
    if image.dtype == torch.uint8:
        return image
    return (image.float().clamp(0, 1) * 255).round().to(torch.uint8)


def _foresight(backbone: nn.Module, td: TensorDictBase) -> torch.Tensor:
    """The backbone's predicted o_{t+n} for ``td`` (uint8 ``[B, 3, h, w]``)."""
    with torch.no_grad():
        if hasattr(backbone, "predict_foresight"):
            pred = backbone.predict_foresight(td)
        else:
            pred = backbone(td.clone(False)).get(K.FORESIGHT_KEY)
    return _to_uint8(pred)


class FrameRecorder(TensorDictModuleBase):
    """Policy wrapper that keeps o_t and the foresight of a few (env, episode) pairs.

    Only the recorded rows pay for the extra foresight forward(s); every other
    step is one vectorised mask lookup.

    Args:
        policy: the policy to run.
        backbone: the (adapted) backbone inside ``policy``.
        num_envs: N.
        episodes_per_env: length of the longest env list.
        targets: (env, episode id) pairs to record.
        reference: the unadapted checkpoint (``None``: no "before" column).
        episode_id_key: the env's episode index.
        step_count_key: the env's step counter.
    """

    def __init__(self, policy: TensorDictModuleBase, backbone: nn.Module, num_envs: int,
                 episodes_per_env: int, targets: Iterable[tuple[int, int]], reference: nn.Module | None = None,
                 episode_id_key=K.EPISODE_ID_KEY, step_count_key="step_count"):
        super().__init__()
        self.policy = policy
        self.backbone = backbone
        self.reference = [reference]  # a list: not registered as a submodule (no copy into the policy)
        self.in_keys = list(policy.in_keys)
        self.out_keys = list(policy.out_keys)
        self.episode_id_key = episode_id_key
        self.step_count_key = step_count_key
        want = torch.zeros(num_envs, episodes_per_env + 1, dtype=torch.bool)
        for env, ep in targets:
            want[env, ep] = True
        self.register_buffer("want", want)
        self.num_envs = num_envs
        self.frames: dict[tuple[int, int], dict[int, tuple[torch.Tensor, ...]]] = {}

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        tensordict = self.policy(tensordict)
        ids = tensordict.get(self.episode_id_key).reshape(self.num_envs).long()
        rows = self.want[torch.arange(self.num_envs), ids.clamp(min=0)] & (ids >= 0)
        if not rows.any():
            return tensordict
        idx = rows.nonzero().squeeze(-1)
        sub = tensordict[idx]
        image = sub.get(K.IMAGE_KEY)
        adapted = sub.get(K.FORESIGHT_KEY, None)
        adapted = _to_uint8(adapted) if adapted is not None else _foresight(self.backbone, sub)
        before = None
        reference = self.reference[0]
        if reference is not None:
            ref_in = sub.clone()
            ref_in.set(K.SLOT_KEY, torch.zeros_like(ref_in.get(K.SLOT_KEY)))
            before = _foresight(reference, ref_in)
        steps = sub.get(self.step_count_key).reshape(-1).tolist()
        for j, i in enumerate(idx.tolist()):  # only recorded rows; keyed by step: a re-run step overwrites
            self.frames.setdefault((i, int(ids[i])), {})[int(steps[j])] = (
                image[j].clone(), adapted[j].clone(), None if before is None else before[j].clone()
            )
        return tensordict

    def pop(self, env: int, episode_id: int) -> dict[str, Any] | None:
        """The frames of a finished episode (``None`` if it was not recorded)."""
        by_step = self.frames.pop((env, episode_id), None)
        if not by_step:
            return None
        steps = [by_step[t] for t in sorted(by_step)]
        out = {
            "attained": torch.stack([s[0] for s in steps]),
            "foresight": torch.stack([s[1] for s in steps]),
        }
        if steps[0][2] is not None:
            out["foresight_before"] = torch.stack([s[2] for s in steps])
        return out


def _resize(frames: torch.Tensor, size: int) -> torch.Tensor:
    if frames.shape[-1] == size and frames.shape[-2] == size:
        return frames
    return nn.functional.interpolate(frames.float(), size=(size, size), mode="nearest").to(torch.uint8)


def compose_frames(frames: dict[str, torch.Tensor], gap: int, *, scale: int = 2, sep: int = 8) -> torch.Tensor:
    """Side-by-side video frames ``[T, H, W, 3]`` uint8 (see the module docstring for the layout).

    The foresight made at step t predicts o_{t+gap}, so it is shown ``gap``
    steps later, beside the frame it predicted (black before that).

    Examples:
        >>> f = {"attained": torch.zeros(6, 3, 8, 8, dtype=torch.uint8),
        ...      "foresight": torch.zeros(6, 3, 4, 4, dtype=torch.uint8)}
        >>> compose_frames(f, gap=2, scale=1, sep=2).shape
        torch.Size([6, 8, 18, 3])
    """
    attained = frames["attained"]
    t, _, h, _ = attained.shape
    size = h * scale
    cols = [_resize(attained, size)]
    for name in ("foresight", "foresight_before"):
        if name not in frames:
            continue
        pred = _resize(frames[name], size)
        shifted = torch.zeros_like(pred)
        if t > gap:
            shifted[gap:] = pred[: t - gap]
        cols.append(shifted)
    bar = torch.full((t, 3, size, sep), 255, dtype=torch.uint8)
    parts = []
    for i, c in enumerate(cols):
        if i:
            parts.append(bar)
        parts.append(c)
    return torch.cat(parts, dim=-1).permute(0, 2, 3, 1).contiguous()


def write_video(path: str | Path, frames: dict[str, torch.Tensor], *, gap: int, fps: int = 10) -> Path | None:
    """Write an episode's video as mp4 (imageio-ffmpeg) or, failing that, GIF; returns the path written.

    Returns ``None`` (with a warning naming the extra to install) when imageio is missing.
    """
    try:
        import imageio.v2 as imageio
    except ImportError:
        logger.warning("videos need imageio: pip install 't3vf-rl[video]'")
        return None
    array = compose_frames(frames, gap).numpy()
    path = Path(path).with_suffix(".mp4")
    try:
        import imageio_ffmpeg  # noqa: F401

        imageio.mimwrite(path, list(array), fps=fps, codec="libx264", quality=7, macro_block_size=8)
        return path
    except Exception as err:  # no ffmpeg binary, codec missing, ...: fall back to GIF
        logger.info("mp4 export failed (%s); writing a GIF", err)
        path = path.with_suffix(".gif")
        imageio.mimwrite(path, list(array), duration=1000 / fps, loop=0)
        return path
