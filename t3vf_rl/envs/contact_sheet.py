"""Contact sheet: every task x (clean + every dimension at levels 1, 3, 5).

``t3vf-rl contact-sheet --out docs/contact_sheet.png`` draws it (:mod:`t3vf_rl.cli.contact_sheet`).
Each tile is the first observation (what the policy sees, sensor noise
included) of the eval-pool episode ``EpisodeSpec(task, dim, level, seed)``.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence

import numpy as np

from t3vf_rl.envs.perturbations import DIMENSIONS, EpisodeSpec
from t3vf_rl.envs.tabletop import TabletopSim
from t3vf_rl.envs.tasks import TASKS

__all__ = ["contact_sheet_array"]

logger = logging.getLogger(__name__)


def contact_sheet_array(
    levels: Sequence[int] = (1, 3, 5), *, seed: int = 0, image_size: int = 64, pool: str = "eval"
) -> tuple[np.ndarray, list[str], list[str]]:
    """The grid as one ``[rows*S, cols*S, 3]`` uint8 array, with row and column labels.

    Examples:
        >>> grid, rows, cols = contact_sheet_array(levels=(1,), image_size=16)
        >>> grid.shape, len(rows), len(cols)
        ((128, 128, 3), 8, 8)
    """
    sim = TabletopSim(image_size=image_size, pool=pool)
    columns = [("clean", 0)] + [(d, lv) for d in DIMENSIONS for lv in levels]
    rows = []
    for task in TASKS:
        tiles = [sim.reset(EpisodeSpec(task, d, lv, seed))["image"] for d, lv in columns]
        rows.append(np.concatenate(tiles, axis=1))
    sim.close()
    labels = ["clean"] + [f"{d}\nL{lv}" for d, lv in columns[1:]]
    return np.concatenate(rows, axis=0), list(TASKS), labels
