"""The videos' command-vs-motion panel (where a dynamics shift shows) and the dynamics contact strip."""

import numpy as np
import torch

from t3vf_rl.eval.motion_panel import motion_panels, motion_stats
from t3vf_rl.eval.video import compose_frames, panel_labels

SCALE = 0.025


def _rotated_episode(gain: float, deg: float, steps: int = 6):
    """States of a hand that answers the command +x with gain x R(deg)."""
    t = np.radians(deg)
    step = gain * SCALE * np.array([np.cos(t), np.sin(t)])
    state = torch.zeros(steps, 4, dtype=torch.float64)
    state[:, :2] = torch.from_numpy(np.arange(steps)[:, None] * step[None])
    action = torch.zeros(steps, 4, dtype=torch.float64)
    action[:, 0] = 1.0
    return state, action


def test_motion_stats_read_gain_and_angle():
    for gain, deg in ((1.0, 0.0), (1.5, 0.0), (0.7, -40.0), (1.0, 30.0)):
        s, a = _rotated_episode(gain, deg)
        ratio, angle = motion_stats(s.numpy(), a.numpy(), SCALE, 5)
        assert abs(ratio - gain) < 1e-9 and abs(angle - deg) < 1e-6  # exact arithmetic on exact motion
    still = np.zeros((3, 4))
    assert motion_stats(still, still, SCALE, 2) is None  # no command: no estimate


def _red_and_blue(panel: torch.Tensor) -> tuple[np.ndarray, np.ndarray]:
    img = panel.permute(1, 2, 0).numpy().astype(int)
    red = (img[..., 0] > 200) & (img[..., 1] < 120) & (img[..., 2] < 120)
    blue = (img[..., 2] > 200) & (img[..., 0] < 120)
    return np.argwhere(red), np.argwhere(blue)


def test_panel_draws_the_command_right_and_a_rotated_motion_up():
    s, a = _rotated_episode(1.0, 90.0)  # told +x, moves +y
    panels = motion_panels(s, a, action_scale=SCALE, size=96)
    assert panels.shape == (6, 3, 96, 96) and panels.dtype == torch.uint8
    red, blue = _red_and_blue(panels[3])
    # the arrows start at the previous position, below-centre (the panel follows the hand)
    assert blue[:, 1].max() > red[:, 1].max() + 10  # the command points right (+x: columns grow)
    assert red[:, 0].min() < blue[:, 0].min() - 10  # the motion points up (+y: rows shrink)
    s0, a0 = _rotated_episode(1.0, 0.0)
    red0, blue0 = _red_and_blue(motion_panels(s0, a0, action_scale=SCALE, size=96)[3])
    # clean: the red arrow is drawn last over the blue one, so almost no blue remains
    assert len(blue0) < len(blue) / 3


def test_compose_adds_the_panel_only_with_a_scale_and_state():
    s, a = _rotated_episode(1.2, 20.0)
    frames = {"attained": torch.zeros(6, 3, 16, 16, dtype=torch.uint8),
              "foresight": torch.zeros(6, 3, 4, 4, dtype=torch.uint8), "state": s, "action": a}
    plain = compose_frames(frames, gap=2, scale=2, sep=2, labels=False)
    with_motion = compose_frames(frames, gap=2, scale=2, sep=2, labels=False, motion_scale=SCALE)
    assert plain.shape == (6, 32, 66, 3)
    assert with_motion.shape == (6, 32, 66 + 2 + 32, 3)
    assert panel_labels({**frames, "motion": None})[-1] == ("command vs motion", "top view")
    no_state = {k: v for k, v in frames.items() if k not in ("state", "action")}
    assert compose_frames(no_state, gap=2, scale=2, sep=2, labels=False, motion_scale=SCALE).shape == plain.shape


def test_dynamics_strip_shows_shifted_trails():
    from t3vf_rl.envs.dynamics_sheet import dynamics_strip_array

    grid, rows, cols = dynamics_strip_array(tasks=("lift_red",), levels=(5,), image_size=48, scale=2)
    n = len(cols)  # clean + one per dynamics dimension
    assert n == 5 and grid.shape == (96, 96 * n, 3) and cols[0] == "clean" and rows == ["lift_red"]
    tiles = [grid[:, 96 * i: 96 * (i + 1)] for i in range(n)]

    def red(tile):  # the trail's exact colour (the red block is shaded, never exactly this)
        return int((tile == np.array([255, 40, 40], np.uint8)).all(-1).sum())

    assert red(tiles[0]) == 0  # the clean tile has only the white trail
    assert all(red(t) > 20 for t in tiles[1:])  # every shift draws its red trail
