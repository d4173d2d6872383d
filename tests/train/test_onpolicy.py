"""On-policy (DAgger) data: the batched recorder, the beta mix, collect --policy and ttt-meta on it, end to end."""

from __future__ import annotations

import json

import pytest
import torch
from mocks import CountingVLAEnv
from torchrl.envs import SerialEnv

from t3vf_rl import keys as K
from t3vf_rl.cli import collect as cli_collect
from t3vf_rl.cli import train as cli_train
from t3vf_rl.modules.checkpoint import load_checkpoint, save_checkpoint
from t3vf_rl.modules.reference import ReferenceVF, ReferenceVFConfig
from t3vf_rl.train.bc import TrainConfig, train
from t3vf_rl.train.collect import CollectConfig, collect, episode_specs, rollout_episodes
from t3vf_rl.train.config import MetaConfig
from t3vf_rl.train.dataset import DemoDataset
from t3vf_rl.train.onpolicy import (
    EXPERT_EXECUTED_KEY,
    POLICY_ACTION_KEY,
    DAggerPolicy,
    collect_onpolicy,
    record_episodes,
)

LENGTHS = (3, 6, 4, 9)


def _counting_env():
    return SerialEnv(2, [lambda: CountingVLAEnv(lengths=LENGTHS), lambda: CountingVLAEnv(lengths=LENGTHS[::-1])])


def _state_policy(td):  # deterministic, so two rollouts see the same actions
    return td.set(K.ACTION_KEY, td[K.STATE_KEY].clone() * 0.01)


def test_record_episodes_equals_rollout_episodes():
    """The batched recorder yields the per-env loop's episodes, in the same order, row for row."""
    want = list(rollout_episodes(_counting_env(), _state_policy, [3, 4]))
    got = list(record_episodes(_counting_env(), _state_policy, [3, 4], horizon=max(LENGTHS)))
    assert [w[0] for w in want] == [g[0] for g in got] and len(got) == 7
    for (_, a), (_, b) in zip(want, got, strict=True):
        for key in (K.IMAGE_KEY, K.STATE_KEY, "action", "success", "step", "has_action"):
            assert torch.equal(a[key], b[key]), key  # the same values copied: bitwise


def test_record_episodes_refuses_an_episode_past_the_horizon():
    with pytest.raises(RuntimeError, match="horizon=4"):
        list(record_episodes(_counting_env(), _state_policy, [2, 2], horizon=4))


class _Env:  # what DAggerPolicy hands to its expert
    pass


@pytest.mark.parametrize("beta", [0.0, 0.5, 1.0])
def test_dagger_policy_labels_with_the_expert_and_mixes_with_beta(beta):
    n = 400
    expert = torch.arange(4.0).expand(n, 4)

    def policy(td):
        return td.set(K.ACTION_KEY, -torch.ones(n, 4))

    mix = DAggerPolicy(_Env(), policy, beta=beta, seed=0, expert=lambda env: expert)
    from tensordict import TensorDict

    td = mix(TensorDict({}, batch_size=[n]))
    executed, label, chosen = td[K.ACTION_KEY], td["t3vf", "expert_action"], td[EXPERT_EXECUTED_KEY]
    assert torch.equal(label, expert) and torch.equal(td[POLICY_ACTION_KEY], -torch.ones(n, 4))
    assert torch.equal(executed[chosen], expert[chosen]) and bool((executed[~chosen] == -1).all())
    frac = chosen.float().mean().item()
    assert frac == pytest.approx(beta, abs=0.08)  # 400 Bernoulli draws: 3.2 standard deviations at 0.5


def test_dagger_policy_refuses_a_bad_beta():
    with pytest.raises(ValueError, match="beta=1.5"):
        DAggerPolicy(_Env(), _state_policy, beta=1.5)


def test_collect_dimensions_choose_the_perturbed_episodes():
    cfg = CollectConfig(tasks=["lift_red"], episodes_per_task=6, pool="train", clean_fraction=0.0,
                        dimensions=["camera", "light+noise"])
    assert [(s.dimension, s.level) for s in episode_specs(cfg)] == [
        ("camera", 1), ("light+noise", 2), ("camera", 3), ("light+noise", 4), ("camera", 5), ("light+noise", 1)]
    # few episodes per task, any number of dimensions: every (dimension, level) pair is covered across tasks
    for dims in (["bias", "rotation", "latency"], ["camera"] * 5, ["camera", "light"] * 5):
        cfg = CollectConfig(tasks=["all"], episodes_per_task=5, pool="train", clean_fraction=0.2, dimensions=dims)
        pairs = {(s.dimension, s.level) for s in episode_specs(cfg) if s.dimension != "clean"}
        assert pairs == {(d, lv) for d in dims for lv in range(1, 6)}, dims
    default = CollectConfig(tasks=["lift_red"], episodes_per_task=7, pool="train", clean_fraction=0.0)
    from t3vf_rl.envs import DIMENSIONS

    assert [s.dimension for s in episode_specs(default)] == list(DIMENSIONS)  # as before the option


