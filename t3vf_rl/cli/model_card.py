"""``t3vf-rl model-card NAME RUN_DIR BENCHMARK_JSON [WALL_TIME_JSON]``: install a run as a shipped checkpoint.

Copies the final model, training config and dataset meta of ``RUN_DIR`` into
``t3vf_rl/checkpoints/NAME/`` and writes its ``MODEL_CARD.md`` from the run's
measured reports (:func:`t3vf_rl.train.model_card.install`; ``BENCHMARK_JSON``
is what ``t3vf-rl evaluate-checkpoint --out`` writes). Formerly
``python -m t3vf_rl.train.model_card``.
"""

from __future__ import annotations

import re
import sys
from pathlib import Path

from t3vf_rl.cli._args import Parser, configure_logging, run_command
from t3vf_rl.validation import ConfigError, check_input_file

PROG = "t3vf-rl model-card"
#: A checkpoint name is a directory name under t3vf_rl/checkpoints/ (and what ``load_checkpoint`` is given).
_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]*$")


def parser() -> Parser:
    """The command's argument parser."""
    p = Parser(prog=PROG, description="Copy a training run into t3vf_rl/checkpoints/NAME/ and write its model card "
               "from the run's measured JSON reports.")
    p.add_argument("name", help="checkpoint name, e.g. tabletop-perturbed")
    p.add_argument("run_dir", help="the t3vf-rl train output directory")
    p.add_argument("benchmark_json", help="the t3vf-rl evaluate-checkpoint --out report")
    p.add_argument("wall_time_json", nargs="?", default=None, help="wall_time.json of the reproduction script")
    p.add_argument("--verbose", action="store_true", help="show library and third-party log lines")
    return p


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``t3vf-rl model-card``; returns the exit code."""
    argv = list(sys.argv[1:] if argv is None else argv)
    return run_command(PROG, lambda: _main(argv))


def _main(argv: list[str]) -> int:
    args = parser().parse_args(argv)
    if not _NAME.match(args.name):
        raise ConfigError(f"name: got {args.name!r}; expected a directory name such as tabletop-perturbed")
    run = Path(args.run_dir)
    for part in ("model/model.safetensors", "model/config.json", "train_config.json", "summary.json"):
        check_input_file("run_dir", run / part, what=f"a t3vf-rl train output directory (with {part})")
    check_input_file("benchmark_json", args.benchmark_json, what="a t3vf-rl evaluate-checkpoint report")
    if args.wall_time_json is not None:
        check_input_file("wall_time_json", args.wall_time_json, what="a wall_time.json")
    configure_logging(args.verbose)
    from t3vf_rl.train.model_card import install

    print(install(args.name, args.run_dir, args.benchmark_json, args.wall_time_json))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
