"""``t3vf-rl diagnose --backend ray``: shard-independent rows, Ray = local, a killed worker's shard rerun, CLI errors.

The Ray tests skip when the optional extra ``ray`` is not installed (``pip install -e ".[ray]"``); the
shard-independence and CLI tests run everywhere.
"""

import importlib.util
import json
import os
import signal
import sys
from pathlib import Path

import pytest
import torch

from eval.test_diagnose import ActionLossTiny
from t3vf_rl import keys as K
from t3vf_rl.cli import diagnose as cli_diagnose
from t3vf_rl.eval.diagnose import (
    DiagnoseConfig,
    diagnose_episodes,
    diagnose_on,
    merge_quality_sums,
    run_method,
)
from t3vf_rl.eval.ray_backend import shard_episodes
from t3vf_rl.eval.runner import load_backbone, load_suite, method_for, select_episodes
from t3vf_rl.ttt.trainer import TTTConfig

HAVE_RAY = importlib.util.find_spec("ray") is not None
TESTS = Path(__file__).resolve().parents[1]
NOISY = dict(checkpoint="eval.test_diagnose_ray:noisy_action_loss_tiny", suite="eval.test_diagnose:ExpertFakeSuite",
             split="validation")
EXACT = ("key", "base_success", "method_success", "oracle_success", "steps_base", "steps_method", "updates_method",
         "heldout_pairs_replay", "heldout_pairs_closed")


class NoisyActionLossTiny(ActionLossTiny):
    """``action_loss`` drawing from torch's global RNG, like the reference's flow-matching loss (noise, time)."""

    noise_scale = 1.0

    def action_loss(self, inputs, actions, mask=None, group=None):
        h, _ = self._hidden(inputs.get(K.IMAGE_KEY), inputs.get(K.STATE_KEY), inputs.get(K.SLOT_KEY))
        mean = torch.tanh(self.action_head(h[:, -1])).reshape(actions.shape)
        x0 = torch.randn_like(mean) * self.noise_scale
        t = torch.rand(mean.shape[0], 1, 1)
        err = (mean + t * x0 - actions).pow(2).mean(-1)
        m = torch.ones_like(err) if mask is None else mask.float()
        return (err * m).sum(-1) / m.sum(-1).clamp_min(1)


def noisy_action_loss_tiny():
    return NoisyActionLossTiny(num_slots=1, num_samples=5, seed=0)


@pytest.fixture(autouse=True)
def _one_thread():
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


def _cfg(**kw):
    base = dict(NOISY, episodes=2, num_envs=2, batch_size=2, gap=2, updates=(1, 2), lr=0.5, plots=False)
    base.update(kw)
    return DiagnoseConfig(**base).validate()


def _close(got, want, key=""):
    """Equal, floats to 1e-6 (model calls batched with other episodes round differently)."""
    if isinstance(want, dict):
        assert set(got) == set(want), key
        for k in want:
            _close(got[k], want[k], f"{key}.{k}")
    elif isinstance(want, float):
        assert got == pytest.approx(want, rel=1e-6, abs=1e-6), key
    else:
        assert got == want, key


def _same_rows(rows, reference):
    assert [r["key"] for r in rows] == [r["key"] for r in reference]
    for got, want in zip(rows, reference, strict=True):
        assert {k: got[k] for k in EXACT} == {k: want[k] for k in EXACT}
        for k in want:
            _close(got[k], want[k], f"{want['key']}.{k}")


def _setup(cfg):
    suite, backbone = load_suite(cfg.suite), load_backbone(cfg.checkpoint)
    return suite, backbone, select_episodes(suite.episodes(cfg.split), per_dimension=cfg.episodes)


# ------------------------------------------------------------------ shard independence (no Ray needed)
def test_oracle_draws_are_keyed_per_episode_not_by_the_run():
    """The oracle's action-loss draws: same episode, other batch partners -> same actions; global RNG untouched."""
    cfg = _cfg(episodes=4)
    suite, backbone, eps = _setup(cfg)
    ttt = TTTConfig(batch_size=2, lr=0.5)
    oracle = method_for("base", cfg)

    def actions(episodes, model=backbone):
        return {t.episode.key: t.action for t in run_method("oracle", oracle, episodes, model, suite, cfg, oracle=ttt)}

    state = torch.random.get_rng_state()
    full = actions(eps)
    assert torch.equal(torch.random.get_rng_state(), state)  # the draws happen under a forked RNG
    torch.manual_seed(123)  # whatever the global RNG holds
    odd = actions(eps[1::2])
    assert set(odd) < set(full)
    for key, a in odd.items():
        torch.testing.assert_close(a, full[key], atol=1e-6, rtol=0)
    # not vacuous: the draws do move the oracle's actions
    quiet = noisy_action_loss_tiny()
    quiet.noise_scale = 0.0
    still = actions(eps, quiet)
    assert any(not torch.allclose(still[k], full[k], atol=1e-6) for k in full if still[k].shape == full[k].shape)


