"""Each perturbation changes what it should and nothing else; higher level => larger change."""

import difflib

import numpy as np
import pytest

from t3vf_rl.envs import DIMENSIONS, EpisodeSpec, expert_command, sample_episode
from t3vf_rl.envs.perturbations import _NOISE_KINDS, _VOCAB, _magnitude
from t3vf_rl.envs.scene import BACKGROUND_TEXTURES, DISTRACTOR_SHAPES

TASK = "stack_green_on_red"
SEEDS = (0, 1, 2)


def _snap(sim, spec, steps=0):
    obs = sim.reset(spec)
    imgs = [obs["image"].astype(np.float32)]
    for _ in range(steps):
        obs, *_ = sim.step(expert_command(sim))
        imgs.append(obs["image"].astype(np.float32))
    s = sim.scene_state()
    return {
        "img": np.stack(imgs),
        "state": obs["state"].copy(),
        "blocks": np.stack([s.blocks[n] for n in sorted(s.blocks)]),
        "targets": np.concatenate([s.plate, s.zone]),
        "instruction": obs["instruction"],
        "ndistr": len(sim.config.distractors),
    }


@pytest.mark.parametrize("dim", ["camera", "light", "background", "noise"])
def test_visual_dims_change_pixels_only(sim, dim):
    change = {}
    for level in (1, 3, 5):
        diffs = []
        for seed in SEEDS:
            clean = _snap(sim, EpisodeSpec(TASK, "clean", 0, seed), steps=3)
            pert = _snap(sim, EpisodeSpec(TASK, dim, level, seed), steps=3)
            # the sim evolves identically (same state after 3 expert steps) ...
            np.testing.assert_array_equal(pert["state"], clean["state"])
            np.testing.assert_array_equal(pert["blocks"], clean["blocks"])
            np.testing.assert_array_equal(pert["targets"], clean["targets"])
            assert pert["instruction"] == clean["instruction"]
            # ... while the pixels differ
            diffs.append(np.abs(pert["img"] - clean["img"]).mean())
        assert min(diffs) > 0.5, (dim, level, diffs)
        change[level] = float(np.mean(diffs))
    assert change[1] < change[3] < change[5], (dim, change)


def test_language_changes_only_instruction(sim):
    change = {}
    for level in (1, 3, 5):
        dist = []
        for seed in SEEDS:
            clean = _snap(sim, EpisodeSpec(TASK, "clean", 0, seed))
            pert = _snap(sim, EpisodeSpec(TASK, "language", level, seed))
            np.testing.assert_array_equal(pert["img"], clean["img"])
            np.testing.assert_array_equal(pert["state"], clean["state"])
            assert pert["instruction"] != clean["instruction"]
            dist.append(
                1 - difflib.SequenceMatcher(None, clean["instruction"], pert["instruction"]).ratio()
            )
        change[level] = float(np.mean(dist))
    assert change[1] < change[3] < change[5], change


def test_layout_moves_objects_not_robot(sim):
    change = {}
    for level in (1, 3, 5):
        moved, nd = [], []
        for seed in SEEDS:
            clean = _snap(sim, EpisodeSpec(TASK, "clean", 0, seed))
            pert = _snap(sim, EpisodeSpec(TASK, "layout", level, seed))
            np.testing.assert_array_equal(pert["state"], clean["state"])
            assert pert["instruction"] == clean["instruction"]
            d = np.linalg.norm(pert["blocks"][:, :2] - clean["blocks"][:, :2], axis=1)
            t = np.abs(pert["targets"] - clean["targets"])
            assert d.max() > 0.005 or t.max() > 0.005
            moved.append(d.mean() + t.mean())
            nd.append(pert["ndistr"])
        change[level] = (float(np.mean(moved)), float(np.mean(nd)))
    assert change[1][0] < change[3][0] < change[5][0], change
    assert change[1][1] < change[3][1] < change[5][1], change


def test_robot_changes_initial_gripper_only(sim):
    change = {}
    for level in (1, 3, 5):
        ds = []
        for seed in SEEDS:
            clean = _snap(sim, EpisodeSpec(TASK, "clean", 0, seed))
            pert = _snap(sim, EpisodeSpec(TASK, "robot", level, seed))
            np.testing.assert_array_equal(pert["blocks"], clean["blocks"])
            assert pert["instruction"] == clean["instruction"]
            ds.append(np.abs(pert["state"] - clean["state"]).sum())
        assert min(ds) > 0
        change[level] = float(np.mean(ds))
    assert change[1] < change[3] < change[5], change


def test_composition_applies_each_dimension():
    both = sample_episode(EpisodeSpec(TASK, "camera+light", 3, 5))
    cam = sample_episode(EpisodeSpec(TASK, "camera", 3, 5))
    light = sample_episode(EpisodeSpec(TASK, "light", 3, 5))
    np.testing.assert_array_equal(both.camera.pos, cam.camera.pos)
    np.testing.assert_array_equal(both.light_diffuse, light.light_diffuse)


def test_train_and_eval_pools_are_disjoint():
    rng = np.random.default_rng(0)
    for level in range(1, 6):
        tr = [_magnitude(level, "train", rng) for _ in range(200)]
        ev = [_magnitude(level, "eval", rng) for _ in range(200)]
        other_ev = [_magnitude(lv, "eval", rng) for lv in range(1, 6) for _ in range(50)]
        assert max(tr) < min(ev)
        assert not any(abs(t - e) < 1e-9 for t in tr for e in other_ev)
    assert not set(_NOISE_KINDS["train"]) & set(_NOISE_KINDS["eval"]) - {"motion_blur"}
    assert not set(BACKGROUND_TEXTURES["train"]) & set(BACKGROUND_TEXTURES["eval"])
    assert not set(DISTRACTOR_SHAPES["train"]) & set(DISTRACTOR_SHAPES["eval"])
    for word, syn in _VOCAB["train"].items():
        assert not set(syn) & set(_VOCAB["eval"][word]) - {word}
    # train-pool and eval-pool episodes differ for every dimension
    for dim in DIMENSIONS:
        a = sample_episode(EpisodeSpec(TASK, dim, 3, 0, pool="train"))
        b = sample_episode(EpisodeSpec(TASK, dim, 3, 0, pool="eval"))
        assert repr(a.__dict__ | {"spec": None, "pool": None}) != repr(
            b.__dict__ | {"spec": None, "pool": None}
        )
