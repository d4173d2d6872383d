"""The dynamics family: shifts, pools, levels, sets, env behaviour and the shift-aware expert."""

import math

import numpy as np
import pytest

from t3vf_rl.envs import (
    ALL_DIMENSIONS,
    DIMENSIONS,
    DYNAMICS_DIMENSIONS,
    EPISODE_SET_NAMES,
    TASKS,
    DynamicsShift,
    EpisodeSpec,
    get_episode_set,
    sample_episode,
    select_episodes,
)
from t3vf_rl.envs.dynamics import (
    BIAS_PER_LEVEL,
    GAIN_PER_LEVEL,
    LATENCY_STEPS_PER_LEVEL,
    ROTATION_DEG_PER_LEVEL,
    DelayLine,
    sample_dynamics,
)
from t3vf_rl.envs.evaluate_experts import run_expert
from t3vf_rl.envs.experts import MAX_DELTA, expert_action, expert_command

TASK = "put_red_on_plate"


def _magnitude(dim: str, s: DynamicsShift) -> float:
    """The magnitude m a shift was drawn with (inverts the formulas of envs.dynamics)."""
    if dim == "latency":
        return s.delay / LATENCY_STEPS_PER_LEVEL
    if dim == "bias":
        return math.hypot(*s.bias) / BIAS_PER_LEVEL
    if dim == "gain":
        return (s.gain - 1.0) / GAIN_PER_LEVEL
    return abs(s.rotation_deg) / ROTATION_DEG_PER_LEVEL


def _direction(dim: str, s: DynamicsShift) -> float:
    """The level-independent choice of a shift: sign of the rotation, angle of the bias (latency, gain: none)."""
    if dim in ("latency", "gain"):
        return 0.0
    if dim == "bias":
        return math.atan2(s.bias[1], s.bias[0])
    return math.copysign(1.0, s.rotation_deg)


def test_dimension_names():
    assert ALL_DIMENSIONS == (*DIMENSIONS, *DYNAMICS_DIMENSIONS)
    assert len(DYNAMICS_DIMENSIONS) >= 3 and not set(DIMENSIONS) & set(DYNAMICS_DIMENSIONS)
    for d in DYNAMICS_DIMENSIONS:
        EpisodeSpec(TASK, d, 3, 0)
    with pytest.raises(ValueError, match="'latency'"):  # the hint names the dynamics dims
        EpisodeSpec(TASK, "latnecy", 3, 0)


def test_sampling_is_deterministic_and_only_dynamics_dims_get_a_shift():
    for d in DYNAMICS_DIMENSIONS:
        a = sample_episode(EpisodeSpec(TASK, d, 4, 11))
        assert a.dynamics is not None and a.dynamics == sample_episode(EpisodeSpec(TASK, d, 4, 11)).dynamics
    for d in ("clean", *DIMENSIONS):
        lv = 0 if d == "clean" else 3
        assert sample_episode(EpisodeSpec(TASK, d, lv, 11)).dynamics is None


@pytest.mark.parametrize("dim", DYNAMICS_DIMENSIONS)
def test_levels_monotone_same_direction_and_pools_disjoint(dim):
    for seed in range(20):
        ev = [sample_dynamics(seed, (dim,), lv, "eval") for lv in range(1, 6)]
        tr = [sample_dynamics(seed, (dim,), lv, "train") for lv in range(1, 6)]
        m_ev = [_magnitude(dim, s) for s in ev]
        m_tr = [_magnitude(dim, s) for s in tr]
        for lv, (me, mt) in enumerate(zip(m_ev, m_tr, strict=True), start=1):
            # eval m ~ U(L-.25, L+.25), train m ~ U(L-.75, L-.25): interleaved, never equal
            assert lv - 0.25 <= me <= lv + 0.25 and lv - 0.75 <= mt <= lv - 0.25
        assert m_ev == sorted(m_ev) and m_tr == sorted(m_tr)
        # a higher level is the same shift, only larger
        dirs = [_direction(dim, s) for s in ev]  # atan2 of r*(cos, sin) rounds: 1e-12
        assert max(dirs) - min(dirs) < 1e-12
    signs = {_direction(dim, sample_dynamics(s, (dim,), 3, "eval")) for s in range(40)}
    assert len(signs) > 1 or dim in ("latency", "gain")  # both signs / many directions are drawn


def test_composition_keeps_each_dimensions_draw():
    both = sample_episode(EpisodeSpec(TASK, "camera+bias", 3, 5))
    cam = sample_episode(EpisodeSpec(TASK, "camera", 3, 5))
    bias = sample_episode(EpisodeSpec(TASK, "bias", 3, 5))
    np.testing.assert_array_equal(both.camera.pos, cam.camera.pos)
    assert both.dynamics == bias.dynamics
    three = sample_episode(EpisodeSpec(TASK, "latency+bias+rotation", 3, 5)).dynamics
    assert three.bias == bias.dynamics.bias
    assert three.delay == sample_episode(EpisodeSpec(TASK, "latency", 3, 5)).dynamics.delay
    assert three.rotation_deg == sample_episode(EpisodeSpec(TASK, "rotation", 3, 5)).dynamics.rotation_deg


