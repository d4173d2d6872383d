"""Fast subset of the expert-success measurement (full table: t3vf-rl evaluate-experts)."""

import pytest

from t3vf_rl.envs import DIMENSIONS, TASKS, EpisodeSpec
from t3vf_rl.envs.evaluate_experts import run_expert


@pytest.mark.parametrize("task", list(TASKS))
def test_expert_clean_and_level3(sim, task):
    results = [run_expert(sim, EpisodeSpec(task, "clean", 0, s)) for s in range(3)]
    results += [run_expert(sim, EpisodeSpec(task, d, 3, 7)) for d in DIMENSIONS]
    assert all(ok for ok, _ in results), results
    assert max(n for _, n in results) <= TASKS[task].horizon


@pytest.mark.slow
@pytest.mark.parametrize("task", list(TASKS))
def test_expert_level5(sim, task):
    for d in DIMENSIONS:
        ok = [run_expert(sim, EpisodeSpec(task, d, 5, s))[0] for s in range(10)]
        assert sum(ok) >= 8, (d, ok)
