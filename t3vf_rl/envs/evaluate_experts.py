"""Measure scripted-expert success per task: clean and at one level of every dimension.

Run ``python -m t3vf_rl.envs.evaluate_experts --out expert_success.md``.
Episodes are ``EpisodeSpec(task, dim, level, seed)`` for ``seed`` in
``range(seed0, seed0 + n)`` (eval pool); the table is printed and written as markdown.
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Sequence

import numpy as np

from t3vf_rl.envs.perturbations import DIMENSIONS, EpisodeSpec
from t3vf_rl.envs.tabletop import TabletopSim
from t3vf_rl.envs.tasks import TASKS

__all__ = ["run_expert", "expert_success", "main"]


def run_expert(sim: TabletopSim, spec: EpisodeSpec) -> tuple[bool, int]:
    """Roll the expert out for one episode; returns ``(success, steps)``.

    Examples:
        >>> run_expert(TabletopSim(), EpisodeSpec("lift_red", seed=0))[0]
        True
    """
    sim.reset(spec)
    while True:
        _, _, terminated, truncated = sim.step(sim.expert_action())
        if terminated or truncated:
            return terminated, sim.steps


def expert_success(
    tasks: Sequence[str],
    dims: Sequence[str],
    level: int,
    n: int,
    *,
    seed0: int = 0,
    clean_n: int | None = None,
    pool: str = "eval",
) -> dict[tuple[str, str], tuple[float, float]]:
    """``(task, dim) -> (success rate, mean episode length)``; ``dim`` ``"clean"`` included."""
    sim = TabletopSim(pool=pool)
    out = {}
    for task in tasks:
        for dim in ("clean", *dims):
            k = clean_n if (dim == "clean" and clean_n) else n
            lv = 0 if dim == "clean" else level
            res = [run_expert(sim, EpisodeSpec(task, dim, lv, seed0 + s)) for s in range(k)]
            out[task, dim] = (
                float(np.mean([r[0] for r in res])),
                float(np.mean([r[1] for r in res])),
            )
    sim.close()
    return out


def to_markdown(
    table: dict, tasks: Sequence[str], dims: Sequence[str], level: int, n: int, clean_n: int
) -> str:
    head = (
        f"| task | clean ({clean_n} ep) | "
        + " | ".join(f"{d} L{level}" for d in dims)
        + " | mean len (clean) |"
    )
    sep = "|" + "---|" * (len(dims) + 3)
    lines = [head, sep]
    for t in tasks:
        cells = [f"{100 * table[t, 'clean'][0]:.0f}"] + [
            f"{100 * table[t, d][0]:.0f}" for d in dims
        ]
        lines.append(f"| {t} | " + " | ".join(cells) + f" | {table[t, 'clean'][1]:.1f} |")
    lines.append(f"\nSuccess in %; perturbed columns over {n} episodes per task (eval pool).")
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--clean-episodes", type=int, default=100, help="clean episodes per task")
    p.add_argument("--episodes", type=int, default=25, help="episodes per task and dimension")
    p.add_argument(
        "--level", type=int, default=3, help="perturbation level of the dimension columns"
    )
    p.add_argument("--seed0", type=int, default=0, help="first episode seed")
    p.add_argument("--pool", default="eval", choices=("train", "eval"))
    p.add_argument("--out", default=None, help="write the markdown table here")
    a = p.parse_args(argv)
    t0 = time.perf_counter()
    tasks = list(TASKS)
    table = expert_success(
        tasks, DIMENSIONS, a.level, a.episodes, seed0=a.seed0, clean_n=a.clean_episodes, pool=a.pool
    )
    md = to_markdown(table, tasks, DIMENSIONS, a.level, a.episodes, a.clean_episodes)
    print(md)
    print(f"({time.perf_counter() - t0:.0f} s)")
    if a.out:
        with open(a.out, "w") as f:
            f.write(md + "\n")


if __name__ == "__main__":
    main()
