"""``t3vf-rl``: one entry point, one sub-command per job (collect, train, eval, reproduce, diagnose, check-backbone, ...).

Every command of the package lives in :mod:`t3vf_rl.cli` and is listed in
:data:`COMMANDS`; ``t3vf-rl --help`` prints them.
"""

from __future__ import annotations

import importlib
import sys

COMMANDS: dict[str, tuple[str, str]] = {
    "eval": ("t3vf_rl.cli.eval", "evaluate a checkpoint: base vs T3VF on the tabletop suite (default)"),
    "reproduce": ("t3vf_rl.cli.reproduce", "re-measure the paper's Table 1, Table 2 and efficiency"),
    "collect": ("t3vf_rl.cli.collect", "collect scripted demonstrations to a memory-mapped dataset"),
    "train": ("t3vf_rl.cli.train", "behaviour-clone the reference VF-VLA on a dataset"),
    "diagnose": ("t3vf_rl.cli.diagnose", "adaptation diagnostics: held-out gain, flips, oracle ceiling"),
    "check-backbone": ("t3vf_rl.cli.check_backbone", "check a backbone against the backbone contract"),
    "evaluate-checkpoint": ("t3vf_rl.cli.evaluate_checkpoint",
                            "a checkpoint's model-card numbers: base policy on clean and one level"),
    "foresight-quality": ("t3vf_rl.cli.foresight_quality",
                          "foresight MSE on changing pixels vs copy and blur, into a model card"),
    "model-card": ("t3vf_rl.cli.model_card", "install a training run as a shipped checkpoint with its card"),
    "set-ttt": ("t3vf_rl.cli.set_ttt", "write the test-time settings chosen for a checkpoint into its metadata"),
    "evaluate-experts": ("t3vf_rl.cli.evaluate_experts", "scripted-expert success per task and dimension"),
    "contact-sheet": ("t3vf_rl.cli.contact_sheet", "a PNG of every task x perturbation (needs matplotlib)"),
    "dynamics-sheet": ("t3vf_rl.cli.dynamics_sheet", "a PNG of what each dynamics shift does to the same commands"),
}


def _usage() -> str:
    lines = ["usage: t3vf-rl <command> [options]   (no command: eval)", "", "commands:"]
    lines += [f"  {name:<20} {doc}" for name, (_, doc) in COMMANDS.items()]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv and argv[0] in ("-h", "--help"):
        print(_usage())
        return 0
    command = "eval"
    if argv and not argv[0].startswith("-"):
        command = argv.pop(0)
    if command not in COMMANDS:
        import difflib

        close = difflib.get_close_matches(command, COMMANDS, n=1)
        hint = f"; did you mean {close[0]!r}?" if close else ""
        print(f"t3vf-rl: unknown command {command!r}{hint}\n\n{_usage()}", file=sys.stderr)
        return 2
    module = importlib.import_module(COMMANDS[command][0])
    return int(module.main(argv) or 0)


if __name__ == "__main__":
    raise SystemExit(main())
