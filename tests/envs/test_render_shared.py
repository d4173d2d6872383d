"""The shared-GL-context renderer draws exactly what ``mujoco.Renderer`` draws, in any thread."""

from __future__ import annotations

import threading

import mujoco
import numpy as np

from t3vf_rl.envs import EpisodeSpec, TabletopSim, expert_command
from t3vf_rl.envs.render import SharedContextRenderer, release_gl_context


def _stock(sim: TabletopSim) -> np.ndarray:
    r = mujoco.Renderer(sim.model, sim.image_size, sim.image_size)  # its own GL context
    try:
        r.update_scene(sim.data, camera=sim._s.h.camera)
        return r.render().copy()
    finally:
        r.close()
        release_gl_context()


def test_shared_context_renders_are_bit_identical_to_mujoco_renderer():
    sims = [TabletopSim(image_size=64) for _ in range(3)]
    specs = [EpisodeSpec("lift_red", "light", 3, seed=1), EpisodeSpec("put_red_on_plate", "camera", 2, seed=4),
             EpisodeSpec("push_blue_to_zone", "background", 4, seed=2)]
    try:
        assert all(isinstance(s.renderer, SharedContextRenderer) for s in sims)
        for sim, spec in zip(sims, specs, strict=True):
            sim.reset(spec)
        for _ in range(3):  # interleaved: every renderer draws into its own buffer of the one context
            for sim in sims:
                sim.step(expert_command(sim))
                got = sim.render_clean()
                want = _stock(sim)
                np.testing.assert_array_equal(got, want)
                assert want.std() > 1
    finally:
        for sim in sims:
            sim.close()


def test_renders_from_several_threads_at_once():
    sims = [TabletopSim(image_size=32) for _ in range(2)]
    for i, sim in enumerate(sims):
        sim.reset(EpisodeSpec("lift_red", "clean", 0, seed=i))
    want = [sim.render_clean().copy() for sim in sims]
    out: dict[int, list[np.ndarray]] = {0: [], 1: []}

    def work(i: int) -> None:
        for _ in range(20):
            out[i].append(sims[i].render_clean().copy())

    threads = [threading.Thread(target=work, args=(i,)) for i in range(2)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    try:
        for i in range(2):
            assert len(out[i]) == 20 and all(np.array_equal(img, want[i]) for img in out[i])
    finally:
        for sim in sims:
            sim.close()