def test_compensate_inverts_apply_inside_the_box():
    rng = np.random.default_rng(0)
    exact = 0
    for _ in range(300):
        s = DynamicsShift(
            gain=float(rng.uniform(0.6, 1.7)),
            bias=(*rng.uniform(-0.25, 0.25, 2), 0.0),
            rotation_deg=float(rng.uniform(-50, 50)),
        )
        a = np.r_[rng.uniform(-1, 1, 3), rng.uniform(-1, 1)]
        c = s.compensate(a)
        assert c.dtype == np.float32 and np.all(np.abs(c) <= 1.0) and c[3] == np.float32(a[3])
        got = s.apply(c.astype(np.float64))[:3]
        # attained = t * intended for one t in [0, 1] (direction kept); float32 command -> 1e-5
        t = float(got @ a[:3] / (a[:3] @ a[:3]))
        assert 0.0 <= t <= 1.0 + 1e-5
        np.testing.assert_allclose(got, t * a[:3], atol=1e-5)
        if t > 1 - 1e-5:
            exact += 1
        else:  # t < 1 only when a command component saturates
            assert np.abs(c[:3]).max() > 1 - 1e-5
    assert exact > 50


def test_delay_line_executes_every_command_late():
    rng = np.random.default_rng(1)
    for delay in (0.0, 0.5, 1.0, 2.3):
        line = DelayLine(delay)
        cmds = rng.uniform(-1, 1, (12, 3))
        done = np.stack([line.push(c) for c in cmds] + [line.push(np.zeros(3)) for _ in range(4)])
        # nothing is lost: all that was commanded is executed once the line drains (float64 sums)
        np.testing.assert_allclose(done.sum(0), cmds.sum(0), atol=1e-12)
        k, f = int(delay), delay - int(delay)
        np.testing.assert_allclose(done[k + 1], (1 - f) * cmds[1] + f * cmds[0], atol=1e-12)
    line = DelayLine(1.5)
    line.push(np.ones(3))
    np.testing.assert_allclose(line.pending(), np.ones(3))  # nothing of it has acted yet
    with pytest.raises(ValueError, match="delay must be"):
        DelayLine(-1.0)


def test_env_applies_the_shift_and_clean_env_is_untouched(sim):
    a = np.array([0.4, -0.3, 0.2, -1.0])
    moves = {}
    for dim in ("clean", "camera", "bias", "rotation", "gain"):
        spec = EpisodeSpec(TASK, dim, 0 if dim == "clean" else 4, 3)
        sim.reset(spec)
        h = sim.handles
        before = sim.data.mocap_pos[h.mocap_id].copy()
        sim.step(a)
        moves[dim] = (sim.data.mocap_pos[h.mocap_id] - before) / MAX_DELTA
        shift = sim.config.dynamics
        want = a[:3] if shift is None else shift.apply(a)[:3]
        np.testing.assert_allclose(moves[dim], want, atol=1e-9)  # float64 arithmetic
    np.testing.assert_allclose(moves["clean"], a[:3], atol=1e-9)
    for d in ("bias", "rotation", "gain"):
        assert np.abs(moves[d] - a[:3]).max() > 0.02, d
    # latency: the first command moves nothing for floor(delay) steps, then all of it arrives
    spec = EpisodeSpec(TASK, "latency", 4, 3)
    sim.reset(spec)
    delay = sim.config.dynamics.delay
    assert delay > 1.0
    start = sim.data.mocap_pos[sim.handles.mocap_id].copy()
    sim.step(a)
    np.testing.assert_allclose(sim.data.mocap_pos[sim.handles.mocap_id], start, atol=1e-12)
    for _ in range(int(delay) + 1):
        sim.step(np.array([0.0, 0.0, 0.0, -1.0]))
    np.testing.assert_allclose((sim.data.mocap_pos[sim.handles.mocap_id] - start) / MAX_DELTA, a[:3], atol=1e-9)


def test_shift_is_invisible_in_the_first_frame(sim):
    clean = sim.reset(EpisodeSpec(TASK, "clean", 0, 4))
    for d in DYNAMICS_DIMENSIONS:
        obs = sim.reset(EpisodeSpec(TASK, d, 5, 4))
        np.testing.assert_array_equal(obs["image"], clean["image"])
        np.testing.assert_array_equal(obs["state"], clean["state"])


