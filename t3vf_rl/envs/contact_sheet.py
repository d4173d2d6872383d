"""Contact sheet: every task x (clean + every dimension at levels 1, 3, 5).

Run ``python -m t3vf_rl.envs.contact_sheet --out docs/contact_sheet.png``.
Each tile is the first observation (what the policy sees, sensor noise
included) of the eval-pool episode ``EpisodeSpec(task, dim, level, seed)``.
"""

from __future__ import annotations

import argparse
import logging
from collections.abc import Sequence

import numpy as np

from t3vf_rl.envs.perturbations import DIMENSIONS, EpisodeSpec
from t3vf_rl.envs.tabletop import TabletopSim
from t3vf_rl.envs.tasks import TASKS

__all__ = ["contact_sheet_array", "main"]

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


def main(argv: Sequence[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="docs/contact_sheet.png", help="output PNG path")
    parser.add_argument("--seed", type=int, default=0, help="episode seed of every tile")
    parser.add_argument("--image-size", type=int, default=64, help="tile size (the obs size)")
    parser.add_argument("--pool", default="eval", choices=("train", "eval"), help="variation pool")
    args = parser.parse_args(argv)
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError as err:  # pragma: no cover
        raise ImportError(
            "The contact sheet needs matplotlib: pip install 't3vf-rl[plots]'."
        ) from err

    grid, rows, cols = contact_sheet_array(
        seed=args.seed, image_size=args.image_size, pool=args.pool
    )
    s = args.image_size
    fig, ax = plt.subplots(figsize=(len(cols) * 0.85 + 1.8, len(rows) * 0.85 + 0.9), dpi=110)
    ax.imshow(grid, interpolation="nearest")
    ax.set_xticks(np.arange(len(cols)) * s + s / 2, cols, fontsize=6)
    ax.set_yticks(np.arange(len(rows)) * s + s / 2, rows, fontsize=6)
    ax.xaxis.tick_top()
    for i in range(1, len(cols)):
        ax.axvline(i * s - 0.5, color="white", lw=0.3 if (i - 1) % 3 else 1.2)
    ax.set_title(
        f"t3vf_rl tabletop suite: tasks x perturbations (seed {args.seed}, {args.pool} pool)",
        fontsize=8,
        pad=24,
    )
    fig.tight_layout()
    fig.savefig(args.out)
    print(f"wrote {args.out} ({grid.shape[1]}x{grid.shape[0]} px of tiles)")


if __name__ == "__main__":
    main()
