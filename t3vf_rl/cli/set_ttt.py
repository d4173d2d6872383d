"""``t3vf-rl set-ttt CHECKPOINT_DIR [--gate-mode M] [--max-drift R] [--max-updates N] [--min-loss X] [--familiarity Q]``.

Writes the test-time settings chosen for a checkpoint (on validation) into its ``config.json``
``metadata["ttt"]``, so ``eval``, ``reproduce`` and ``diagnose`` use them unless an option overrides
(:mod:`t3vf_rl.eval.ttt_settings`). Only the settings given change; ``--clear NAME`` removes one. The
weights are never touched, and the file is replaced atomically.
"""

from __future__ import annotations

import json
import sys

from t3vf_rl.cli._args import Parser, run_command
from t3vf_rl.validation import ConfigError, check_input_file

PROG = "t3vf-rl set-ttt"


def parser() -> Parser:
    """The command's argument parser."""
    from t3vf_rl.eval.ttt_settings import TTT_SETTINGS
    from t3vf_rl.ttt.config import GATE_MODES

    p = Parser(prog=PROG, description="Write test-time settings into a checkpoint directory's ttt metadata.")
    p.add_argument("checkpoint_dir", help="a checkpoint directory (with config.json and model.safetensors)")
    p.add_argument("--optimizer", default=None, help="the update rule's optimizer (e.g. nsgd)")
    p.add_argument("--lr", type=float, default=None, help="the update rule's step size")
    p.add_argument("--batch-size", type=int, default=None, help="B: pairs per update")
    p.add_argument("--group", default=None, help="the adapted parameter group")
    p.add_argument("--grad-steps", type=int, default=None, help="gradient steps per update")
    p.add_argument("--gate-mode", default=None, choices=GATE_MODES, help="the gate of t3vf")
    p.add_argument("--max-drift", type=float, default=None, help="largest RMS of q - q0 in an episode")
    p.add_argument("--max-updates", type=int, default=None, help="most updates per episode")
    p.add_argument("--min-loss", type=float, default=None, help="the surprise test's threshold")
    p.add_argument("--familiarity", type=float, default=None, help="the familiarity test's clean quantile")
    p.add_argument("--clear", nargs="*", default=[], choices=TTT_SETTINGS, metavar="NAME",
                   help=f"settings to remove (of {', '.join(TTT_SETTINGS)})")
    return p


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``t3vf-rl set-ttt``; returns the exit code."""
    argv = list(sys.argv[1:] if argv is None else argv)
    return run_command(PROG, lambda: _main(argv))


def _main(argv: list[str]) -> int:
    from pathlib import Path

    from t3vf_rl.eval.ttt_settings import TTT_SETTINGS, write_checkpoint_ttt

    args = parser().parse_args(argv)
    root = Path(args.checkpoint_dir)
    for part in ("config.json", "model.safetensors"):
        check_input_file("checkpoint_dir", root / part, what=f"a checkpoint directory (with {part})")
    settings = {n: getattr(args, n) for n in TTT_SETTINGS if getattr(args, n) is not None}
    both = sorted(set(settings) & set(args.clear))
    if both:
        raise ConfigError(f"--clear: got {both}, which are also given a value; expected one or the other")
    settings.update({n: None for n in args.clear})
    if not settings:
        raise ConfigError("set-ttt: no setting given; expected at least one option (or --clear NAME)")
    try:
        ttt = write_checkpoint_ttt(root, settings)
    except json.JSONDecodeError as err:
        raise ConfigError(f"checkpoint_dir: {root / 'config.json'} is not valid JSON ({err})") from None
    print(f"{root}: ttt metadata {json.dumps(ttt, sort_keys=True)}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
