"""``t3vf-rl eval``: base vs T3VF (and the ablations) on the tabletop suite, one run directory per run.

With no arguments it evaluates the shipped perturbed-train checkpoint on a
small default subset of the eval set (8 episodes per dimension, one per task) and prints the
per-dimension success table. ``--help`` lists every option (from
:class:`~t3vf_rl.eval.config.EvalConfig`). Arguments are parsed and checked
before torch is imported; a bad one exits with code 2 and one line naming it.
"""

from __future__ import annotations

import sys
from collections.abc import Sequence
from typing import Any

from t3vf_rl.cli._args import configure_logging, parse_or_code, run_command
from t3vf_rl.cli._builder import ConfigParser, build_config, build_parser, parse_config
from t3vf_rl.eval.config import EvalConfig

PROG = "t3vf-rl eval"


def parser(prog: str = PROG) -> ConfigParser:
    """The parser of ``t3vf-rl eval`` (one option per field of :class:`EvalConfig`)."""
    return build_parser(EvalConfig, prog=prog)


def config_from_args(argv: Sequence[str], cls: type = EvalConfig, **kwargs: Any) -> Any:
    """``argv`` parsed into ``cls`` (default :class:`EvalConfig`) and validated, as ``t3vf-rl eval`` does.

    Raises :class:`ConfigError` on a bad argument (``kwargs``: ``prog``, ``exclude``, ...).

    Examples:
        >>> config_from_args(["--methods", "base,ttt", "--num-envs", "2"]).methods
        ('base', 'ttt')
    """
    return parse_config(argv, cls, **{"prog": PROG, **kwargs})


def parse(argv: list[str], prog: str = PROG) -> EvalConfig | int:
    """The validated config, or an exit code (0 after ``--help``, 2 after an error message)."""
    return parse_or_code(prog, lambda: build_config(EvalConfig, parser(prog).parse_args(argv)))


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``t3vf-rl eval``; returns the exit code."""
    argv = list(sys.argv[1:] if argv is None else argv)
    config = parse(argv)
    if isinstance(config, int):
        return config
    configure_logging(config.verbose)
    return run_command(PROG, lambda: _run(config))


def _run(config: EvalConfig) -> int:
    from t3vf_rl.eval.session import run_evaluation

    result = run_evaluation(config)
    n_eps = len({r["key"] for r in result.records})
    print(f"\n{config.checkpoint}: {n_eps} episodes x {len(config.methods)} methods "
          f"({result.new_records} run now), split {result.split or config.split!r}\n")
    print(result.table)
    if any(m != "base" for m in config.methods):
        from t3vf_rl.eval.ttt_settings import describe_ttt_settings

        print(f"\ntest-time settings: {describe_ttt_settings(result.ttt_settings)}")
        print("where test-time training helps and where it hurts (per episode, continual): "
              "docs/adaptation.md, sections 7 and 10-11 (the maps)")
    print("\nsuccess % [95% Wilson CI]; Δ in points vs base, p = exact McNemar (paired episodes)")
    skipped = sum(int(r.get("skipped_updates") or 0) for r in result.records)
    if skipped:
        print(f"{skipped} query update(s) were skipped (non-finite loss, gradient or result); "
              "see skipped_updates in episodes.jsonl")
    print(f"run directory: {result.run_dir}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