def test_expert_compensates(sim):
    for d in ("bias", "rotation", "gain"):
        sim.reset(EpisodeSpec(TASK, d, 5, 2))
        intended = expert_action(sim.task, sim.scene_state())
        sent = expert_command(sim)
        assert np.abs(sent - intended).max() > 1e-3, d  # the label is the compensated command
        shift = sim.config.dynamics
        got, want = shift.apply(sent)[:3], intended[:3].astype(np.float64)
        t = float(got @ want / (want @ want))  # < 1 where the intended motion needs |command| > 1
        assert 0.5 < t <= 1 + 1e-5, (d, t)
        np.testing.assert_allclose(got, t * want, atol=1e-5)  # float32 command


@pytest.mark.parametrize("task", list(TASKS))
def test_expert_succeeds_under_every_shift_at_level5(sim, task):
    for d in DYNAMICS_DIMENSIONS:
        ok, n = run_expert(sim, EpisodeSpec(task, d, 5, 20016))
        assert ok and n <= TASKS[task].horizon, (d, n)


def test_expert_looks_ahead_under_latency(sim):
    # the expert's command plans from where the hand will be once the commands in flight acted
    sim.reset(EpisodeSpec(TASK, "latency", 5, 2))
    for _ in range(3):
        sim.step(expert_command(sim))
    naive = expert_action(sim.task, sim.scene_state())
    assert np.abs(sim._delay.pending()).max() > 0.1
    assert np.abs(expert_command(sim)[:3] - naive[:3]).max() > 0.1
    ok = [run_expert(sim, EpisodeSpec(t, "latency", 5, 20017))[0] for t in TASKS]
    assert all(ok), ok


def test_gain_defeats_the_uncompensated_expert_at_level5_and_not_at_level1(sim):
    """Why ``gain`` is in the family: a closed loop that does not know the gain overshoots and fails at L5."""
    def uncompensated(task, level):
        sim.reset(EpisodeSpec(task, "gain", level, 20016))
        while True:
            _, _, terminated, truncated = sim.step(expert_action(sim.task, sim.scene_state()))
            if terminated or truncated:
                return terminated
    assert sum(uncompensated(t, 5) for t in TASKS) <= 1  # a push may still end in its zone
    assert all(uncompensated(t, 1) for t in TASKS)


def test_sets_sizes_pools_pairing_and_disjoint_seeds():
    ev = get_episode_set("eval-dynamics")
    assert len(ev) == len(set(ev)) == len(DYNAMICS_DIMENSIONS) * 8 * 5 * 4 and {e.pool for e in ev} == {"eval"}
    assert {e.dimension for e in ev} == set(DYNAMICS_DIMENSIONS)
    for d in DYNAMICS_DIMENSIONS:
        assert get_episode_set(f"eval-{d}") == select_episodes(ev, dimensions=d)
        assert len(get_episode_set(f"validation-{d}")) == 160
        assert len(get_episode_set(f"train-{d}")) == 1000
    assert {e.pool for e in get_episode_set("validation-dynamics")} == {"train"}
    assert {e.pool for e in get_episode_set("train-dynamics")} == {"train"}
    for shifted, clean in (("eval-dynamics", "clean-dynamics"),
                           ("validation-dynamics", "clean-validation-dynamics")):
        pairs = {(e.task, e.seed) for e in get_episode_set(shifted)}
        assert pairs == {(e.task, e.seed) for e in get_episode_set(clean)}
    # the visual family is unchanged: eval is still 1120 episodes of the seven visual dims
    assert len(get_episode_set("eval")) == 1120
    assert {e.dimension for e in get_episode_set("eval")} == set(DIMENSIONS)
    dyn = {"eval": "eval-dynamics", "val": "validation-dynamics", "train": "train-dynamics"}
    seeds = {k: {e.seed for e in get_episode_set(v)} for k, v in dyn.items()}
    assert not seeds["eval"] & seeds["val"] and not (seeds["eval"] | seeds["val"]) & seeds["train"]
    visual = set()
    for name in EPISODE_SET_NAMES:
        eps = get_episode_set(name)
        if not any(e.dimension in DYNAMICS_DIMENSIONS for e in eps) and "dynamics" not in name:
            visual |= {e.seed for e in eps}
    assert not visual & (seeds["eval"] | seeds["val"] | seeds["train"])


@pytest.mark.parametrize("name", ["t3vf_rl.envs.dynamics", "t3vf_rl.envs.dynamics_sets", "t3vf_rl.envs.dynamics_sheet",
                                  "t3vf_rl.eval.motion_panel"])
def test_doctests(name):
    import doctest
    import importlib

    result = doctest.testmod(importlib.import_module(name), optionflags=doctest.NORMALIZE_WHITESPACE)
    assert result.attempted > 0 and result.failed == 0
