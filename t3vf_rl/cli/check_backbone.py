"""``t3vf-rl check-backbone``: check a backbone against the backbone contract (:func:`t3vf_rl.modules.check_backbone`).

``t3vf-rl check-backbone my_module:make_backbone`` builds the backbone (a
``module:function`` factory called without arguments, a shipped checkpoint name
or a checkpoint directory), runs every contract check on a small batch and
prints what passed; a failing backbone exits with code 2 and one line per
failure, naming the member and what was expected. The module is imported from
the current directory first, as ``python -m`` does. Options are checked before
torch is imported.
"""

from __future__ import annotations

import argparse
import os
import sys

from t3vf_rl.cli._args import Parser, configure_logging, run_command, scalar_type
from t3vf_rl.validation import (
    ConfigError,
    check_device,
    check_int,
)

PROG = "t3vf-rl check-backbone"
DESCRIPTION = ("Check a VF backbone against the backbone contract (keys and shapes, K samples, injected noise, "
               "per-slot parameters, image loss, update and reset); one line per failure, exit code 2.")


def parser() -> argparse.ArgumentParser:
    """The command's argument parser (also read by the docs test)."""
    p = Parser(prog=PROG, description=DESCRIPTION)
    p.add_argument("backbone", help="module:function returning the backbone, a shipped checkpoint name "
                                    "(tabletop-perturbed) or a checkpoint directory")
    p.add_argument("--state-dim", type=scalar_type(int), default=4,
                   help="size of the example state (tabletop 4, LIBERO 8)")
    p.add_argument("--instruction-length", type=scalar_type(int), default=64,
                   help="length of the example instruction tokens")
    p.add_argument("--device", default="cpu", help="device the backbone is moved to and checked on")
    p.add_argument("--seed", type=scalar_type(int), default=0, help="seed of the checker's draws")
    p.add_argument("--verbose", action="store_true", help="show library and third-party log lines")
    return p


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``t3vf-rl check-backbone``; returns the exit code."""
    argv = list(sys.argv[1:] if argv is None else argv)
    return run_command(PROG, lambda: _main(argv))


def _main(argv: list[str]) -> int:
    args = parser().parse_args(argv)
    if not args.backbone.strip():
        raise ConfigError("backbone: got an empty name; expected module:function, a checkpoint name or directory")
    check_int("--state-dim", args.state_dim, min=1)
    check_int("--instruction-length", args.instruction_length, min=2)
    check_int("--seed", args.seed, min=0)
    check_device("--device", args.device)
    configure_logging(args.verbose)
    if os.getcwd() not in sys.path:
        sys.path.insert(0, os.getcwd())  # module:function from the current directory, as python -m
    from t3vf_rl.eval.runner import load_backbone
    from t3vf_rl.modules.check import BackboneContractError, check_backbone
    from t3vf_rl.validation import check_device_available

    check_device_available("--device", args.device)
    try:
        backbone = load_backbone(args.backbone, device=args.device)
    except ConfigError as err:  # the loader names eval's option; here the argument is the backbone
        raise ConfigError(str(err).replace("--checkpoint: ", "backbone: ", 1)) from None
    try:
        report = check_backbone(backbone, state_dim=args.state_dim, instruction_length=args.instruction_length,
                                seed=args.seed, inplace=True)  # loaded for the check only: no copy
    except BackboneContractError as err:
        print(f"{PROG}: error: {args.backbone}: {err.backbone} fails {len(err.failures)} check(s) of the "
              "backbone contract:", file=sys.stderr)
        for line in err.failures:
            print(f"  {line}", file=sys.stderr)
        return 2
    print(f"{args.backbone}: {report}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
