"""Episode videos: attained frames beside the model's foresight, before and after adaptation.

Layout of every frame at step t (left to right), each panel labelled above:

1. "observation o_t": the attained observation o_t;
2. "foresight of o_t / adapted q (t-n)": the foresight o_hat_t predicted n steps
   earlier by the *adapted* queries (what the method actually used); for the
   base method, "foresight of o_t / checkpoint q (t-n)";
3. for adapting methods, "foresight of o_t / checkpoint q (t-n)": the foresight
   of the same inputs under the checkpoint's unadapted queries (what the base
   model would have predicted);
4. when the suite declares ``action_scale`` (metres per unit action; the
   tabletop does), "command vs motion / top view": the last command beside the
   hand's attained displacement (:mod:`~t3vf_rl.eval.motion_panel`), which is
   where a dynamics shift shows.

Low-resolution foresight is upsampled (nearest) to the frame size. Labels are
drawn with Pillow (a dependency of imageio; without it the panels stay
unlabelled, with a warning). Files are
mp4 through imageio-ffmpeg, or GIF when no ffmpeg is available; imageio is
imported only when a video is written (``pip install 't3vf-rl[video]'``).
"""

from __future__ import annotations

import logging
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torch import nn

from t3vf_rl import keys as K

__all__ = ["FrameRecorder", "compose_frames", "panel_labels", "write_video"]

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
        state, action = sub.get(K.STATE_KEY, None), sub.get(K.ACTION_KEY, None)
        for j, i in enumerate(idx.tolist()):  # only recorded rows; keyed by step: a re-run step overwrites
            self.frames.setdefault((i, int(ids[i])), {})[int(steps[j])] = (
                image[j].clone(), adapted[j].clone(), None if before is None else before[j].clone(),
                None if state is None else state[j].detach().reshape(-1).clone(),
                None if action is None else action[j].detach().reshape(-1).clone(),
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
        if steps[0][3] is not None and steps[0][4] is not None:  # for the command-vs-motion panel
            out["state"] = torch.stack([s[3] for s in steps])
            out["action"] = torch.stack([s[4] for s in steps])
        return out


def _resize(frames: torch.Tensor, size: int) -> torch.Tensor:
    if frames.shape[-1] == size and frames.shape[-2] == size:
        return frames
    return nn.functional.interpolate(frames.float(), size=(size, size), mode="nearest").to(torch.uint8)


def panel_labels(frames: dict[str, torch.Tensor]) -> list[tuple[str, str]]:
    """Two-line labels of the panels :func:`compose_frames` draws for ``frames`` (see the module docstring).

    Examples:
        >>> panel_labels({"attained": None, "foresight": None, "foresight_before": None})[1]
        ('foresight of o_t', 'adapted q (t-n)')
        >>> panel_labels({"attained": None, "foresight": None})[1]
        ('foresight of o_t', 'checkpoint q (t-n)')
    """
    adapted = "foresight_before" in frames
    labels = [("observation o_t", "(attained)")]
    if "foresight" in frames:
        labels.append(("foresight of o_t", "adapted q (t-n)" if adapted else "checkpoint q (t-n)"))
    if adapted:
        labels.append(("foresight of o_t", "checkpoint q (t-n)"))
    if "motion" in frames:
        labels.append(("command vs motion", "top view"))
    return labels


_warned_no_pil = False


def _label_strip(lines: tuple[str, ...], width: int, height: int) -> torch.Tensor:
    """A white-on-black ``[3, height, width]`` uint8 strip with ``lines`` centred (Pillow's default font)."""
    global _warned_no_pil
    strip = torch.zeros(3, height, width, dtype=torch.uint8)
    try:
        from PIL import Image, ImageDraw, ImageFont
    except ImportError:
        if not _warned_no_pil:
            logger.warning("video labels need Pillow (pip install 't3vf-rl[video]'); panels left unlabelled")
            _warned_no_pil = True
        return strip
    image = Image.new("RGB", (width, height))
    draw = ImageDraw.Draw(image)
    size = max(6, min(11, height // max(len(lines), 1) - 1))
    font = ImageFont.load_default(size=size)
    while size > 6 and max(draw.textlength(t, font=font) for t in lines) > width - 2:
        size -= 1  # shrink until the longest line fits the panel
        font = ImageFont.load_default(size=size)
    line_h = height / max(len(lines), 1)
    for i, text in enumerate(lines):
        w = draw.textlength(text, font=font)
        draw.text(((width - w) / 2, i * line_h + (line_h - size) / 2 - 1), text, fill=(255, 255, 255), font=font)
    return torch.from_numpy(np.asarray(image).copy()).permute(2, 0, 1).contiguous()


def compose_frames(frames: dict[str, torch.Tensor], gap: int, *, scale: int = 2, sep: int = 8,
                   labels: bool = True, label_height: int = 26, motion_scale: float | None = None) -> torch.Tensor:
    """Side-by-side video frames ``[T, H, W, 3]`` uint8 (see the module docstring for the layout).

    The foresight made at step t predicts o_{t+gap}, so it is shown ``gap``
    steps later, beside the frame it predicted (black before that). With
    ``labels`` a ``label_height`` strip above the panels names each of them
    (:func:`panel_labels`). With ``motion_scale`` (metres per unit action) and
    recorded ``state`` / ``action``, the command-vs-motion panel is added.

    Examples:
        >>> f = {"attained": torch.zeros(6, 3, 8, 8, dtype=torch.uint8),
        ...      "foresight": torch.zeros(6, 3, 4, 4, dtype=torch.uint8)}
        >>> compose_frames(f, gap=2, scale=1, sep=2, labels=False).shape
        torch.Size([6, 8, 18, 3])
        >>> compose_frames(f, gap=2, scale=4, sep=2).shape  # a 26-pixel label strip on top
        torch.Size([6, 58, 66, 3])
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
    named = dict(frames)
    if motion_scale is not None and "state" in frames and "action" in frames:
        from t3vf_rl.eval.motion_panel import motion_panels

        named["motion"] = motion_panels(frames["state"], frames["action"], action_scale=motion_scale, size=size)
        cols.append(named["motion"])
    if labels:
        names = panel_labels(named)
        cols = [torch.cat([_label_strip(lines, size, label_height).expand(t, -1, -1, -1), c], dim=2)
                for lines, c in zip(names, cols, strict=True)]
    bar = torch.full((t, 3, cols[0].shape[2], sep), 255, dtype=torch.uint8)
    parts = []
    for i, c in enumerate(cols):
        if i:
            parts.append(bar)
        parts.append(c)
    return torch.cat(parts, dim=-1).permute(0, 2, 3, 1).contiguous()


def write_video(path: str | Path, frames: dict[str, torch.Tensor], *, gap: int, fps: int = 10,
                motion_scale: float | None = None) -> Path | None:
    """Write an episode's video as mp4 (imageio-ffmpeg) or, failing that, GIF; returns the path written.

    ``motion_scale``: metres per unit action, to add the command-vs-motion panel (:func:`compose_frames`).

    Returns ``None`` (with a warning naming the extra to install) when imageio is missing.
    """
    try:
        import imageio.v2 as imageio
    except ImportError:
        logger.warning("videos need imageio: pip install 't3vf-rl[video]'")
        return None
    array = compose_frames(frames, gap, motion_scale=motion_scale).numpy()
    # pad to the codec's 8-pixel macro blocks ourselves (white, below/right): no resize, no ffmpeg warning
    pad_h, pad_w = -array.shape[1] % 8, -array.shape[2] % 8
    if pad_h or pad_w:
        import numpy as np

        array = np.pad(array, ((0, 0), (0, pad_h), (0, pad_w), (0, 0)), constant_values=255)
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
