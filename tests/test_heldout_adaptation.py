"""``benchmarks/heldout_adaptation.py``: episode selection by split and level, and the schedule's inner steps."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch
from benchmark_loader import load_benchmark
from tensordict import TensorDict

from t3vf_rl import keys as K
from t3vf_rl.modules.checkpoint import save_checkpoint
from t3vf_rl.modules.reference import ReferenceVF, ReferenceVFConfig
from t3vf_rl.train.collect import EpisodeInfo, write_dataset

LENGTH = 24


@pytest.fixture(scope="module")
def bench():
    return load_benchmark("heldout_adaptation")


@pytest.fixture(scope="module")
def setup(tmp_path_factory) -> tuple[Path, Path]:
    """A tiny checkpoint and six episodes at levels 1..3 (two each), written by the real writers."""
    root = tmp_path_factory.mktemp("heldout")
    torch.manual_seed(0)
    model = ReferenceVF(ReferenceVFConfig.tiny(image_size=16, num_samples=2))
    save_checkpoint(model, root / "ckpt")
    g = torch.Generator().manual_seed(0)
    size = model.config.image_size

    def episodes():
        for e in range(6):
            t = LENGTH + 1
            yield EpisodeInfo("lift_red", dimension="rotation", level=1 + e // 2, seed=e), "lift", TensorDict({
                K.IMAGE_KEY: torch.randint(0, 255, (t, 3, size, size), dtype=torch.uint8, generator=g),
                K.STATE_KEY: torch.randn(t, model.config.state_dim, generator=g),
                "action": torch.rand(t, model.config.action_dim, generator=g) * 2 - 1,
                "success": torch.ones(t, 1, dtype=torch.bool), "step": torch.arange(t),
                "has_action": torch.arange(t) < LENGTH,
                K.INSTRUCTION_TOKENS_KEY: torch.ones(t, model.config.max_instruction_length, dtype=torch.long),
            }, batch_size=[t])

    write_dataset(root / "data", episodes(), capacity=6 * (LENGTH + 1), tasks=["lift_red"], dimensions=["rotation"])
    return root / "ckpt", root / "data"


def _run(bench, capsys, ckpt: Path, data: Path, *extra: str) -> dict:
    assert bench.main([str(ckpt), "--dataset", str(data), "--batches", "1", *extra]) == 0
    return json.loads(capsys.readouterr().out.strip().splitlines()[-1])


def test_all_episodes_at_a_level_and_the_inner_steps_are_what_is_measured(bench, setup, capsys):
    ckpt, data = setup
    one = _run(bench, capsys, ckpt, data, "--episodes", "all", "--min-level", "2")
    assert one["episodes"] == 4 and one["inner_steps"] == 1
    three = _run(bench, capsys, ckpt, data, "--episodes", "all", "--min-level", "2", "--inner-steps", "3")
    assert three["inner_steps"] == 3
    assert three["action_base"] == pytest.approx(one["action_base"])  # the same rows and noise, unadapted
    assert three["action_oracle"] != pytest.approx(one["action_oracle"])  # more steps move q further


@pytest.mark.parametrize("extra, message", [
    (["--episodes", "all", "--min-level", "4"], "--min-level=4"),
    (["--inner-steps", "0"], "--inner-steps=0"),
])
def test_bad_selection_is_a_one_line_error(bench, setup, capsys, extra, message):
    ckpt, data = setup
    with pytest.raises(SystemExit) as exc:
        bench.main([str(ckpt), "--dataset", str(data), *extra])
    assert exc.value.code == 2 and message in capsys.readouterr().err
