"""Tiny end-to-end run (collect -> train -> save -> load -> act) and exact resume after interruption."""

from __future__ import annotations

import csv
import json

import pytest
import torch

from t3vf_rl.modules.checkpoint import load_checkpoint
from t3vf_rl.train.bc import TrainConfig, cosine_with_warmup, latest_checkpoint, train
from t3vf_rl.train.collect import CollectConfig, collect


@pytest.fixture(scope="module")
def demos(tmp_path_factory):
    out = tmp_path_factory.mktemp("demos") / "lift"
    meta = collect(CollectConfig(output=str(out), tasks=["lift_red"], episodes_per_task=2, num_envs=2, progress=False))
    assert meta["num_episodes"] == 2 and meta["num_transitions"] > 10
    return out


def _cfg(demos, out, **kw) -> TrainConfig:
    base = dict(
        dataset=str(demos), output=str(out), preset="tiny", steps=6, batch_size=4, warmup_steps=2,
        checkpoint_every=3, log_every=1, held_out=0.0, eval_episodes=0, tensorboard=False, progress=False,
    )
    base.update(kw)
    return TrainConfig(**base)


def test_end_to_end_collect_train_save_load_act(demos, tmp_path):
    from t3vf_rl.envs import EpisodeSpec
    from t3vf_rl.train.evaluate import evaluate_episodes

    summary = train(_cfg(demos, tmp_path / "run", steps=4))
    assert summary["steps"] == 4 and (tmp_path / "run" / "metrics.csv").exists()
    model = load_checkpoint(tmp_path / "run" / "model")
    res = evaluate_episodes(model, [EpisodeSpec("lift_red", "clean", 0, 7)], num_envs=1)
    assert res["episodes"] == 1 and res["per_episode"][0]["length"] >= 1
    meta = json.loads((tmp_path / "run" / "model" / "config.json").read_text())["metadata"]
    assert meta["steps"] == 4 and meta["train_config"]["preset"] == "tiny"


def test_resume_after_interruption_equals_uninterrupted(demos, tmp_path):
    train(_cfg(demos, tmp_path / "straight"))
    interrupted = _cfg(demos, tmp_path / "resumed", stop_after=3)
    summary = train(interrupted)
    assert summary["stopped_early"] and latest_checkpoint(tmp_path / "resumed").name == "step_0000003"
    train(_cfg(demos, tmp_path / "resumed"))  # resumes at step 3
    a = load_checkpoint(tmp_path / "straight" / "model").state_dict()
    b = load_checkpoint(tmp_path / "resumed" / "model").state_dict()
    assert all(torch.equal(a[k], b[k]) for k in a)

    def losses(run):
        with open(tmp_path / run / "metrics.csv") as f:
            return [(r["step"], r["loss"]) for r in csv.DictReader(f)]

    assert losses("straight") == losses("resumed") and len(losses("straight")) == 6


def test_shared_lr_ratio_freezes_or_slows_the_shared_weights_and_resumes(demos, tmp_path):
    train(_cfg(demos, tmp_path / "start", steps=3))
    start = load_checkpoint(tmp_path / "start" / "model")
    init = dict(init_checkpoint=str(tmp_path / "start" / "model"), preset="default")
    train(_cfg(demos, tmp_path / "frozen", shared_lr_ratio=0.0, **init))
    frozen = load_checkpoint(tmp_path / "frozen" / "model")
    q = set(start.adapted_parameters("image_queries"))
    a, b = start.state_dict(), frozen.state_dict()
    assert q and all(torch.equal(a[k], b[k]) for k in a if k not in q)  # lr 0: no step, no decay
    assert any(not torch.equal(a[k], b[k]) for k in q)  # q0 trains at the full rate
    # split groups (4 instead of 2) restore exactly on resume
    train(_cfg(demos, tmp_path / "straight", shared_lr_ratio=0.5, **init))
    train(_cfg(demos, tmp_path / "resumed", shared_lr_ratio=0.5, stop_after=3, **init))
    train(_cfg(demos, tmp_path / "resumed", shared_lr_ratio=0.5, **init))
    c = load_checkpoint(tmp_path / "straight" / "model").state_dict()
    d = load_checkpoint(tmp_path / "resumed" / "model").state_dict()
    assert all(torch.equal(c[k], d[k]) for k in c)
    assert any(not torch.equal(a[k], c[k]) for k in a if k not in q)


def test_cosine_schedule_shape():
    lrs = [cosine_with_warmup(s, total=100, warmup=10, min_ratio=0.1) for s in range(101)]
    assert lrs[0] == pytest.approx(0.1) and max(lrs) == pytest.approx(1.0)
    assert lrs[-1] == pytest.approx(0.1) and all(a >= b for a, b in zip(lrs[10:], lrs[11:], strict=False))


@pytest.mark.parametrize("name", ["tabletop-clean", "tabletop-perturbed", "tabletop-meta", "tabletop-onpolicy",
                                  "tabletop-dynamics"])
def test_shipped_checkpoints_load_by_name_and_act(name):
    from tensordict import TensorDict

    from t3vf_rl import keys as K
    from t3vf_rl.modules.checkpoint import PACKAGED_DIR
    from t3vf_rl.modules.tokenizer import ByteTokenizer
    from t3vf_rl.ttt.recipe import make_policy

    folder = PACKAGED_DIR / name
    assert sum(f.stat().st_size for f in folder.iterdir()) < 10 * 2**20
    for f in ("model.safetensors", "config.json", "train_config.json", "MODEL_CARD.md"):
        assert (folder / f).is_file()
    model = load_checkpoint(name)
    td = TensorDict(
        {
            K.IMAGE_KEY: torch.zeros(2, 3, 64, 64, dtype=torch.uint8),
            K.STATE_KEY: torch.zeros(2, 4),
            K.INSTRUCTION_TOKENS_KEY: ByteTokenizer(64)(["pick up the red block"] * 2),
            K.SLOT_KEY: torch.zeros(2, dtype=torch.long),
        },
        batch_size=[2],
    )
    with torch.no_grad():
        action = make_policy(model)(td)[K.ACTION_KEY]
    assert action.shape == (2, 4) and bool(action.abs().le(1.5).all())
