"""``t3vf-rl dynamics-sheet``: the contact strip of the dynamics family as one PNG.

Each tile replays one fixed command sequence from the episode's start and
draws the hand's clean (white) and shifted (red) trails
(:func:`t3vf_rl.envs.dynamics_sheet.dynamics_strip_array`). Needs the ``plots``
extra (matplotlib) and Pillow (the ``video`` extra brings it). Formerly
``python -m t3vf_rl.envs.dynamics_sheet``.
"""

from __future__ import annotations

import sys

from t3vf_rl.cli._args import Parser, configure_logging, run_command, scalar_type
from t3vf_rl.cli.contact_sheet import pyplot
from t3vf_rl.validation import (
    ConfigError,
    check_choice,
    check_int,
    check_output_file,
)

PROG = "t3vf-rl dynamics-sheet"
#: Drawn at twice the render size (the trails need the pixels).
SCALE = 2


def parser() -> Parser:
    """The command's argument parser."""
    p = Parser(prog=PROG, description="Contact strip of the dynamics family: what a shift does to the same "
               "commands.")
    p.add_argument("--out", default="docs/dynamics_strip.png", help="output PNG path")
    p.add_argument("--seed", type=scalar_type(int), default=20000, help="episode seed of every tile")
    p.add_argument("--tasks", nargs="*", default=["lift_red", "push_green_to_zone"], help="rows")
    p.add_argument("--image-size", type=scalar_type(int), default=96, help="render size of a tile")
    p.add_argument("--verbose", action="store_true", help="show library and third-party log lines")
    return p


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``t3vf-rl dynamics-sheet``; returns the exit code."""
    argv = list(sys.argv[1:] if argv is None else argv)
    return run_command(PROG, lambda: _main(argv))


def _main(argv: list[str]) -> int:
    args = parser().parse_args(argv)
    check_int("--seed", args.seed, min=0)
    check_int("--image-size", args.image_size, min=8)
    if not args.tasks:
        raise ConfigError("--tasks: got no task; expected one or more task names")
    check_output_file("--out", args.out)
    configure_logging(args.verbose)
    from t3vf_rl.envs.tasks import TASKS

    for task in args.tasks:
        check_choice("--tasks", task, list(TASKS))
    plt = pyplot("the dynamics sheet")
    try:
        import PIL  # noqa: F401 - the trails are drawn with Pillow
    except ImportError:
        raise ConfigError("the dynamics sheet needs Pillow: pip install 't3vf-rl[video]'") from None
    import numpy as np

    from t3vf_rl.envs.dynamics_sheet import dynamics_strip_array

    grid, rows, cols = dynamics_strip_array(args.tasks, seed=args.seed, image_size=args.image_size, scale=SCALE)
    s = args.image_size * SCALE
    fig, ax = plt.subplots(figsize=(len(cols) * 1.1 + 1.4, len(rows) * 1.1 + 1.0), dpi=120)
    ax.imshow(grid, interpolation="nearest")
    ax.set_xticks(np.arange(len(cols)) * s + s / 2, cols, fontsize=6)
    ax.set_yticks(np.arange(len(rows)) * s + s / 2, rows, fontsize=6)
    ax.xaxis.tick_top()
    for i in range(1, len(cols)):
        ax.axvline(i * s - 0.5, color="white", lw=0.3 if (i - 1) % 3 else 1.2)
    ax.set_title(f"dynamics shifts: the same 8 commands, clean (white) vs shifted (red) hand trail "
                 f"(seed {args.seed}, eval pool)", fontsize=7, pad=22)
    fig.tight_layout()
    fig.savefig(args.out)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