@pytest.fixture(scope="module")
def onpolicy(tmp_path_factory):
    """A tiny untrained checkpoint's rollouts (it fails) with beta = 0.25, and a tiny expert dataset."""
    root = tmp_path_factory.mktemp("onpolicy")
    torch.manual_seed(0)
    save_checkpoint(ReferenceVF(ReferenceVFConfig.tiny(image_size=64, max_instruction_length=64)), root / "tiny")
    meta = collect_onpolicy(CollectConfig(output=str(root / "data"), tasks=["lift_red"], episodes_per_task=2,
                                          pool="train", clean_fraction=0.5, num_envs=2, policy=str(root / "tiny"),
                                          beta=0.25, seed=3, progress=False))
    demos = collect(CollectConfig(output=str(root / "demos"), tasks=["lift_red"], episodes_per_task=2, num_envs=2,
                                  progress=False))
    assert demos["num_episodes"] == 2
    return root, meta


def test_collect_policy_writes_labelled_rollouts_and_keeps_failures(onpolicy):
    root, meta = onpolicy
    assert meta["num_episodes"] == 2 and meta["num_dropped"] == 0
    assert meta["config"]["kind"] == "onpolicy" and meta["config"]["policy"] == str(root / "tiny")
    data = DemoDataset(root / "data")
    lines = [json.loads(x) for x in (root / "data" / "episodes.jsonl").read_text().splitlines()]
    assert sorted(x["dimension"] for x in lines) == ["camera", "none"] and all(x["onpolicy"] for x in lines)
    assert not all(x["success"] for x in lines)  # an untrained policy: failed episodes are kept
    rows = data.steps[data.action_rows]
    chosen = rows["expert_executed"]
    assert 0 < chosen.float().mean() < 1
    # executed the expert: the executed action is the label; otherwise the policy's own (a different one)
    assert torch.equal(rows["executed_action"][chosen], rows["action"][chosen])
    assert bool((rows["executed_action"][~chosen] != rows["action"][~chosen]).any(-1).all())
    for e, info in enumerate(lines):
        assert info["expert_fraction"] == pytest.approx(float(data.episode(e)["expert_executed"][:-1].float().mean()),
                                                        abs=1e-4)


def test_ttt_meta_trains_on_onpolicy_data_with_a_base_dataset(onpolicy, tmp_path):
    """a) + b) end to end at tiny size: ttt-meta batches from the rollouts, plain batches from the demos."""
    root, _ = onpolicy
    common = dict(dataset=str(root / "data"), init_checkpoint=str(root / "tiny"), objective="ttt-meta", steps=2,
                  batch_size=4, warmup_steps=1, meta=MetaConfig(episodes=2, inner_pairs=2, outer_steps=2),
                  held_out=0.0, eval_episodes=0, tensorboard=False, progress=False)
    with_demos = train(TrainConfig(output=str(tmp_path / "a"), base_dataset=str(root / "demos"), **common))
    alone = train(TrainConfig(output=str(tmp_path / "b"), **common))
    assert with_demos["base_dataset"]["num_episodes"] == 2 and "base_dataset" not in alone
    assert with_demos["ttt"]["group"] == "image_queries" and with_demos["ttt"]["optimizer"] == "nsgd"
    a = load_checkpoint(tmp_path / "a" / "model").state_dict()
    b = load_checkpoint(tmp_path / "b" / "model").state_dict()
    start = load_checkpoint(root / "tiny").state_dict()
    assert any(not torch.equal(a[k], start[k]) for k in a)  # it trained
    assert any(not torch.equal(a[k], b[k]) for k in a)  # the plain batches came from the other dataset
    meta = json.loads((tmp_path / "a" / "model" / "config.json").read_text())["metadata"]
    assert meta["ttt"]["batch_size"] == 2 and meta["train_config"]["base_dataset"] == str(root / "demos")


def _one_line_error(capsys, rc, message):
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and message in err[0], err


@pytest.mark.parametrize("argv, message", [
    (["--beta", "0.3"], "--beta: got 0.3 without --policy"),
    (["--policy", "tabletop-met"], "--policy: invalid value 'tabletop-met'; did you mean 'tabletop-meta'?"),
    (["--policy", "tabletop-meta", "--beta", "1.5"], "--beta: got 1.5"),
    (["--dimensions", "camera"], "--dimensions: got ['camera'] with --pool none"),
    (["--pool", "train", "--dimensions", "camra"], "--dimensions: Unknown dimension 'camra'"),
])
def test_collect_onpolicy_options_are_checked(argv, message, tmp_path, capsys):
    rc = cli_collect.main(["--output", str(tmp_path / "out"), "--episodes-per-task", "1", *argv])
    _one_line_error(capsys, rc, message)
    assert not (tmp_path / "out").exists()


def test_train_base_dataset_is_checked(onpolicy, tmp_path, capsys):
    root, _ = onpolicy
    rc = cli_train.main(["--dataset", str(root / "data"), "--base-dataset", str(tmp_path / "none"),
                         "--output", str(tmp_path / "run")])
    _one_line_error(capsys, rc, "--base-dataset: ")
