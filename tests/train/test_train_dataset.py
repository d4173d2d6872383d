"""Dataset integrity: t <-> t+n alignment, chunks and episode boundaries, atomic finalisation."""

from __future__ import annotations

import json

import pytest
import torch
from mocks import CountingVLAEnv
from torchrl.envs import SerialEnv

from t3vf_rl import keys as K
from t3vf_rl.modules.reference import CHUNK_MASK_KEY, FUTURE_IMAGE_KEY
from t3vf_rl.train.collect import EpisodeInfo, rollout_episodes, write_dataset
from t3vf_rl.train.dataset import FUTURE_VALID_KEY, DemoDataset, EpisodeSampler, split_episodes

LENGTHS = (3, 6, 4, 9)


def _episodes(per_env: int = 4):
    # Two envs with staggered episode lengths; pixel value = 10 * episode + t encodes (episode, t).
    env = SerialEnv(2, [lambda: CountingVLAEnv(lengths=LENGTHS), lambda: CountingVLAEnv(lengths=LENGTHS[::-1], offset=10)])
    for (e, k, text), ep in rollout_episodes(env, None, [per_env, per_env]):
        yield EpisodeInfo(task="count", seed=100 * e + k), text, ep


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    out = tmp_path_factory.mktemp("ds") / "counting"
    meta = write_dataset(
        out, _episodes(), capacity=400, tasks=["count"], dimensions=["none"], keep_failures=True
    )
    assert meta["num_episodes"] == 8
    return DemoDataset(out)


def test_rows_and_final_frames(dataset):
    for e, info in enumerate(dataset.all_episodes):
        ep = dataset.episode(e)
        t = info["length"]
        assert ep.batch_size[0] == t + 1
        assert ep["step"].tolist() == list(range(t + 1))
        assert ep["has_action"].tolist() == [True] * t + [False]
        base = int(ep[K.IMAGE_KEY][0, 0, 0, 0])
        # the frame of row s is o_s of the same episode (pixel value base + s)
        assert ep[K.IMAGE_KEY][:, 0, 0, 0].tolist() == [base + s for s in range(t + 1)]
        assert info["instruction"].startswith("count episode")
    assert len(dataset) == sum(i["length"] for i in dataset.all_episodes)


@pytest.mark.parametrize("gap", [0, 1, 2, 4, 8, 20])
def test_future_alignment_never_crosses_episodes(dataset, gap):
    rows = dataset.action_rows
    batch = dataset.batch(rows, gap=gap, chunk=3)
    cur = batch[K.IMAGE_KEY][:, 0, 0, 0].long()
    fut = batch[FUTURE_IMAGE_KEY][:, 0, 0, 0].long()
    t = batch["step"]
    length = dataset.row_length[rows]
    expected_t = torch.minimum(t + gap, length)
    assert torch.equal(fut - cur, expected_t - t)  # o_{min(t+n, T)} of the same episode
    assert torch.equal(batch[FUTURE_VALID_KEY], t + gap <= length)
    # the state [t, episode] of the future row belongs to the same episode
    fut_rows, _ = dataset.future_rows(rows, gap)
    assert torch.equal(dataset.steps["episode"][fut_rows], dataset.steps["episode"][rows])


def test_action_chunk_and_mask(dataset):
    rows = dataset.action_rows
    chunk = 4
    batch = dataset.batch(rows, gap=4, chunk=chunk)
    t = batch["step"][:, None] + torch.arange(chunk)
    length = dataset.row_length[rows][:, None]
    assert torch.equal(batch[CHUNK_MASK_KEY], t < length)
    # valid chunk steps are the stored actions a_{t+k}; padding repeats the last action
    src = torch.minimum(t, length - 1) + dataset.row_start[rows][:, None]
    assert torch.equal(batch[K.ACTION_CHUNK_KEY], dataset.steps["action"][src])
    assert batch[K.ACTION_CHUNK_KEY].shape == (rows.numel(), chunk, 2)


def test_sampler_is_a_function_of_seed_and_step(dataset):
    a, b = EpisodeSampler(dataset, 5, seed=3), EpisodeSampler(dataset, 5, seed=3)
    seq = [a.rows(s) for s in range(12)]
    assert all(torch.equal(b.rows(s), seq[s]) for s in reversed(range(12)))
    # one epoch covers every transition exactly once
    n = len(dataset)
    epoch = torch.cat([EpisodeSampler(dataset, 1, seed=0).rows(s) for s in range(n)])
    assert sorted(epoch.tolist()) == sorted(dataset.action_rows.tolist())
    assert not torch.equal(EpisodeSampler(dataset, 5, seed=4).rows(0), seq[0])


def test_split_and_restricted_dataset(dataset):
    train, held = split_episodes(dataset, 0.25, seed=0)
    assert sorted(train + held) == list(range(8)) and len(held) == 2
    sub = DemoDataset(dataset.path, episodes=held)
    assert set(sub.steps["episode"][sub.action_rows].tolist()) == set(held)


def test_atomic_finalisation(tmp_path):
    out = tmp_path / "broken"

    def dying():
        yield from _episodes(1)
        raise KeyboardInterrupt  # a killed collection

    with pytest.raises(KeyboardInterrupt):
        write_dataset(out, dying(), capacity=400, tasks=["count"], dimensions=["none"], keep_failures=True)
    assert not out.exists() and list(tmp_path.iterdir()) == []
    write_dataset(out, _episodes(2), capacity=400, tasks=["count"], dimensions=["none"])
    meta = json.loads((out / "meta.json").read_text())
    assert meta["num_dropped"] == 2 and meta["num_episodes"] == 2  # failures are dropped by default
    with pytest.raises(FileExistsError, match="overwrite"):
        write_dataset(out, _episodes(1), capacity=400, tasks=["count"], dimensions=["none"])
