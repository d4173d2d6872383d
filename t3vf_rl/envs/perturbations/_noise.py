"""The noise dimension: per-step image corruptions (:func:`apply_noise`) and their pools."""

from __future__ import annotations

import math

import numpy as np

_NOISE_KINDS: dict[str, tuple[str, ...]] = {
    "train": ("speckle", "box_blur", "motion_blur", "haze"),
    "eval": ("gaussian_noise", "gaussian_blur", "motion_blur", "fog", "zoom_blur"),
}

#: The eval pool's noise kinds (LIBERO's noise dimension draws from these too).
EVAL_NOISE_KINDS: tuple[str, ...] = _NOISE_KINDS["eval"]


def _shift_mean(img: np.ndarray, offsets: list[tuple[int, int]]) -> np.ndarray:
    r = max(max(abs(dy), abs(dx)) for dy, dx in offsets)
    if r == 0:
        return img
    h, w = img.shape[:2]
    pad = np.pad(img, ((r, r), (r, r), (0, 0)), mode="edge")
    out = np.zeros_like(img)
    for dy, dx in offsets:
        out += pad[r + dy : r + dy + h, r + dx : r + dx + w]
    return out / len(offsets)


def _sep_blur(img: np.ndarray, kernel: np.ndarray) -> np.ndarray:
    r = len(kernel) // 2
    h, w = img.shape[:2]
    pad = np.pad(img, ((r, r), (0, 0), (0, 0)), mode="edge")
    tmp = sum(k * pad[i : i + h] for i, k in enumerate(kernel))
    pad = np.pad(tmp, ((0, 0), (r, r), (0, 0)), mode="edge")
    return sum(k * pad[:, i : i + w] for i, k in enumerate(kernel))


def apply_noise(
    image: np.ndarray, kind: str, severity: float, rng: np.random.Generator
) -> np.ndarray:
    """Corrupt an ``[H, W, 3]`` uint8 frame; random parts are redrawn from ``rng`` each call.

    Examples:
        >>> import numpy as np
        >>> img = np.full((8, 8, 3), 128, np.uint8)
        >>> apply_noise(img, "gaussian_noise", 3.0, np.random.default_rng(0)).shape
        (8, 8, 3)
    """
    x = image.astype(np.float32)
    s = float(severity)
    h, w = x.shape[:2]
    if kind == "gaussian_noise":
        x = x + rng.normal(0.0, 6.0 * s, x.shape).astype(np.float32)
    elif kind == "speckle":
        x = x * (1.0 + rng.normal(0.0, 0.05 * s, (h, w, 1)).astype(np.float32))
    elif kind in ("gaussian_blur", "box_blur"):
        sigma = 0.45 * s * float(rng.uniform(0.9, 1.1))
        if kind == "gaussian_blur":
            r = max(1, math.ceil(2.5 * sigma))
            k = np.exp(-0.5 * (np.arange(-r, r + 1) / sigma) ** 2)
        else:
            r = max(1, round(1.2 * sigma))
            k = np.ones(2 * r + 1)
        x = _sep_blur(x, (k / k.sum()).astype(np.float32))
    elif kind == "motion_blur":
        length = 1.0 + 1.2 * s
        lo = 90.0 if rng.random() < 0.5 else 270.0  # eval angles; train uses the other quadrants
        angle = math.radians(rng.uniform(lo, lo + 90.0))
        n = max(2, round(length) + 1)
        offs = sorted(
            {
                (round(t * math.sin(angle)), round(t * math.cos(angle)))
                for t in np.linspace(0.0, length, n)
            }
        )
        x = _shift_mean(x, offs)
    elif kind == "motion_blur_train":
        length = 1.0 + 1.2 * s
        lo = 0.0 if rng.random() < 0.5 else 180.0
        angle = math.radians(rng.uniform(lo, lo + 90.0))
        n = max(2, round(length) + 1)
        offs = sorted(
            {
                (round(t * math.sin(angle)), round(t * math.cos(angle)))
                for t in np.linspace(0.0, length, n)
            }
        )
        x = _shift_mean(x, offs)
    elif kind == "fog":
        depth = np.linspace(1.0, 0.4, h, dtype=np.float32)[:, None, None]  # far rows at the top
        t = np.clip(0.13 * s * depth * float(rng.uniform(0.9, 1.1)), 0.0, 0.9)
        x = x * (1 - t) + t * np.array([200.0, 205.0, 215.0], np.float32)
    elif kind == "haze":
        t = min(0.9, 0.11 * s * float(rng.uniform(0.9, 1.1)))
        x = x * (1 - t) + t * np.array([235.0, 225.0, 205.0], np.float32)
    elif kind == "zoom_blur":
        zmax = 0.04 * s * float(rng.uniform(0.9, 1.1))
        ys, xs = np.arange(h) - (h - 1) / 2, np.arange(w) - (w - 1) / 2
        acc = x.copy()
        zooms = np.linspace(0.0, zmax, 5)[1:]
        for z in zooms:
            yi = np.clip(np.round(ys / (1 + z) + (h - 1) / 2), 0, h - 1).astype(np.intp)
            xi = np.clip(np.round(xs / (1 + z) + (w - 1) / 2), 0, w - 1).astype(np.intp)
            acc += x[yi][:, xi]
        x = acc / (len(zooms) + 1)
    else:
        raise ValueError(f"Unknown noise kind {kind!r}.")
    return np.clip(x + 0.5, 0, 255).astype(np.uint8)

