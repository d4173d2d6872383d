"""Benchmark sets: sizes, determinism, disjoint seeds, subset selection; renderer reuse."""

import pytest

from t3vf_rl.envs import (
    DIMENSIONS,
    EPISODE_SET_NAMES,
    TASKS,
    EpisodeSpec,
    get_episode_set,
    select_episodes,
)


def test_eval_set_size_and_determinism():
    ev = get_episode_set("eval")
    assert ev == get_episode_set("eval")
    assert len(ev) == len(set(ev)) == 7 * 8 * 5 * 4
    for d in DIMENSIONS:
        sub = select_episodes(ev, dimensions=d)
        assert len(sub) >= 150 and sub == get_episode_set(f"eval-{d}")
    assert {e.pool for e in ev} == {"eval"}


def test_clean_is_paired_with_eval_and_seeds_disjoint_from_validation_and_train():
    ev, clean = get_episode_set("eval"), get_episode_set("clean")
    assert len(clean) == 160 and {e.dimension for e in clean} == {"clean"}
    assert {(e.task, e.seed) for e in ev} == {(e.task, e.seed) for e in clean}
    seeds = {n: {e.seed for e in get_episode_set(n)} for n in ("eval", "validation", "train-clean")}
    seeds["validation-perturbed"] = {e.seed for e in get_episode_set("validation-perturbed")}
    seeds["train-perturbed"] = {e.seed for e in get_episode_set("train-perturbed")}
    assert not seeds["eval"] & (seeds["validation"] | seeds["validation-perturbed"])
    assert not (seeds["eval"] | seeds["validation"] | seeds["validation-perturbed"]) & (
        seeds["train-clean"] | seeds["train-perturbed"]
    )
    assert {e.pool for e in get_episode_set("train-perturbed")} == {"train"}


def test_select_episodes():
    ev = get_episode_set("eval")
    sub = select_episodes(ev, dimensions="noise", levels=[1, 5], tasks="lift_red")
    assert len(sub) == 8 and {e.level for e in sub} == {1, 5}
    assert sub == [e for e in ev if e in sub]  # order kept
    assert select_episodes(ev) == ev
    with pytest.raises(ValueError, match="--dimensions: invalid value 'nosie'; did you mean 'noise'"):
        select_episodes(ev, dimensions="nosie")
    with pytest.raises(ValueError, match="--levels: invalid value 0"):
        select_episodes(ev, levels=0)  # the eval set has no clean level


def test_all_names_build():
    for name in EPISODE_SET_NAMES:
        eps = get_episode_set(name)
        assert eps and all(isinstance(e, EpisodeSpec) for e in eps)
        assert {e.task for e in eps} == set(TASKS)


def test_switching_perturbations_keeps_renderer(sim):
    sim.reset(EpisodeSpec("lift_red"))
    renderer, builds = sim.renderer, sim.builds
    for d in ("camera", "robot", "language", "light", "background", "noise", "camera+light"):
        for level in (1, 5):
            sim.reset(EpisodeSpec("lift_red", d, level, 0))
            assert sim.renderer is renderer
    assert sim.builds == builds
    sim.reset(EpisodeSpec("lift_red", "layout", 2, 0))  # new structure: one build, then cached
    assert sim.renderer is not renderer and sim.builds == builds + 1
    sim.reset(EpisodeSpec("lift_red"))
    sim.reset(EpisodeSpec("lift_red", "layout", 2, 1))
    assert sim.renderer is not renderer and sim.builds == builds + 1
