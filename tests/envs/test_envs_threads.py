"""The EGL context of an env is not bound to the thread that built it (Ray actors, thread evaluators)."""

import threading

import torch

from t3vf_rl.envs import ScriptedExpert, TabletopEnv
from t3vf_rl.envs.perturbations import EpisodeSpec

SPECS = [EpisodeSpec("lift_red", "light", 3, seed=0), EpisodeSpec("push_blue_to_zone", "layout", 5, seed=1)]


def _rollout(env: TabletopEnv) -> torch.Tensor:
    env.set_episodes(SPECS)
    frames = []
    for _ in SPECS:
        td = env.rollout(12, ScriptedExpert(env), break_when_any_done=True)
        frames.append(td["next", "observation", "image"])
    return torch.cat(frames)


def _in_thread(fn):
    out, err = [], []

    def run():
        try:
            out.append(fn())
        except Exception as e:  # surfaced in the main thread below
            err.append(e)

    t = threading.Thread(target=run)
    t.start()
    t.join()
    if err:
        raise err[0]
    return out[0]


def test_env_built_in_one_thread_steps_and_renders_in_another():
    ref_env = TabletopEnv(episodes=SPECS)
    ref = _rollout(ref_env)
    env = TabletopEnv(episodes=SPECS)  # built (renderer, EGL context) in the main thread
    frames = _in_thread(lambda: _rollout(env))  # stepped + rendered in another: used to raise EGL_BAD_ACCESS
    assert torch.equal(frames, ref)
    # back to the main thread, and a render in a third thread: still usable
    assert torch.equal(_rollout(env), ref)
    env.sim.reset(SPECS[0])
    img = _in_thread(lambda: env.sim.render_clean().copy())
    assert img.shape == (64, 64, 3) and img.any()
    env.close()
    ref_env.close()


def test_two_envs_render_concurrently_in_two_threads():
    envs = [TabletopEnv(episodes=SPECS) for _ in range(2)]
    ref = _rollout(TabletopEnv(episodes=SPECS))
    results: list = [None, None]

    def run(i):
        results[i] = _rollout(envs[i])

    threads = [threading.Thread(target=run, args=(i,)) for i in range(2)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert all(r is not None and torch.equal(r, ref) for r in results)
