"""``collect --policy CKPT --adapt``: rollouts that adapt as ``eval --methods t3vf`` does (train.adapting)."""

from __future__ import annotations

import json

import pytest
import torch
from tensordict import TensorDict

from t3vf_rl import keys as K
from t3vf_rl.cli import collect as cli_collect
from t3vf_rl.eval.ttt_settings import write_checkpoint_ttt
from t3vf_rl.modules.checkpoint import save_checkpoint
from t3vf_rl.modules.reference import ReferenceVF, ReferenceVFConfig
from t3vf_rl.train.adapting import AdaptingStep
from t3vf_rl.train.collect import CollectConfig
from t3vf_rl.train.dataset import DemoDataset
from t3vf_rl.train.onpolicy import collect_onpolicy
from t3vf_rl.ttt.trainer import UpdateResult

GAP, B = 4, 2  # eval's default delay; the checkpoint's B


class _FakeTrainer:
    """Updates the slots it is told to, and records what the step did in which order."""

    def __init__(self, updates: list[list[int]]):
        self.updates = list(updates)
        self.calls: list[tuple] = []

    def observe(self, pairs, valid=None):
        self.calls.append(("observe", int(pairs.shape[0])))

    def update(self):
        slots = torch.tensor(self.updates.pop(0), dtype=torch.long)
        self.calls.append(("update", slots.tolist()))
        return UpdateResult(slots=slots, losses=torch.full((slots.numel(),), 0.1))

    def end_episodes(self, slots):
        self.calls.append(("end", slots.tolist()))


def _stepped(done: list[bool], slots: list[int]) -> TensorDict:
    n = len(done)
    pairs = TensorDict({"valid": torch.ones(n, dtype=torch.bool)}, batch_size=[n])
    nxt = TensorDict({"done": torch.tensor(done).reshape(n, 1), K.PAIR_KEY: pairs}, batch_size=[n])
    return TensorDict({"next": nxt, K.SLOT_KEY: torch.tensor(slots)}, batch_size=[n])


def test_adapting_step_runs_the_ttt_step_and_keeps_each_finished_episode():
    trainer = _FakeTrainer([[1], [0, 1], []])
    step = AdaptingStep(trainer, num_envs=2)
    step(_stepped([False, False], [0, 1]))
    step(_stepped([False, True], [0, 1]))  # env 1 ends after its second update
    assert trainer.calls == [("observe", 2), ("update", [1]), ("observe", 2), ("update", [0, 1]), ("end", [1])]
    assert list(step.finished) == [1] and step.finished[1].updates == 2 and step.finished[1].steps == 2
    step(_stepped([True, False], [0, 1]))
    assert step.finished[0].updates == 1 and step.finished[0].steps == 3 and step.finished[1].updates == 2


@pytest.fixture(scope="module")
def rollouts(tmp_path_factory):
    """The same episodes rolled by a tiny checkpoint twice: unadapted, and adapting (the history gate accepts its warm-up steps; one update of B)."""
    root = tmp_path_factory.mktemp("adapting")
    torch.manual_seed(0)
    save_checkpoint(ReferenceVF(ReferenceVFConfig.tiny(image_size=64, max_instruction_length=64)), root / "tiny")
    write_checkpoint_ttt(root / "tiny", {"optimizer": "nsgd", "lr": 1.0, "batch_size": B, "grad_steps": 1,
                                         "group": "image_queries", "gate_mode": "history", "max_updates": 1})
    common = dict(tasks=["lift_red"], episodes_per_task=4, pool="train", clean_fraction=0.5, num_envs=2,
                  policy=str(root / "tiny"), beta=0.0, seed=5, progress=False)
    plain = collect_onpolicy(CollectConfig(output=str(root / "plain"), **common))
    adapted = collect_onpolicy(CollectConfig(output=str(root / "adapted"), adapt=True, **common))
    return root, plain, adapted


def test_adapting_rollouts_equal_the_unadapted_ones_until_the_first_update(rollouts):
    root, plain, adapted = rollouts
    lines = [json.loads(x) for x in (root / "adapted" / "episodes.jsonl").read_text().splitlines()]
    assert plain["num_episodes"] == adapted["num_episodes"] == len(lines) == 4
    assert all(x["ttt_updates"] == 1 for x in lines)  # every episode is long enough for its one update
    settings = adapted["config"]["ttt_settings"]
    assert settings["optimizer"] == {"value": "nsgd", "source": "checkpoint"}
    assert settings["max_updates"]["value"] == 1 and "ttt_settings" not in plain["config"]
    a, p = DemoDataset(root / "adapted"), DemoDataset(root / "plain")
    for e in range(4):
        ea, ep = a.episode(e)["executed_action"][:-1], p.episode(e)["executed_action"][:-1]
        n = min(len(ea), len(ep))
        same = torch.isclose(ea[:n], ep[:n], atol=1e-5).all(-1)
        first = int((~same).nonzero()[0]) if not bool(same.all()) else n
        # the B pairs of steps 0..B-1 are ready once step B-1+GAP-1 is taken; its update acts from the next step
        assert first == B + GAP - 1, (e, same.tolist())  # each episode starts from q0 again (reset per episode)


def test_collect_adapt_without_a_policy_is_refused(tmp_path, capsys):
    rc = cli_collect.main(["--output", str(tmp_path / "out"), "--episodes-per-task", "1", "--adapt"])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and "--adapt: given without --policy" in err[0], err
    assert not (tmp_path / "out").exists()