def test_diagnosis_rows_do_not_depend_on_the_shard():
    """What a Ray worker returns for its shard j % W equals the single-process rows of those episodes."""
    cfg = _cfg(episodes=2)
    suite, backbone, eps = _setup(cfg)
    rows, sums = diagnose_episodes(cfg, suite, backbone, eps)
    parts = [diagnose_episodes(cfg, suite, noisy_action_loss_tiny(), shard) for shard in shard_episodes(eps, 2)]
    order = {e.key: i for i, e in enumerate(eps)}
    merged = sorted((r for p in parts for r in p[0]), key=lambda r: order[r["key"]])
    _same_rows(merged, rows)
    _close(merge_quality_sums([p[1] for p in parts]), sums)
    assert sums["overall"]["pairs"] > 0 and any(r["updates_method"] > 0 for r in rows)


# ------------------------------------------------------------------ CLI errors
@pytest.mark.skipif(HAVE_RAY, reason="checks the message shown when ray is not installed")
def test_cli_ray_without_ray_exits_2(capsys):
    assert cli_diagnose.main(["--backend", "ray", "--workers", "2"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and 'needs the optional extra ray (pip install -e ".[ray]")' in err
    assert "Traceback" not in err


def test_cli_ray_refuses_reset_policy_never(capsys):
    assert cli_diagnose.main(["--backend", "ray", "--reset-policy", "never"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "--reset-policy never carries q across episodes" in err


def test_cli_workers_need_the_ray_backend(capsys):
    assert cli_diagnose.main(["--workers", "2"]) == 2
    assert "--workers: got 2 with --backend local" in capsys.readouterr().err


# ------------------------------------------------------------------ on Ray
@pytest.fixture(scope="module")
def ray_cluster():
    ray = pytest.importorskip("ray", reason='needs the optional extra ray (pip install -e ".[ray]")')
    path = os.pathsep.join([str(TESTS), *[p for p in sys.path if p and os.path.isdir(p)]])
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False,
             runtime_env={"env_vars": {"PYTHONPATH": path}})
    yield ray
    ray.shutdown()


@pytest.fixture(scope="module")
def local_reference():
    """The single-process rows of the 36 validation episodes (computed once for the Ray tests)."""
    if not HAVE_RAY:
        pytest.skip('needs the optional extra ray (pip install -e ".[ray]")')
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    cfg = _cfg(episodes=12)
    suite, backbone, eps = _setup(cfg)
    rows, sums = diagnose_episodes(cfg, suite, backbone, eps)
    torch.set_num_threads(threads)
    return eps, rows, sums


def test_cli_diagnose_on_ray_matches_the_local_run(tmp_path, ray_cluster, monkeypatch, capsys):
    from t3vf_rl.cli.main import main as cli_main

    monkeypatch.chdir(TESTS)
    argv = ["diagnose", *[a for k, v in NOISY.items() for a in (f"--{k}", v)], "--episodes", "1", "--num-envs",
            "2", "--batch-size", "2", "--gap", "2", "--updates", "1", "2", "--lr", "0.5", "--threads", "1",
            "--no-plots"]
    assert cli_main([*argv, "--output-dir", str(tmp_path / "local")]) == 0
    assert cli_main([*argv, "--backend", "ray", "--workers", "2", "--output-dir", str(tmp_path / "ray")]) == 0
    assert "# Adaptation diagnosis" in capsys.readouterr().out

    def read(name):
        rows = [json.loads(x) for x in (tmp_path / name / "episodes.jsonl").read_text().splitlines()]
        data = json.loads((tmp_path / name / "diagnose.json").read_text())
        for key in ("seconds", "config"):  # wall time; the config differs in --backend / --workers
            del data[key]
        return rows, data

    (rows, data), (ref_rows, ref_data) = read("ray"), read("local")
    assert len(rows) == 3
    _same_rows(rows, ref_rows)
    _close(data, ref_data)  # the cells and the foresight quality, from the merged rows and sums


def test_ray_rows_match_and_a_killed_worker_reruns_its_shard(ray_cluster, local_reference):
    from t3vf_rl.eval.ray_backend import RayEvaluator

    eps, ref_rows, ref_sums = local_reference
    cfg = _cfg(episodes=12, backend="ray", workers=2, threads=1)
    with RayEvaluator(cfg) as ev:
        ev.start()
        pids = ev.pids()
        killed, submitted = [], []

        def kill_worker_1(message):
            if not killed and message.startswith("worker 1: "):  # its first stage: the shard is under way
                os.kill(pids[1], signal.SIGKILL)
                killed.append(message)

        rows, sums = diagnose_on(ev, eps, on_stage=kill_worker_1, on_submit=submitted.append)
        assert killed and ev.restarts >= 1 and submitted.count(1) >= 2 and submitted.count(0) == 1
        new_pids = ev.pids()
        assert new_pids[0] == pids[0] and new_pids[1] != pids[1]  # Ray restarted the dead actor
    assert len(rows) == len(eps) == 36  # every episode exactly once, in order
    _same_rows(rows, ref_rows)
    _close(sums, ref_sums)
