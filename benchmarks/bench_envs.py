"""Speed of the tabletop envs: step (with one 64x64 render), reset, perturbation switching.

Run ``python benchmarks/bench_envs.py`` (prints a markdown table; ``--out`` writes it).
``--batched N`` also times N envs stepped as a ``SerialEnv`` of ``TabletopEnv`` against one
``BatchedTabletopEnv``, alternating rounds in one run, in thread CPU time.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch

from t3vf_rl import keys
from t3vf_rl.envs import DIMENSIONS, BatchedTabletopEnv, EpisodeSpec, TabletopEnv, TabletopSim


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


def bench_batched(num_envs: int = 8, rounds: int = 10, steps: int = 20) -> list[tuple[str, float]]:
    """Thread CPU ms per ``step_and_maybe_reset`` of ``num_envs`` envs: SerialEnv vs the batched env.

    The two alternate ``rounds`` times, ``steps`` steps each, on the same free-running episodes and
    the same random actions; the median over rounds of each round's mean is reported. Thread CPU
    time, not wall time: other jobs on a shared machine slow the wall clock of both alike only on average.
    """
    from torchrl.envs import SerialEnv

    serial = SerialEnv(num_envs, lambda: TabletopEnv("put_red_on_plate"))
    batched = BatchedTabletopEnv(num_envs, "put_red_on_plate")
    envs = {"serial": serial, "batched": batched}
    tds = {}
    for name, env in envs.items():
        env.set_seed(0)
        tds[name] = env.reset()
    gen = torch.Generator().manual_seed(0)
    per_step: dict[str, list[float]] = {name: [] for name in envs}
    for _ in range(rounds):
        actions = torch.rand(steps, num_envs, 4, generator=gen) * 2 - 1
        for name, env in envs.items():  # alternating: drifts of the machine hit both
            td = tds[name]
            t = time.thread_time()
            for a in actions:
                td = env.step_and_maybe_reset(td.set(keys.ACTION_KEY, a))[1]
            per_step[name].append(1e3 * (time.thread_time() - t) / steps)
            tds[name] = td
    for env in envs.values():
        env.close()
    rows = [(f"SerialEnv({num_envs}) of TabletopEnv.step_and_maybe_reset (thread CPU)",
             float(np.median(per_step["serial"]))),
            (f"BatchedTabletopEnv({num_envs}).step_and_maybe_reset (thread CPU)",
             float(np.median(per_step["batched"])))]
    return rows


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("-n", type=int, default=300, help="timed calls per row")
    p.add_argument("--out", default=None, help="write the markdown table here")
    p.add_argument("--batched", type=int, default=0, metavar="N",
                   help="also time N envs: SerialEnv vs BatchedTabletopEnv (0: off)")
    p.add_argument("--only-batched", action="store_true", help="time only the --batched comparison")
    a = p.parse_args()
    torch.set_num_threads(1)
    rows = [] if a.only_batched else bench(a.n)
    if a.batched or a.only_batched:
        rows += bench_batched(a.batched or 8)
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
