"""Contact strip of the dynamics family: what a shift does to the same commands.

A dynamics shift is invisible in any one frame (the first frame of a shifted
episode is the clean one), so each tile replays one fixed command sequence
(an L-shaped path: right, then towards the camera) from the episode's start
and draws two trails of the hand on the last frame, projected into the main
camera: white, where the commands take the hand in the clean episode; red,
where they take it under the shift. Rows are tasks, columns clean plus every
dynamics dimension at the chosen levels.

``t3vf-rl dynamics-sheet --out docs/dynamics_strip.png`` draws it (:mod:`t3vf_rl.cli.dynamics_sheet`).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from t3vf_rl.envs.dynamics import DYNAMICS_DIMENSIONS
from t3vf_rl.envs.perturbations import EpisodeSpec
from t3vf_rl.envs.tabletop import TabletopSim

__all__ = ["COMMANDS", "project", "replay_trail", "draw_trail", "dynamics_strip_array"]

#: The replayed commands: 4 full steps to the right (+x), then 4 towards the camera (-y), gripper open.
COMMANDS: np.ndarray = np.array([[1.0, 0.0, 0.0, -1.0]] * 4 + [[0.0, -1.0, 0.0, -1.0]] * 4)


def project(sim: TabletopSim, points: np.ndarray) -> np.ndarray:
    """Pixel coordinates ``[N, 2]`` (column, row) of world points ``[N, 3]`` in the main camera's image.

    Examples:
        >>> sim = TabletopSim(image_size=64)
        >>> _ = sim.reset(EpisodeSpec("lift_red"))
        >>> uv = project(sim, sim.state()[None, :3])
        >>> bool(((0 <= uv) & (uv < 64)).all())
        True
    """
    cam = sim.handles.camera
    pos, mat = sim.data.cam_xpos[cam], sim.data.cam_xmat[cam].reshape(3, 3)
    rel = (np.asarray(points, dtype=np.float64) - pos) @ mat  # camera frame: x right, y up, looks along -z
    size = sim.image_size
    f = 0.5 * size / math.tan(math.radians(sim.model.cam_fovy[cam]) / 2)
    depth = np.maximum(-rel[:, 2], 1e-6)
    return np.stack([size / 2 + f * rel[:, 0] / depth, size / 2 - f * rel[:, 1] / depth], axis=1)


def replay_trail(sim: TabletopSim, spec: EpisodeSpec, commands: np.ndarray = COMMANDS) -> np.ndarray:
    """Hand positions ``[len(commands) + 1, 3]`` when ``commands`` are sent from ``spec``'s start."""
    sim.reset(spec)
    trail = [sim.state()[:3].astype(np.float64)]
    for a in commands:
        sim.step(a)
        trail.append(sim.state()[:3].astype(np.float64))
    return np.stack(trail)


def draw_trail(tile: np.ndarray, uv: np.ndarray, colour: tuple[int, int, int], scale: int = 1) -> np.ndarray:
    """``tile`` (``[H, W, 3]`` uint8, the frame upsampled ``scale`` times) with the polyline ``uv`` and its end dot.

    ``uv`` is in the pixels of the frame before upsampling (:func:`project`).
    """
    from PIL import Image, ImageDraw

    img = Image.fromarray(tile)
    draw = ImageDraw.Draw(img)
    pts = [tuple(float(c) * scale for c in p) for p in uv]
    draw.line(pts, fill=colour, width=max(1, scale))
    x, y = pts[-1]
    r = max(1.5, scale * 0.9)
    draw.ellipse([x - r, y - r, x + r, y + r], fill=colour)
    return np.asarray(img)


def dynamics_strip_array(
    tasks: Sequence[str] = ("lift_red", "push_green_to_zone"),
    levels: Sequence[int] = (1, 3, 5),
    *,
    seed: int = 20000,
    image_size: int = 96,
    scale: int = 2,
    pool: str = "eval",
) -> tuple[np.ndarray, list[str], list[str]]:
    """The strip as one uint8 array, with row labels (tasks) and column labels.

    Examples:
        >>> grid, rows, cols = dynamics_strip_array(tasks=("lift_red",), levels=(5,), image_size=32, scale=1)
        >>> grid.shape, cols
        ((32, 160, 3), ['clean', 'bias\\nL5', 'rotation\\nL5', 'latency\\nL5', 'gain\\nL5'])
    """
    sim = TabletopSim(image_size=image_size, pool=pool)
    columns = [("clean", 0)] + [(d, lv) for d in DYNAMICS_DIMENSIONS for lv in levels]
    rows = []
    for task in tasks:
        clean_trail = replay_trail(sim, EpisodeSpec(task, "clean", 0, seed))
        tiles = []
        for dim, lv in columns:
            spec = EpisodeSpec(task, dim, lv, seed)
            trail = replay_trail(sim, spec) if dim != "clean" else clean_trail
            tile = np.repeat(np.repeat(sim.image, scale, 0), scale, 1)
            tile = draw_trail(tile, project(sim, clean_trail), (255, 255, 255), scale)
            if dim != "clean":
                tile = draw_trail(tile, project(sim, trail), (255, 40, 40), scale)
            tiles.append(tile)
        rows.append(np.concatenate(tiles, axis=1))
    sim.close()
    labels = ["clean"] + [f"{d}\nL{lv}" for d, lv in columns[1:]]
    return np.concatenate(rows, axis=0), list(tasks), labels
