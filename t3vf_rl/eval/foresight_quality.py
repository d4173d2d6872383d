"""Foresight quality on the pixels that change: the foresight against copying o_t and the blurred o_t.

Most of a frame does not change in n steps, so a whole-image error rewards a
model that repaints the present. This module measures the foresight o_hat_{t+n}
on the *changing* pixels only (``mean_c |o_{t+n} - o_t| > threshold``: the
gripper and the objects it moves) against two baselines on the same pixels:

* **copy**: o_hat = o_t (nothing moves);
* **blur**: o_hat = the low-resolution o_t the image head starts from
  (:func:`~t3vf_rl.modules.heads.low_res_context`, average-pooled to the
  head's ``context_size`` and upsampled bilinearly, exactly as
  :class:`~t3vf_rl.modules.heads.ForesightImageHead` adds its residual to it).

Errors are pooled per group (sum of squared errors over all changing pixels and
channels / their count), so a pair with more motion weighs more. A foresight
of lower resolution than the frame (e.g. the test mocks' 4x4) is upsampled
bilinearly before comparing. Library use: :func:`quality_sums` on batches,
:func:`summarize_quality` per dimension, :func:`quality_table` for a model
card; ``t3vf-rl foresight-quality`` (:mod:`t3vf_rl.cli.foresight_quality`) runs
base episodes and writes the table into a model card between markers.

Examples:
    >>> cur = torch.zeros(1, 3, 8, 8); tgt = cur.clone(); tgt[..., :2, :2] = 1.0
    >>> pred = tgt * 0.5
    >>> q = summarize_quality(quality_sums(pred, cur, tgt, context_size=2))
    >>> q["pixels"], q["mse_changing"]["foresight"], q["mse_changing"]["copy"]
    (4, 0.25, 1.0)
"""

from __future__ import annotations

import logging
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import torch
import torch.nn.functional as F
from tensordict import TensorDictBase
from torch import nn

from t3vf_rl import keys as K
from t3vf_rl.modules.heads import low_res_context

__all__ = ["blurred_context", "quality_sums", "summarize_quality", "predict_foresight", "trajectory_quality",
           "quality_table", "write_model_card_section", "from_diagnose", "DEFAULT_THRESHOLD"]

logger = logging.getLogger(__name__)

#: A pixel changes when its channel-mean absolute change exceeds this (images in [0, 1]; ~13/255).
DEFAULT_THRESHOLD = 0.05
#: Context resolution assumed for backbones without ``foresight_context_size``.
DEFAULT_CONTEXT = 8
BASELINES = ("foresight", "copy", "blur")
MARK_BEGIN = "<!-- foresight-quality:begin -->"
MARK_END = "<!-- foresight-quality:end -->"


def _float(image: torch.Tensor) -> torch.Tensor:
    return image.float() / 255.0 if image.dtype == torch.uint8 else image.float()


def blurred_context(current: torch.Tensor, context_size: int) -> torch.Tensor:
    """The image head's starting point: o_t average-pooled to ``context_size``, upsampled bilinearly."""
    cur = _float(current)
    ctx = low_res_context(cur, context_size)
    return F.interpolate(ctx, size=cur.shape[-2:], mode="bilinear", align_corners=False)


def quality_sums(pred: torch.Tensor, current: torch.Tensor, target: torch.Tensor, *, context_size: int,
                 threshold: float = DEFAULT_THRESHOLD) -> dict[str, float]:
    """Summed squared errors of the foresight and both baselines, on changing pixels and on the whole image.

    Args:
        pred: foresight ``[P, 3, h, w]`` (float in [0, 1] or uint8; upsampled to the frame size if smaller).
        current: o_t ``[P, 3, H, W]``.
        target: attained o_{t+n} ``[P, 3, H, W]``.
        context_size: the image head's context resolution (the blur baseline).
        threshold: channel-mean absolute change above which a pixel counts as changing.

    Returns:
        sums to add up over batches: ``sse_changing_<name>``, ``sse_full_<name>`` for
        foresight/copy/blur, ``pixels`` (changing pixels), ``total_pixels``, ``pairs``.
    """
    cur, tgt = _float(current), _float(target)
    p = _float(pred)
    if p.shape[-2:] != tgt.shape[-2:]:
        p = F.interpolate(p, size=tgt.shape[-2:], mode="bilinear", align_corners=False)
    p = p.clamp(0, 1)
    mask = ((tgt - cur).abs().mean(1, keepdim=True) > threshold).float()  # [P, 1, H, W]
    out: dict[str, float] = {"pixels": float(mask.sum()), "total_pixels": float(mask.numel()),
                             "pairs": float(tgt.shape[0])}
    for name, guess in (("foresight", p), ("copy", cur), ("blur", blurred_context(cur, context_size))):
        err = (guess - tgt).pow(2)
        out[f"sse_changing_{name}"] = float((err * mask).sum())
        out[f"sse_full_{name}"] = float(err.sum())
    return out


def _add(acc: dict[str, float], sums: Mapping[str, float]) -> dict[str, float]:
    for k, v in sums.items():
        acc[k] = acc.get(k, 0.0) + v
    return acc


