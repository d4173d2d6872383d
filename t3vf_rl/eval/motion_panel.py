"""Video panel "command vs motion": what the policy commanded beside where the hand went.

A dynamics shift (:mod:`~t3vf_rl.envs.dynamics`) is invisible in any one frame;
it shows only in how the hand answers the commands. This panel draws, in a
top view that follows the hand, the hand's recent xy trail (grey), the last
command as a displacement (blue: ``a_{t-1}[:2] * action_scale`` metres) and
the displacement the hand attained over that step (red: ``s_t - s_{t-1}``),
both from the hand's position at ``t - 1`` and magnified alike. In a clean
episode the arrows nearly coincide (the hand lags its target a little); a
rotation turns the red arrow, a bias adds a constant offset that remains
when the command is zero, a latency makes it follow the blue one steps late. The text below gives
the running ratio |motion| / |command| and the mean angle between them over
the last steps with a clear command (|a_xy| >= 0.3).

It needs the hand position in ``state[:2]`` (metres) and the metres per unit
action (a suite's ``action_scale``; the tabletop's 0.025); videos of suites
without them have no such panel.
"""

from __future__ import annotations

import math

import numpy as np
import torch

__all__ = ["motion_panels", "motion_stats"]

_BG, _TRAIL = (30, 30, 34), (150, 150, 150)
_CMD, _MOVE = (70, 140, 255), (255, 70, 60)


def motion_stats(state: np.ndarray, action: np.ndarray, action_scale: float, t: int,
                 window: int = 8) -> tuple[float, float] | None:
    """``(|motion| / |command|, mean signed angle in degrees)`` over the last ``window`` steps before ``t``.

    Only steps whose xy command has norm >= 0.3 count; ``None`` when there is none.

    Examples:
        >>> s = np.array([[0.0, 0.0], [0.0, 0.05], [0.0, 0.1]])  # the hand moves +y ...
        >>> a = np.array([[1.0, 0.0], [1.0, 0.0], [1.0, 0.0]])  # ... when told +x
        >>> ratio, angle = motion_stats(s, a, 0.025, 2)
        >>> round(ratio, 2), round(angle)
        (2.0, 90)
    """
    cmd_len, move_len, angles = 0.0, 0.0, []
    for k in range(max(1, t - window + 1), t + 1):
        c = np.clip(action[k - 1, :2], -1.0, 1.0) * action_scale
        m = state[k, :2] - state[k - 1, :2]
        if np.linalg.norm(c) < 0.3 * action_scale:
            continue
        cmd_len += float(np.linalg.norm(c))
        move_len += float(np.linalg.norm(m))
        angles.append(math.atan2(c[0] * m[1] - c[1] * m[0], c @ m))
    if not angles:
        return None
    return move_len / cmd_len, math.degrees(float(np.mean(angles)))


def motion_panels(state: torch.Tensor, action: torch.Tensor, *, action_scale: float, size: int,
                  trail: int = 12, half_width: float = 0.1, magnify: float = 3.0) -> torch.Tensor:
    """One ``[3, size, size]`` uint8 panel per step: ``[T, 3, size, size]`` (see the module docstring).

    Args:
        state: ``[T, S]`` recorded states (``S >= 2``, hand xy first, metres).
        action: ``[T, A]`` the actions executed at those steps (``A >= 2``).
        action_scale: metres of hand travel per unit action.
        size: panel side in pixels.
        trail: past positions drawn.
        half_width: metres from the panel centre (the hand) to its edge.
        magnify: arrow length factor (one full command is 0.025 m on the tabletop).

    Examples:
        >>> s = torch.zeros(5, 4); s[:, 0] = torch.arange(5) * 0.02
        >>> a = torch.zeros(5, 4); a[:, 0] = 0.8
        >>> motion_panels(s, a, action_scale=0.025, size=64).shape
        torch.Size([5, 3, 64, 64])
    """
    from PIL import Image, ImageDraw, ImageFont

    st = state.detach().cpu().double().numpy()
    ac = action.detach().cpu().double().numpy()
    px = size / (2 * half_width)  # pixels per metre
    font = ImageFont.load_default(size=max(6, size // 12))
    out = []
    for t in range(st.shape[0]):
        img = Image.new("RGB", (size, size), _BG)
        draw = ImageDraw.Draw(img)
        centre = st[t, :2]

        def to_px(xy: np.ndarray, centre: np.ndarray = centre) -> tuple[float, float]:
            d = (xy - centre) * px  # +x right, +y up (the camera's view of the table)
            return (size / 2 + float(d[0]), size / 2 - float(d[1]))

        pts = [to_px(st[k, :2]) for k in range(max(0, t - trail), t + 1)]
        if len(pts) > 1:
            draw.line(pts, fill=_TRAIL, width=1)
        if t >= 1:
            start = st[t - 1, :2]
            cmd = np.clip(ac[t - 1, :2], -1.0, 1.0) * action_scale
            move = st[t, :2] - start
            for vec, colour in ((cmd, _CMD), (move, _MOVE)):
                _arrow(draw, to_px(start), to_px(start + magnify * vec), colour, max(1, size // 64))
        stats = motion_stats(st, ac, action_scale, t)
        if stats is not None:
            draw.text((2, size - size // 10 - 2), f"x{stats[0]:.2f} {stats[1]:+.0f} deg", fill=(255, 255, 255),
                      font=font)
        out.append(torch.from_numpy(np.asarray(img).copy()).permute(2, 0, 1))
    return torch.stack(out).contiguous()


def _arrow(draw, a: tuple[float, float], b: tuple[float, float], colour: tuple[int, int, int], width: int) -> None:
    draw.line([a, b], fill=colour, width=width)
    dx, dy = b[0] - a[0], b[1] - a[1]
    n = math.hypot(dx, dy)
    if n < 2:
        return
    ux, uy = dx / n, dy / n
    head = min(5.0, 0.4 * n)
    for s in (1, -1):  # two barbs at +-30 degrees
        cx = ux * math.cos(math.radians(30)) - s * uy * math.sin(math.radians(30))
        cy = uy * math.cos(math.radians(30)) + s * ux * math.sin(math.radians(30))
        draw.line([b, (b[0] - head * cx, b[1] - head * cy)], fill=colour, width=width)
