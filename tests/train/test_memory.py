"""``train`` and ``collect`` estimate their memory before allocating and refuse above ``--max-memory-gb``.

The estimates are compared with the peak memory of real runs, each in a fresh
subprocess (the peak of the anonymous resident memory, sampled every ms, over
its value after the imports), and must agree within a factor of 2; they grow with what they
are made of and are refused, in one line and before anything is written,
above the limit. One measured run of each command is in the default suite,
the others are ``slow`` (each is a fresh process: 10-50 s).
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from tensordict import TensorDict

from t3vf_rl import keys as K
from t3vf_rl.train.bc import TrainConfig
from t3vf_rl.train.collect import EpisodeInfo, write_dataset
from t3vf_rl.train.memory import dataset_memory_gb, model_memory_gb, step_memory_gb, train_memory_gb

ROOT = Path(__file__).resolve().parents[2]
linux_only = pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads RssAnon from /proc/self/status")


def synthetic_dataset(out: Path, episodes: int, length: int = 40, size: int = 64) -> Path:
    """A dataset written by the real writer, random frames (what the estimate reads: files and meta)."""
    g = torch.Generator().manual_seed(0)

    def eps():
        for e in range(episodes):
            t = length + 1
            yield EpisodeInfo("lift_red", seed=e), "lift the red block", TensorDict({
                K.IMAGE_KEY: torch.randint(0, 255, (t, 3, size, size), dtype=torch.uint8, generator=g),
                K.STATE_KEY: torch.randn(t, 4, generator=g), "action": torch.rand(t, 4, generator=g) * 2 - 1,
                "success": torch.ones(t, 1, dtype=torch.bool), "step": torch.arange(t),
                "has_action": torch.arange(t) < length,
                K.INSTRUCTION_TOKENS_KEY: torch.zeros(t, 64, dtype=torch.long)}, batch_size=[t])

    write_dataset(out, eps(), capacity=episodes * (length + 1), tasks=["lift_red"], dimensions=["none"])
    return out


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    return synthetic_dataset(tmp_path_factory.mktemp("mem") / "demos", episodes=120)  # 4920 rows, ~61 MB


def _peak_mb(code: str) -> float:
    """Peak anonymous resident memory (``RssAnon``, sampled every ms) run by ``code``, over the RSS after
    the imports, in MB, in a fresh process. Anonymous: the allocations, not the page cache of files the
    run maps (a dataset's memmap while it is copied into RAM: reclaimable, not needed)."""
    script = f"""
import json, threading, time, torch
torch.set_num_threads(1)
import t3vf_rl.train.bc, t3vf_rl.train.collect, t3vf_rl.envs
def anon():
    return int(open("/proc/self/status").read().split("RssAnon:")[1].split()[0]) / 1024
before = anon()
peak = [before]
running = [True]
def sample():
    while running[0]:
        peak[0] = max(peak[0], anon())
        time.sleep(0.001)
thread = threading.Thread(target=sample, daemon=True)
thread.start()
{code}
running[0] = False
thread.join()
print(json.dumps(max(peak[0], anon()) - before))
"""
    out = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, cwd=ROOT, timeout=600)
    assert out.returncode == 0, out.stderr[-3000:]
    return json.loads(out.stdout.strip().splitlines()[-1])


def _train_cfg(dataset, out, **kw) -> TrainConfig:
    base = dict(dataset=str(dataset), output=str(out), steps=2, warmup_steps=1, eval_episodes=0, held_out=0.0,
                tensorboard=False, progress=False, checkpoint_every=10**6)
    return TrainConfig(**{**base, **kw})


