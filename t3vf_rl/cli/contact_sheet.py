"""``t3vf-rl contact-sheet``: every task x (clean + every dimension at levels 1, 3, 5) as one PNG.

Each tile is the first observation (what the policy sees, sensor noise
included) of the episode ``EpisodeSpec(task, dim, level, seed)``
(:func:`t3vf_rl.envs.contact_sheet.contact_sheet_array`). Needs the ``plots``
extra (matplotlib). Formerly ``python -m t3vf_rl.envs.contact_sheet``.
"""

from __future__ import annotations

import sys
from typing import Any

from t3vf_rl.cli._args import Parser, configure_logging, run_command, scalar_type
from t3vf_rl.validation import ConfigError, check_choice, check_int, check_output_file

PROG = "t3vf-rl contact-sheet"
POOLS = ("train", "eval")


def parser() -> Parser:
    """The command's argument parser."""
    p = Parser(prog=PROG, description="Contact sheet: every task x (clean + every dimension at levels 1, 3, 5).")
    p.add_argument("--out", default="docs/contact_sheet.png", help="output PNG path")
    p.add_argument("--seed", type=scalar_type(int), default=0, help="episode seed of every tile")
    p.add_argument("--image-size", type=scalar_type(int), default=64, help="tile size (the obs size)")
    p.add_argument("--pool", default="eval", help=f"variation pool: {' or '.join(POOLS)}")
    p.add_argument("--verbose", action="store_true", help="show library and third-party log lines")
    return p


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``t3vf-rl contact-sheet``; returns the exit code."""
    argv = list(sys.argv[1:] if argv is None else argv)
    return run_command(PROG, lambda: _main(argv))


def pyplot(what: str = "the contact sheet") -> Any:
    """``matplotlib.pyplot`` on the Agg backend, or a :class:`ConfigError` naming the ``plots`` extra."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        raise ConfigError(f"{what} needs matplotlib: pip install 't3vf-rl[plots]'") from None
    return plt


def _main(argv: list[str]) -> int:
    args = parser().parse_args(argv)
    check_int("--seed", args.seed, min=0)
    check_int("--image-size", args.image_size, min=8)
    check_choice("--pool", args.pool, POOLS)
    check_output_file("--out", args.out)
    configure_logging(args.verbose)
    plt = pyplot()
    import numpy as np

    from t3vf_rl.envs.contact_sheet import contact_sheet_array

    grid, rows, cols = contact_sheet_array(seed=args.seed, image_size=args.image_size, pool=args.pool)
    s = args.image_size
    fig, ax = plt.subplots(figsize=(len(cols) * 0.85 + 1.8, len(rows) * 0.85 + 0.9), dpi=110)
    ax.imshow(grid, interpolation="nearest")
    ax.set_xticks(np.arange(len(cols)) * s + s / 2, cols, fontsize=6)
    ax.set_yticks(np.arange(len(rows)) * s + s / 2, rows, fontsize=6)
    ax.xaxis.tick_top()
    for i in range(1, len(cols)):
        ax.axvline(i * s - 0.5, color="white", lw=0.3 if (i - 1) % 3 else 1.2)
    ax.set_title(f"t3vf_rl tabletop suite: tasks x perturbations (seed {args.seed}, {args.pool} pool)",
                 fontsize=8, pad=24)
    fig.tight_layout()
    fig.savefig(args.out)
    print(f"wrote {args.out} ({grid.shape[1]}x{grid.shape[0]} px of tiles)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
