"""Measure scripted-expert success per task: clean and at one level of every dimension.

Episodes are ``EpisodeSpec(task, dim, level, seed)`` for ``seed`` in
``range(seed0, seed0 + n)``; :func:`to_markdown` lays the table out.
``t3vf-rl evaluate-experts --out expert_success.md`` prints and writes it
(:mod:`t3vf_rl.cli.evaluate_experts`).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from t3vf_rl.envs.experts import expert_command
from t3vf_rl.envs.perturbations import EpisodeSpec
from t3vf_rl.envs.tabletop import TabletopSim

__all__ = ["run_expert", "expert_success", "to_markdown"]


def run_expert(sim: TabletopSim, spec: EpisodeSpec) -> tuple[bool, int]:
    """Roll the expert out for one episode; returns ``(success, steps)``.

    Examples:
        >>> run_expert(TabletopSim(), EpisodeSpec("lift_red", seed=0))[0]
        True
    """
    sim.reset(spec)
    while True:
        _, _, terminated, truncated = sim.step(expert_command(sim))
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
