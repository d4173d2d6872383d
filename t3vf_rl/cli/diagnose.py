"""``t3vf-rl diagnose``: adaptation diagnostics of a checkpoint on a validation split.

Writes ``diagnose.json``, ``diagnose.md``, ``episodes.jsonl`` and plots to the
output directory and prints the report. ``--help`` lists every option (from
:class:`~t3vf_rl.eval.diagnose.DiagnoseConfig`). Arguments are parsed and checked
before torch is imported; eval* splits are refused (exit code 2): the diagnosis
is what hyperparameters are chosen with.
"""

from __future__ import annotations

import sys
import time

from t3vf_rl.cli._args import configure_logging, parse_or_code, run_command
from t3vf_rl.cli._builder import ConfigParser, build_config, build_parser
from t3vf_rl.eval.diagnose._config import EXCLUDED_OPTIONS, DiagnoseConfig

PROG = "t3vf-rl diagnose"


def parser() -> ConfigParser:
    """The parser of ``t3vf-rl diagnose`` (the fields of :class:`DiagnoseConfig` but :data:`EXCLUDED_OPTIONS`)."""
    return build_parser(DiagnoseConfig, prog=PROG, exclude=EXCLUDED_OPTIONS)


def parse(argv: list[str]) -> DiagnoseConfig | int:
    """The validated config, or an exit code (0 after ``--help``, 2 after an error message)."""
    return parse_or_code(PROG, lambda: build_config(DiagnoseConfig, parser().parse_args(argv)))


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``t3vf-rl diagnose``; returns the exit code."""
    config = parse(list(sys.argv[1:] if argv is None else argv))
    if isinstance(config, int):
        return config
    configure_logging(config.verbose)
    return run_command(PROG, lambda: _run(config))


def _run(config: DiagnoseConfig) -> int:
    from t3vf_rl.eval.diagnose import run_diagnose

    start = time.perf_counter()
    tty = sys.stderr.isatty()

    def stage(message: str) -> None:
        if config.progress and tty:
            print(f"[{time.perf_counter() - start:5.0f}s] {message}", file=sys.stderr, flush=True)

    result = run_diagnose(config, on_stage=stage)
    print(result.markdown)
    from t3vf_rl.eval.ttt_settings import describe_ttt_settings

    print(f"\ntest-time settings: {describe_ttt_settings(result.data['ttt_settings'])}")
    print(f"\nwall time {result.seconds:.0f} s; output directory: {result.output_dir}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