def summarize_quality(sums: Mapping[str, float]) -> dict[str, Any]:
    """MSEs (per changing pixel and channel; whole image) and baseline/foresight ratios from pooled sums."""
    pix = sums.get("pixels", 0.0)
    total = sums.get("total_pixels", 0.0)
    out: dict[str, Any] = {"pairs": int(sums.get("pairs", 0)), "pixels": int(pix),
                           "changing_fraction": pix / total if total else None,
                           "mse_changing": {}, "mse_full": {}}
    for name in BASELINES:
        out["mse_changing"][name] = sums[f"sse_changing_{name}"] / (3 * pix) if pix else None
        out["mse_full"][name] = sums[f"sse_full_{name}"] / (3 * total) if total else None
    f = out["mse_changing"]["foresight"]
    out["copy_over_foresight"] = out["mse_changing"]["copy"] / f if f else None
    out["blur_over_foresight"] = out["mse_changing"]["blur"] / f if f else None
    ff = out["mse_full"]["foresight"]
    out["full_copy_over_foresight"] = out["mse_full"]["copy"] / ff if ff else None
    return out


def context_size_of(backbone: nn.Module) -> int:
    """The blur baseline's resolution: the backbone's optional ``foresight_context_size`` (else 8, the reference's)."""
    size = getattr(backbone, "foresight_context_size", None)
    if size is None:
        logger.info("%s has no foresight_context_size; the blurred-o_t baseline uses %d x %d",
                    type(backbone).__name__, DEFAULT_CONTEXT, DEFAULT_CONTEXT)
        return DEFAULT_CONTEXT
    return int(size)


@torch.no_grad()
def predict_foresight(backbone: nn.Module, inputs: TensorDictBase) -> torch.Tensor:
    """The backbone's o_hat_{t+n} for raw inputs with a slot (``predict_foresight`` or the forward's FORESIGHT_KEY)."""
    if hasattr(backbone, "predict_foresight"):
        return _float(backbone.predict_foresight(inputs))
    out = backbone(inputs.clone(False)).get(K.FORESIGHT_KEY, None)
    if out is None:
        raise TypeError(f"{type(backbone).__name__} has neither predict_foresight nor writes {K.FORESIGHT_KEY!r}")
    return _float(out)


@torch.no_grad()
def trajectory_quality(backbone: nn.Module, inputs: TensorDictBase, *, gap: int,
                       threshold: float = DEFAULT_THRESHOLD, batch: int = 256) -> dict[str, float]:
    """:func:`quality_sums` of the checkpoint's foresight over every pair (o_s -> o_{s+gap}) of one episode.

    ``inputs``: the episode's raw inputs ``[T]`` (no slot: slot 0, the checkpoint, is used).
    """
    n = inputs.shape[0] - gap
    acc: dict[str, float] = {}
    if n <= 0:
        return acc
    images = inputs.get(K.IMAGE_KEY)
    g = context_size_of(backbone)
    for i in range(0, n, batch):
        td = inputs[i:min(i + batch, n)].clone(False)
        td.set(K.SLOT_KEY, torch.zeros(td.shape[0], dtype=torch.long))
        pred = predict_foresight(backbone, td)
        j = torch.arange(i, min(i + batch, n))
        _add(acc, quality_sums(pred, images[j], images[j + gap], context_size=g, threshold=threshold))
    return acc


def _fmt(x: float | None, spec: str = ".4f") -> str:
    return "n/a" if x is None else format(x, spec)


def quality_table(per_dimension: Mapping[str, Mapping[str, Any]], overall: Mapping[str, Any] | None = None) -> str:
    """Markdown table: MSE on changing pixels of foresight / copy / blur, the two ratios, whole-image MSEs."""
    header = ("| dimension | pairs | changing px | foresight | copy o_t | blurred o_t | copy ÷ foresight "
              "| blur ÷ foresight | whole image: foresight / copy |")
    lines = [header, "|" + "---|" * 9]
    rows = list(per_dimension.items()) + ([("overall", overall)] if overall else [])
    for name, q in rows:
        if not q or not q.get("pairs"):
            continue
        m, full = q["mse_changing"], q["mse_full"]
        frac = q.get("changing_fraction")
        lines.append(
            f"| {name} | {q['pairs']} | {_fmt(None if frac is None else 100 * frac, '.1f')}% | "
            f"{_fmt(m['foresight'])} | {_fmt(m['copy'])} | {_fmt(m['blur'])} | "
            f"{_fmt(q['copy_over_foresight'], '.2f')}× | {_fmt(q['blur_over_foresight'], '.2f')}× | "
            f"{_fmt(full['foresight'])} / {_fmt(full['copy'])} |"
        )
    return "\n".join(lines)


def write_model_card_section(card: str | Path, table: str, *, title: str, note: str) -> Path:
    """Insert (or replace) the section between the foresight-quality markers of a model card."""
    path = Path(card)
    text = path.read_text() if path.exists() else ""
    block = f"{MARK_BEGIN}\n## {title}\n\n{note}\n\n{table}\n{MARK_END}"
    if MARK_BEGIN in text and MARK_END in text:
        head, rest = text.split(MARK_BEGIN, 1)
        _, tail = rest.split(MARK_END, 1)
        text = head + block + tail
    else:
        text = text.rstrip("\n") + ("\n\n" if text else "") + block + "\n"
    path.write_text(text)
    return path


def from_diagnose(path: Path) -> tuple[dict[str, Any], dict[str, Any], dict[str, Any]]:
    """``(per_dimension, overall, data)``: the foresight-quality numbers a ``diagnose.json`` holds, and the file."""
    import json

    data = json.loads(path.read_text())
    per_dim = {d: v.get("foresight_quality") for d, v in data["per_dimension"].items()}
    return per_dim, data["overall"].get("foresight_quality"), data
