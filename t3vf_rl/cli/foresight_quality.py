"""``t3vf-rl foresight-quality``: the foresight-quality table of a checkpoint, written into its model card.

Foresight MSE on the pixels that change, against copying o_t and the blurred
o_t, per dimension (:mod:`t3vf_rl.eval.foresight_quality`). Runs the base
policy (:func:`t3vf_rl.eval.diagnose.base_foresight_quality`) or reads a
``diagnose.json``, prints the table and, with ``--model-card``, writes it
between the card's foresight-quality markers. Formerly
``python -m t3vf_rl.eval.foresight_quality``.
"""

from __future__ import annotations

import sys
from pathlib import Path

from t3vf_rl.cli._args import Parser, configure_logging, run_command, scalar_type
from t3vf_rl.validation import (
    check_float,
    check_input_file,
    check_int,
    check_output_file,
)

PROG = "t3vf-rl foresight-quality"
#: The changing-pixel threshold's default (``t3vf_rl.eval.foresight_quality.DEFAULT_THRESHOLD``, not imported:
#: that module imports torch, and the options are checked before torch is loaded).
DEFAULT_THRESHOLD = 0.05


def parser() -> Parser:
    """The command's argument parser."""
    p = Parser(prog=PROG, description="Foresight MSE on changing pixels vs copying o_t and the blurred o_t, per "
               "dimension. Runs the base policy (or reads a diagnose.json) and writes the table into a model card.")
    p.add_argument("--checkpoint", default="tabletop-perturbed", help="checkpoint name or directory")
    p.add_argument("--split", default="validation-perturbed", help="episode split")
    p.add_argument("--episodes", type=scalar_type(int), default=8, help="episodes per dimension")
    p.add_argument("--num-envs", type=scalar_type(int), default=8, help="envs stepped together")
    p.add_argument("--threshold", type=scalar_type(float), default=DEFAULT_THRESHOLD, help="changing-pixel threshold")
    p.add_argument("--from-diagnose", default="", help="read the numbers from this diagnose.json instead")
    p.add_argument("--model-card", default="", help="MODEL_CARD.md to update (empty: print only)")
    p.add_argument("--verbose", action="store_true", help="show library and third-party log lines")
    return p


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``t3vf-rl foresight-quality``; returns the exit code."""
    argv = list(sys.argv[1:] if argv is None else argv)
    return run_command(PROG, lambda: _main(argv))


def _main(argv: list[str]) -> int:
    args = parser().parse_args(argv)
    if args.from_diagnose:
        check_input_file("--from-diagnose", args.from_diagnose, what="a diagnose.json")
    else:
        check_int("--episodes", args.episodes, min=1)
        check_int("--num-envs", args.num_envs, min=1)
        check_float("--threshold", args.threshold, min=0, max=1, min_open=True, max_open=True)
    if args.model_card:
        check_output_file("--model-card", args.model_card)
    configure_logging(args.verbose)
    from t3vf_rl.eval.foresight_quality import (
        from_diagnose,
        quality_table,
        write_model_card_section,
    )

    threshold = args.threshold
    if args.from_diagnose:
        per_dim, overall, data = from_diagnose(Path(args.from_diagnose))
        checkpoint, split = data["checkpoint"], data["split"]
        threshold = data.get("config", {}).get("change_threshold", threshold)
        episodes = data["overall"]["episodes"]
    else:
        from t3vf_rl.eval.diagnose import DiagnoseConfig, base_foresight_quality

        cfg = DiagnoseConfig(checkpoint=args.checkpoint, split=args.split, episodes=args.episodes,
                             num_envs=args.num_envs, change_threshold=args.threshold).validate()
        per_dim, overall, episodes = base_foresight_quality(cfg)
        checkpoint, split = args.checkpoint, args.split
    table = quality_table(per_dim, overall)
    print(table)
    if args.model_card:
        note = (f"Measured on `{split}` ({episodes} base-policy episodes of `{checkpoint}`): MSE per pixel and "
                f"channel on the pixels that change between o_t and o_{{t+n}} (channel-mean change > "
                f"{threshold}), for the foresight, copying o_t, and the blurred o_t the image head starts "
                "from; ratios > 1 mean the foresight is better. "
                "`t3vf-rl foresight-quality --checkpoint <name> --model-card <card>`.")
        path = write_model_card_section(args.model_card, table, title="Foresight quality on changing pixels",
                                        note=note)
        print(f"updated {path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
