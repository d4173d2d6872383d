"""``t3vf-rl contact-sheet``: every task x (clean + every dimension at levels 1, 3, 5) as one PNG.

Each tile is the first observation (what the policy sees, sensor noise
included) of the episode ``EpisodeSpec(task, dim, level, seed)``
(:func:`t3vf_rl.envs.contact_sheet.contact_sheet_array`). Needs the ``plots``
extra (matplotlib). Formerly ``python -m t3vf_rl.envs.contact_sheet``.
``--suite libero_spatial`` (or another LIBERO suite; the ``libero`` extra) draws
LIBERO's seven dimensions x (clean, levels 1-5) on its task 0 instead
(:func:`t3vf_rl.eval.suites.libero.libero_contact_sheet_array`).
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
    p.add_argument("--suite", default="tabletop",
                   help="tabletop, or a LIBERO suite (libero_spatial ...: dimension x level of its task 0, "
                        "needs the libero extra; --pool does not apply)")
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
    if args.suite != "tabletop":
        from t3vf_rl.eval.suites._libero_episode import _suite_name

        try:
            args.suite = _suite_name(args.suite)
        except ValueError:
            raise ConfigError(f"--suite: invalid value {args.suite!r} (expected 'tabletop' or a LIBERO suite: "
                              "libero_spatial, libero_object, libero_goal, libero_10, libero_90)") from None
    configure_logging(args.verbose)
    plt = pyplot()
    if args.suite == "tabletop":
        from t3vf_rl.envs.contact_sheet import contact_sheet_array

        grid, rows, cols = contact_sheet_array(seed=args.seed, image_size=args.image_size, pool=args.pool)
        title = f"t3vf_rl tabletop suite: tasks x perturbations (seed {args.seed}, {args.pool} pool)"
        save_sheet(plt, grid, rows, cols, args.image_size, title, args.out, group=3)
    else:
        from t3vf_rl.eval.suites.libero import libero_contact_sheet_array

        grid, rows, cols = libero_contact_sheet_array(args.suite, seed=args.seed, image_size=args.image_size)
        title = f"t3vf_rl {args.suite} task 0: LIBERO-Plus dimensions x levels (seed {args.seed})"
        save_sheet(plt, grid, rows, cols, args.image_size, title, args.out, group=0)
    print(f"wrote {args.out} ({grid.shape[1]}x{grid.shape[0]} px of tiles)")
    return 0


def save_sheet(plt: Any, grid: Any, rows: list[str], cols: list[str], s: int, title: str, out: str, *,
               group: int) -> None:
    """Draw ``grid`` (``S``-pixel tiles) with its labels into ``out``; a thick line every ``group`` columns."""
    import numpy as np

    fig, ax = plt.subplots(figsize=(len(cols) * 0.85 + 1.8, len(rows) * 0.85 + 0.9), dpi=110)
    ax.imshow(grid, interpolation="nearest")
    ax.set_xticks(np.arange(len(cols)) * s + s / 2, cols, fontsize=6)
    ax.set_yticks(np.arange(len(rows)) * s + s / 2, rows, fontsize=6)
    ax.xaxis.tick_top()
    for i in range(1, len(cols)):
        ax.axvline(i * s - 0.5, color="white", lw=1.2 if group and (i - 1) % group == 0 or i == 1 else 0.3)
    ax.set_title(title, fontsize=8, pad=24)
    fig.tight_layout()
    fig.savefig(out)


if __name__ == "__main__":
    raise SystemExit(main())
