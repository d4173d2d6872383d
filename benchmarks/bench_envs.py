"""Speed of the tabletop envs: step (with one 64x64 render), reset, perturbation switching.

Run ``python benchmarks/bench_envs.py`` (prints a markdown table; ``--out`` writes it).
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch

from t3vf_rl import keys
from t3vf_rl.envs import DIMENSIONS, EpisodeSpec, TabletopEnv, TabletopSim


def _median_ms(fn, n: int) -> float:
    ts = []
    for _ in range(n):
        t = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t)
    return 1e3 * float(np.median(ts))


def bench(n: int = 300) -> list[tuple[str, float]]:
    rows = []
    sim = TabletopSim()
    sim.reset(EpisodeSpec("put_red_on_plate", seed=0))
    rng = np.random.default_rng(0)

    def sim_step():
        sim.step(rng.uniform(-1, 1, 4))
        if sim.steps >= 60:
            sim.reset(EpisodeSpec("put_red_on_plate", seed=0))

    rows.append(("TabletopSim.step (physics 20 substeps + 64x64 render)", _median_ms(sim_step, n)))
    rows.append(("  of which render only", _median_ms(sim.render_clean, n)))

    env = TabletopEnv("put_red_on_plate", seed=0)
    td = env.reset()

    def env_step():
        nonlocal td
        td.set(keys.ACTION_KEY, torch.rand(4) * 2 - 1)
        td = env.step_and_maybe_reset(td)[1]

    rows.append(("TabletopEnv.step_and_maybe_reset (TorchRL, clean)", _median_ms(env_step, n)))
    env.set_episodes([EpisodeSpec("put_red_on_plate", "noise", 5, s) for s in range(1000)])
    td = env.reset()
    rows.append(("TabletopEnv.step_and_maybe_reset (noise L5)", _median_ms(env_step, n)))

    specs = iter([EpisodeSpec("stack_green_on_red", "clean", 0, s) for s in range(10 * n)])
    rows.append(("TabletopSim.reset (clean)", _median_ms(lambda: sim.reset(next(specs)), n)))
    builds, renderer = sim.builds, sim.renderer
    switch = iter(
        [
            EpisodeSpec("stack_green_on_red", d, 1 + s % 5, s)
            for s in range(10 * n)
            for d in DIMENSIONS
            if d != "layout"
        ]
    )
    rows.append(
        (
            "TabletopSim.reset, cycling camera/robot/language/light/background/noise",
            _median_ms(lambda: sim.reset(next(switch)), n),
        )
    )
    assert sim.builds == builds and sim.renderer is renderer, "renderer was rebuilt"
    rows.append(("  model/renderer rebuilds during those resets", float(sim.builds - builds)))
    lay = iter([EpisodeSpec("stack_green_on_red", "layout", 1 + s % 5, s) for s in range(10 * n)])
    for _ in range(10):  # warm the structure cache (one build per distractor count)
        sim.reset(next(lay))
    rows.append(
        (
            "TabletopSim.reset (layout, cached structures)",
            _median_ms(lambda: sim.reset(next(lay)), n),
        )
    )
    rows.append(("  structures compiled in total", float(sim.builds)))
    t = time.perf_counter()
    TabletopSim()
    rows.append(("TabletopSim() construction (model + renderer)", 1e3 * (time.perf_counter() - t)))
    return rows


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("-n", type=int, default=300, help="timed calls per row")
    p.add_argument("--out", default=None, help="write the markdown table here")
    a = p.parse_args()
    torch.set_num_threads(1)
    rows = bench(a.n)
    md = "| measurement | median ms (count) |\n|---|---|\n" + "\n".join(
        f"| {name} | {v:.2f} |"
        if "rebuild" not in name and "compiled" not in name
        else f"| {name} | {int(v)} |"
        for name, v in rows
    )
    print(md)
    if a.out:
        with open(a.out, "w") as f:
            f.write(md + "\n")


if __name__ == "__main__":
    main()
