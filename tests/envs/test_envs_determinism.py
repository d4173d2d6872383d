"""Same (task, dimension, level, seed) => identical images, states and instructions, across processes."""

import hashlib
import json
import subprocess
import sys

from t3vf_rl.envs import EpisodeSpec, TabletopSim, expert_command

SPECS = [
    ("push_green_to_zone", "noise", 4, 3),
    ("put_blue_on_plate", "layout", 5, 1),
    ("lift_red", "language", 5, 2),
    ("stack_blue_on_green", "camera+light+background+robot", 3, 9),
]


def fingerprint(sim: TabletopSim) -> list[str]:
    out = []
    for task, dim, level, seed in SPECS:
        h = hashlib.sha256()
        obs = sim.reset(EpisodeSpec(task, dim, level, seed))
        h.update(obs["instruction"].encode())
        for _ in range(6):
            h.update(obs["image"].tobytes())
            h.update(obs["state"].tobytes())
            obs, *_ = sim.step(expert_command(sim))
        out.append(h.hexdigest())
    return out


def test_same_spec_same_episode_in_process(sim):
    first = fingerprint(sim)
    assert fingerprint(sim) == first  # after other episodes ran in between
    assert fingerprint(TabletopSim()) == first  # a fresh simulator


def test_same_spec_same_episode_across_processes(sim):
    here = __file__.rsplit("/", 1)[0]
    code = (
        f"import json, sys; sys.path.insert(0, {here!r}); "
        "from test_envs_determinism import fingerprint; from t3vf_rl.envs import TabletopSim; "
        "print(json.dumps(fingerprint(TabletopSim())))"
    )
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stderr[-2000:]
    assert json.loads(res.stdout.strip().splitlines()[-1]) == fingerprint(sim)
