"""``t3vf-rl evaluate-experts``: scripted-expert success per task, clean and at one level of every dimension.

Episodes are ``EpisodeSpec(task, dim, level, seed)`` for ``seed`` in
``range(seed0, seed0 + n)``; the markdown table
(:func:`t3vf_rl.envs.evaluate_experts.expert_success`) is printed and, with
``--out``, written. Formerly ``python -m t3vf_rl.envs.evaluate_experts``.
"""

from __future__ import annotations

import sys
import time

from t3vf_rl.cli._args import Parser, configure_logging, run_command, scalar_type
from t3vf_rl.validation import check_choice, check_int, check_output_file

PROG = "t3vf-rl evaluate-experts"
POOLS = ("train", "eval")


def parser() -> Parser:
    """The command's argument parser."""
    p = Parser(prog=PROG, description="Measure scripted-expert success per task: clean and at one level of every "
               "dimension.")
    p.add_argument("--clean-episodes", type=scalar_type(int), default=100,
                   help="clean episodes per task (0: as many as --episodes)")
    p.add_argument("--episodes", type=scalar_type(int), default=25, help="episodes per task and dimension")
    p.add_argument("--level", type=scalar_type(int), default=3, help="perturbation level of the dimension columns")
    p.add_argument("--seed0", type=scalar_type(int), default=0, help="first episode seed")
    p.add_argument("--pool", default="eval", help=f"variation pool: {' or '.join(POOLS)}")
    p.add_argument("--out", default=None, help="write the markdown table here")
    p.add_argument("--verbose", action="store_true", help="show library and third-party log lines")
    return p


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``t3vf-rl evaluate-experts``; returns the exit code."""
    argv = list(sys.argv[1:] if argv is None else argv)
    return run_command(PROG, lambda: _main(argv))


def _main(argv: list[str]) -> int:
    a = parser().parse_args(argv)
    check_int("--clean-episodes", a.clean_episodes, min=0)
    check_int("--episodes", a.episodes, min=1)
    check_int("--level", a.level, min=1, max=5)
    check_int("--seed0", a.seed0, min=0)
    check_choice("--pool", a.pool, POOLS)
    if a.out:
        check_output_file("--out", a.out)
    configure_logging(a.verbose)
    from t3vf_rl.envs.evaluate_experts import expert_success, to_markdown
    from t3vf_rl.envs.perturbations import DIMENSIONS
    from t3vf_rl.envs.tasks import TASKS

    t0 = time.perf_counter()
    tasks = list(TASKS)
    table = expert_success(tasks, DIMENSIONS, a.level, a.episodes, seed0=a.seed0, clean_n=a.clean_episodes,
                           pool=a.pool)
    md = to_markdown(table, tasks, DIMENSIONS, a.level, a.episodes, a.clean_episodes)
    print(md)
    print(f"({time.perf_counter() - t0:.0f} s)")
    if a.out:
        with open(a.out, "w") as f:
            f.write(md + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