# ------------------------------------------------------------------------------------------- train
@linux_only
@pytest.mark.parametrize("kw", [
    {"preset": "default", "batch_size": 64},  # the step's activations dominate
    pytest.param({"preset": "tiny", "batch_size": 8}, marks=pytest.mark.slow),  # the dataset dominates
    pytest.param({"preset": "default", "batch_size": 16, "objective": "ttt-meta"}, marks=pytest.mark.slow),
])
def test_train_estimate_is_within_2x_of_the_measured_peak(dataset, tmp_path, kw):
    cfg = _train_cfg(dataset, tmp_path / "run", **kw)
    estimate_mb = sum(train_memory_gb(cfg).values()) * 1024
    stored = json.dumps(cfg.to_dict())  # the nested MetaConfig too
    measured_mb = _peak_mb(f"t3vf_rl.train.bc.train(t3vf_rl.train.bc.TrainConfig.from_dict(json.loads({stored!r})))")
    assert 0.5 <= estimate_mb / measured_mb <= 2.0, (estimate_mb, measured_mb)


def test_train_estimate_grows_with_what_it_is_made_of(dataset, tmp_path):
    def step(**kw):
        return sum(step_memory_gb(_train_cfg(dataset, tmp_path, preset="tiny", **kw)).values())

    small, large = step(batch_size=8), step(batch_size=32)
    assert 3.0 < large / small < 4.2  # per sample, plus a small constant
    assert step(batch_size=8, model_overrides='{"image_size": 96}') > 1.5 * small  # bigger images
    ttt = sum(step_memory_gb(_train_cfg(dataset, tmp_path, preset="tiny", batch_size=8, objective="ttt-meta")).values())
    assert ttt > small  # + the meta-batch's episodes

    def params(overrides: str) -> float:
        return sum(model_memory_gb(_train_cfg(dataset, tmp_path, model_overrides=overrides)).values())

    assert params('{"dim": 256}') > 2 * params("")
    smaller = synthetic_dataset(tmp_path / "small", episodes=30)
    assert sum(dataset_memory_gb(smaller).values()) == pytest.approx(sum(dataset_memory_gb(dataset).values()) / 4,
                                                                     rel=0.02)


def _one_line(capsys, rc):
    err = capsys.readouterr().err
    lines = [x for x in err.splitlines() if x.strip()]
    assert rc == 2 and len(lines) == 1 and "Traceback" not in err, err
    return lines[0]


def test_train_refuses_above_the_limit_before_writing(dataset, tmp_path, capsys):
    from t3vf_rl.cli import train as cli_train

    out = tmp_path / "run"
    line = _one_line(capsys, cli_train.main(["--dataset", str(dataset), "--output", str(out), "--steps", "2",
                                             "--max-memory-gb", "0.03"]))
    assert line.startswith("t3vf-rl train: error: --max-memory-gb: these options need about")
    assert "dataset in RAM (4920 rows)" in line and "raise --max-memory-gb" in line
    # a model far too big is refused from its parameter count alone (built on the meta device)
    overrides = json.dumps({"dim": 4096, "depth": 48, "num_heads": 32})
    line = _one_line(capsys, cli_train.main(["--dataset", str(dataset), "--output", str(out), "--steps", "2",
                                             "--model-overrides", overrides]))
    assert "model, gradients and AdamW state" in line and "above the limit of 8 GB" in line
    assert not out.exists()
    rc = cli_train.main(["--dataset", str(dataset), "--output", str(out), "--max-memory-gb", "0"])
    assert "--max-memory-gb: got 0.0; expected a finite number > 0" in _one_line(capsys, rc)


# ------------------------------------------------------------------------------------------- collect
@linux_only
@pytest.mark.parametrize("envs, side", [(2, 256), pytest.param(6, 64, marks=pytest.mark.slow)])
def test_collect_estimate_is_within_2x_of_the_measured_peak(tmp_path, envs, side):
    from t3vf_rl.cli.collect import memory_gb
    from t3vf_rl.envs import TASKS

    values = {"episodes_per_task": envs, "num_envs": envs, "image_size": side}
    estimate_mb = sum(memory_gb(values, TASKS, ["lift_red"]).values()) * 1024
    measured_mb = _peak_mb(
        "t3vf_rl.train.collect.collect(t3vf_rl.train.collect.CollectConfig("
        f"output={str(tmp_path / 'demos')!r}, tasks=['lift_red'], episodes_per_task={envs}, num_envs={envs}, "
        f"image_size={side}, progress=False))")
    assert 0.5 <= estimate_mb / measured_mb <= 2.0, (estimate_mb, measured_mb)
