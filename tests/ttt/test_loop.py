"""The collector-driven loop: full TTT episodes on a batched env, per-episode records."""

import torch
from mocks import CountingVLAEnv, TinyBackbone
from torchrl.collectors import Collector
from torchrl.envs import SerialEnv

from t3vf_rl.ttt import TTTConfig, TTTTrainer, run_ttt
from t3vf_rl.ttt.recipe import GateConfig, make_policy, make_t3vf_env


def run(n, trainer_cfg, gate, frames_per_batch=None, episodes=6, seed=0):
    torch.manual_seed(seed)
    backbone = TinyBackbone(num_slots=n)
    base = SerialEnv(n, [lambda i=i: CountingVLAEnv(lengths=[12 + i, 20]) for i in range(n)])
    env = make_t3vf_env(base, backbone, num_envs=n, gap=2, gate=gate)
    collector = Collector(env, make_policy(backbone), frames_per_batch=frames_per_batch or n,
                          total_frames=-1, auto_register_policy_transforms=False)
    trainer = TTTTrainer(backbone, trainer_cfg) if trainer_cfg else None
    records = list(run_ttt(collector, trainer, num_envs=n, max_episodes=episodes))
    collector.shutdown()
    return backbone, trainer, records


def test_full_ttt_episodes_update_and_reset():
    torch.manual_seed(0)
    frozen = {k: v.clone() for k, v in TinyBackbone(num_slots=2).state_dict().items() if "image_queries" not in k}
    backbone, trainer, records = run(2, TTTConfig(batch_size=2, lr=0.1), GateConfig(mode="rolling", window=3, rho=0.5))
    assert len(records) == 6
    assert {r.env for r in records} == {0, 1}
    assert sum(r.updates for r in records) > 0
    assert all(0.0 <= r.accept_rate <= 1.0 for r in records)
    # Algorithm 1 rejects the first |V| steps, so accept rate < (steps - 3) / steps
    assert all(r.accept_rate <= (r.steps - 3) / r.steps + 1e-9 for r in records)
    with_updates = [r for r in records if r.updates]
    assert all(r.ttt_loss == r.ttt_loss and r.update_time > 0 for r in with_updates)
    # every non-q parameter is bit-identical after the TTT episodes
    for k, v in backbone.state_dict().items():
        if k in frozen:
            assert torch.equal(v, frozen[k]), k
    # the step counts never exceed one episode's worth: the reset policy cleared them at episode ends
    assert int(trainer.optimizer.steps.max()) <= 20 // 2


def test_base_run_has_no_updates_and_same_steps():
    _, _, base = run(2, None, GateConfig())
    _, _, ttt = run(2, TTTConfig(batch_size=2), GateConfig(mode="off"))
    assert [r.steps for r in base] == [r.steps for r in ttt]
    assert all(r.updates == 0 for r in base) and any(r.updates for r in ttt)


def test_multi_step_batches():
    _, _, records = run(2, TTTConfig(batch_size=2), GateConfig(mode="off"), frames_per_batch=8)
    assert len(records) == 6 and any(r.updates for r in records)


def test_tracker_pause_excludes_waiting_time():
    import time

    from tensordict import TensorDict

    from t3vf_rl.ttt import EpisodeTracker

    tracker = EpisodeTracker(1)
    tracker.pause()
    time.sleep(0.2)
    tracker.resume()
    step = TensorDict({("next", "done"): torch.ones(1, 1, dtype=torch.bool)}, [1])
    done = tracker.record_step(step)
    (record,) = tracker.finish(step, done)
    assert record.wall_time < 0.1 and record.steps == 1
