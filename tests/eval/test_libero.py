"""LIBERO through TorchRL and the eval CLI (slow; skipped unless the ``libero`` extra is installed).

Run with ``python -m pytest -m slow tests/eval/test_libero.py`` in a venv with
``pip install torch==2.13.0 -e ".[dev,libero]"`` (see docs/libero.md).
"""

import json

import numpy as np
import pytest
import torch

from t3vf_rl import keys as K
from t3vf_rl.eval.suites.libero import (
    LIBERO_SUITES,
    LiberoEpisode,
    LiberoSuite,
    libero_available,
    rewrite_instruction,
)


def test_episode_validation_and_rewrites_need_no_libero():
    with pytest.raises(ValueError, match="dimension='light' is not offered on LIBERO"):
        LiberoEpisode("libero_spatial", 0, 0, "light", 1)
    with pytest.raises(ValueError, match="init_state=50 must lie in"):
        LiberoEpisode("libero_spatial", 0, 50)
    with pytest.raises(ValueError, match="suite='libero_100' is not a LIBERO suite"):
        LiberoEpisode("libero_100", 0, 0)
    text = "put the bowl on the plate"
    rewrites = [rewrite_instruction(text, lv, np.random.default_rng(3)) for lv in range(1, 6)]
    assert len(set(rewrites)) == 5 and all(len(a) <= len(b) for a, b in zip(rewrites, rewrites[1:], strict=False))
    assert rewrite_instruction(text, 4, np.random.default_rng(3)) == rewrites[3]  # seeded
    assert LIBERO_SUITES["libero_10"] == 520


needs_libero = pytest.mark.skipif(not libero_available(), reason='needs pip install "t3vf-rl[libero]"')


@pytest.mark.slow
@needs_libero
def test_libero_env_specs_serial_and_perturbations():
    from torchrl.envs import SerialEnv
    from torchrl.envs.utils import check_env_specs

    from t3vf_rl.eval.suites.libero import LiberoEnv

    torch.set_num_threads(1)
    eps = [LiberoEpisode("libero_spatial", 0, 0), LiberoEpisode("libero_spatial", 0, 0, "camera", 3, 0),
           LiberoEpisode("libero_spatial", 0, 0, "language", 5, 0)]
    env = LiberoEnv("libero_spatial", episodes=eps, image_size=64, settle_steps=2)
    check_env_specs(env)  # resets (clean episode 0) and steps with random actions
    env.set_episodes(eps)
    clean = env.reset()
    camera = env.reset()
    language = env.reset()
    assert clean[K.IMAGE_KEY].shape == (3, 64, 64) and clean[K.IMAGE_KEY].dtype == torch.uint8
    assert clean[K.STATE_KEY].shape == (8,) and clean[K.EPISODE_ID_KEY].item() == 0
    assert (camera[K.IMAGE_KEY].float() - clean[K.IMAGE_KEY].float()).abs().mean() > 10  # the view moved
    assert torch.allclose(camera[K.STATE_KEY], clean[K.STATE_KEY], atol=1e-3)  # the scene did not
    assert language[K.INSTRUCTION_KEY] != clean[K.INSTRUCTION_KEY]
    held = env.reset()
    assert held[K.EPISODE_ID_KEY].item() == -1  # past the list: holds the last frame, id -1
    assert torch.equal(held[K.IMAGE_KEY], language[K.IMAGE_KEY])
    after = env.step(held.set(K.ACTION_KEY, torch.ones(7)))["next"]
    assert torch.equal(after[K.IMAGE_KEY], held[K.IMAGE_KEY]) and not after["done"].item()  # no physics
    env.close()

    from t3vf_rl.envs.queue import EpisodeQueue

    view = EpisodeQueue(eps[:2]).view()
    a, b = (LiberoEnv("libero_spatial", episodes=view, image_size=64, settle_steps=2) for _ in range(2))
    assert [int(e.reset()[K.EPISODE_ID_KEY]) for e in (a, b, a)] == [0, 1, -1]  # shared: whoever resets next
    a.close()
    b.close()

    serial = SerialEnv(2, lambda: LiberoEnv("libero_spatial", image_size=64, settle_steps=2, max_steps=3))
    check_env_specs(serial)
    td = serial.rollout(5, break_when_any_done=False)
    assert td[K.IMAGE_KEY].shape == (2, 5, 3, 64, 64)
    assert td["next", "truncated"][:, 2].all()  # max_steps=3 truncates the third step
    serial.close()


@pytest.mark.slow
@needs_libero
def test_libero_suite_through_the_eval_cli(tmp_path):
    from t3vf_rl.cli import eval as cli_eval

    suite = LiberoSuite("libero_spatial")
    eps = suite.episodes("eval")
    assert len(eps) == 10 * 50 * (1 + 4 * 5) and eps[0].spec == LiberoEpisode("libero_spatial", 0, 0)
    out = tmp_path / "run"
    rc = cli_eval.main(["--suite", "libero_spatial", "--checkpoint", "t3vf_rl.modules.libero:reference_backbone",
                        "--episodes", "1", "--dimensions", "clean", "--num-envs", "1", "--methods", "base",
                        "--videos", "0", "--no-plots", "--output-dir", str(out)])
    assert rc == 0
    records = [json.loads(x) for x in (out / "episodes.jsonl").read_text().splitlines()]
    rec = records[0]
    assert len(records) == 1 and isinstance(rec["success"], bool) and (rec["success"] or rec["steps"] == 220)
    info = json.loads((out / "eval_info.json").read_text())
    assert info["overall"]["n_episodes"] == 1
