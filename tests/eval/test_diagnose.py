"""``t3vf-rl diagnose`` on the fake suite and tiny backbones: schema, consistency with the real loop, oracle, errors."""

import copy
import json

import pytest
import torch
from tensordict import TensorDict

from eval.fakes import FakeSuite, SeededTinyBackbone
from t3vf_rl import keys as K
from t3vf_rl.cli import diagnose as cli_diagnose
from t3vf_rl.cli.main import main as cli_main
from t3vf_rl.eval.diagnose import (
    DiagnoseConfig,
    Trajectory,
    Version,
    auc_within,
    heldout_gains,
    mean_ci,
    replay_versions,
    run_diagnose,
    run_method,
)
from t3vf_rl.eval.diagnose._replay import _actions
from t3vf_rl.eval.foresight_quality import (
    MARK_BEGIN,
    blurred_context,
    quality_sums,
    summarize_quality,
    write_model_card_section,
)
from t3vf_rl.eval.runner import load_backbone, load_suite, method_for, policy_seed, select_episodes
from t3vf_rl.eval.video import compose_frames, panel_labels
from t3vf_rl.ttt.trainer import TTTConfig, TTTTrainer

FAKE = dict(checkpoint="eval.fakes:tiny_backbone", suite="eval.fakes:FakeSuite", split="validation")
SCHEMA = {"heldout_gain", "episodes", "action_shift", "noise_shift", "gained", "lost", "auc_within_level",
          "oracle_gained", "oracle_lost"}


@pytest.fixture(autouse=True)
def _one_thread():
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


# ------------------------------------------------------------------ a fake suite with an expert
class ActionLossTiny(SeededTinyBackbone):
    """The tiny backbone plus the optional contract method ``action_loss`` (MSE of the mean action)."""

    def action_loss(self, inputs, actions, mask=None, group=None):
        h, _ = self._hidden(inputs.get(K.IMAGE_KEY), inputs.get(K.STATE_KEY), inputs.get(K.SLOT_KEY))
        mean = torch.tanh(self.action_head(h[:, -1])).reshape(actions.shape)
        err = (mean - actions).pow(2).mean(-1)
        m = torch.ones_like(err) if mask is None else mask.float()
        return (err * m).sum(-1) / m.sum(-1).clamp_min(1)


def action_loss_tiny():
    return ActionLossTiny(num_slots=1, num_samples=5, seed=0)


class ExpertFakeSuite(FakeSuite):
    """FakeSuite whose expert moves straight to the goal (read from each env's true state)."""

    def expert_actions(self, env):
        while hasattr(env, "base_env"):
            env = env.base_env
        subs = env._envs if hasattr(env, "_envs") else [env]
        return torch.stack([((e.goal - e.pos) / 0.3).clamp(-1, 1) for e in subs])


def _cfg(**kw):
    base = dict(FAKE, episodes=2, num_envs=2, batch_size=2, gap=2, updates=(1, 2), plots=False)
    base.update(kw)
    return DiagnoseConfig(**base).validate()


# ------------------------------------------------------------------ schema and outputs
def test_diagnose_json_has_the_issue_schema(tmp_path):
    cfg = _cfg(output_dir=str(tmp_path), plots=True, suite="eval.test_diagnose:ExpertFakeSuite",
               checkpoint="eval.test_diagnose:action_loss_tiny")
    res = run_diagnose(cfg)
    data = json.loads((tmp_path / "diagnose.json").read_text())
    assert data["checkpoint"] == cfg.checkpoint and data["split"] == "validation"
    assert set(data["per_dimension"]) == {"camera", "robot", "light"}
    for cell in [*data["per_dimension"].values(), data["overall"]]:
        assert SCHEMA <= set(cell)
        assert set(cell["heldout_gain"]) == {"1", "2"}
        assert cell["episodes"] == (6 if cell is data["overall"] else 2)
        assert isinstance(cell["gained"], int) and isinstance(cell["lost"], int)
        assert isinstance(cell["oracle_gained"], int) and isinstance(cell["oracle_lost"], int)
    assert sum(c["episodes"] for c in data["per_dimension"].values()) == data["overall"]["episodes"]
    assert data["overall"]["heldout_gain"]["1"] is not None  # some episode reached an update
    assert data["overall"]["noise_shift"] > 0
    rows = [json.loads(x) for x in (tmp_path / "episodes.jsonl").read_text().splitlines()]
    assert len(rows) == 6 and all(r["oracle_success"] is not None for r in rows)
    gained = sum(1 for r in rows if r["method_success"] and not r["base_success"])
    assert gained == data["overall"]["gained"]
    md = (tmp_path / "diagnose.md").read_text()
    assert "Held-out foresight gain" in md and "| overall |" in md and "blurred o_t" in md
    assert (tmp_path / "plots" / "heldout_gain.png").stat().st_size > 0
    assert (tmp_path / "plots" / "flips.png").stat().st_size > 0
    assert res.data["overall"]["foresight_quality"]["pairs"] > 0


def test_no_oracle_without_an_expert_or_an_action_loss(tmp_path):
    res = run_diagnose(_cfg(output_dir=str(tmp_path), dimensions=("camera",), episodes=1))
    cell = res.data["overall"]
    assert cell["oracle_gained"] is None and cell["oracle_lost"] is None and cell["episodes"] == 1


# ------------------------------------------------------------------ consistency with the real loop
@pytest.mark.parametrize("method", ["ttt", "t3vf"])
def test_replay_reproduces_the_closed_loop_first_update(method):
    """Before its first update a TTT episode is the base episode, so the replayed q_1 must equal the real one."""
    cfg = _cfg(method=method, window=2, episodes=3)
    suite, backbone = load_suite(cfg.suite), load_backbone(cfg.checkpoint)
    episodes = select_episodes(suite.episodes("validation"), per_dimension=3)
    base = run_method("base", method_for("base", cfg), episodes, backbone, suite, cfg)
    adapted = run_method(method, method_for(method, cfg), episodes, backbone, suite, cfg, record_group=cfg.group)
    ttt_cfg = TTTConfig(batch_size=cfg.batch_size, lr=cfg.lr)
    replayed = replay_versions(backbone, base, ttt_cfg, gap=cfg.gap, max_updates=2, use_gate=method == "t3vf")
    by_key = {t.episode.key: t for t in adapted}
    compared = 0
    for traj, vers in zip(base, replayed, strict=True):
        real = by_key[traj.episode.key].versions
        assert real and real[0].k == 0 and real[0].first_step == 0
        if len(real) < 2 or len(vers) < 2:
            assert (len(real) < 2) == (len(vers) < 2) or real[1].first_step >= traj.length
            continue
        assert vers[1].first_step == real[1].first_step
        for name, p in vers[1].params.items():
            torch.testing.assert_close(p, real[1].params[name], atol=1e-6, rtol=0)
        compared += 1
    assert compared >= 2


def test_recorded_actions_are_reproduced_offline():
    """The offline action recomputation (checkpoint q, the episode's own seeded noise) gives the executed actions."""
    cfg = _cfg(episodes=1)
    suite, backbone = load_suite(cfg.suite), load_backbone(cfg.checkpoint)
    episodes = select_episodes(suite.episodes("validation"), per_dimension=1)
    base = run_method("base", method_for("base", cfg), episodes, backbone, suite, cfg)
    from t3vf_rl.ttt.recipe import make_policy

    model = copy.deepcopy(backbone)
    for traj in base:
        n = traj.length
        seeds = torch.full((n,), policy_seed(traj.episode, cfg.seed))
        acts = _actions(make_policy(model), traj.inputs, torch.arange(n), torch.zeros(n, dtype=torch.long),
                        seeds, *model.action_noise_shape)
        torch.testing.assert_close(acts, traj.action, atol=1e-6, rtol=0)


# ------------------------------------------------------------------ the held-out gain itself
def _static_trajectory(length: int = 12) -> Trajectory:
    g = torch.Generator().manual_seed(0)
    image = torch.randint(0, 256, (3, 8, 8), dtype=torch.uint8, generator=g)
    inputs = TensorDict({K.IMAGE_KEY: image.expand(length, -1, -1, -1).clone(),
                         K.STATE_KEY: torch.zeros(length, 2)}, [length])
    return Trajectory(None, inputs, torch.zeros(length, 2), torch.ones(length, dtype=torch.bool))


def test_heldout_gain_is_zero_for_the_checkpoint_and_positive_when_later_pairs_repeat():
    backbone = SeededTinyBackbone()
    traj = _static_trajectory()
    cfg = TTTConfig(batch_size=2, lr=5e-2)
    vers = replay_versions(backbone, [traj], cfg, gap=2, max_updates=3, use_gate=False)[0]
    assert [v.k for v in vers] == [0, 1, 2, 3] and [v.first_step for v in vers[1:]] == [3, 5, 7]  # one update per B=2 pairs
    same = [Version(1, 3, vers[0].params)]  # "adapted" = the checkpoint: no gain
    gain0 = heldout_gains(backbone, [traj], [same], group="image_queries", gap=2, ks=[1], early_steps=4)[0]
    assert gain0["gain"][1] == pytest.approx(0.0, abs=1e-7) and gain0["pairs"][1] == 12 - 2 - 3
    # a static scene: the held-out pairs equal the trained ones, so fitting them must help
    gain = heldout_gains(backbone, [traj], [vers], group="image_queries", gap=2, ks=[1, 3], early_steps=4)[0]
    assert 0 < gain["gain"][1] < gain["gain"][3]
    assert gain["early_error"] == pytest.approx(float(gain["losses"][:4].mean()))


def test_gate_decisions_restrict_the_replay():
    backbone = SeededTinyBackbone()
    traj = _static_trajectory()
    traj.accept[:] = False
    vers = replay_versions(backbone, [traj], TTTConfig(batch_size=2), gap=2, max_updates=3, use_gate=True)[0]
    assert [v.k for v in vers] == [0]  # nothing accepted, nothing trained


# ------------------------------------------------------------------ statistics
def test_auc_counts_only_pairs_within_a_stratum():
    items = [("a", 0.9, True), ("a", 0.1, False), ("b", 0.05, True), ("b", 0.5, False)]
    res = auc_within(items)
    assert res["auc"] == 0.5 and res["pairs"] == 2  # pooled over strata it would be 0.75
    assert auc_within([("a", 1.0, True), ("a", 0.0, False), ("a", 0.5, False)])["auc"] == 1.0
    assert auc_within([("a", 1.0, True), ("b", 0.0, False)])["auc"] is None


def test_mean_ci_covers_the_mean_and_skips_missing():
    r = mean_ci([0.1, -0.1, None, float("nan")])
    assert r["n"] == 2 and r["mean"] == pytest.approx(0.0) and r["ci"][0] < 0 < r["ci"][1]
    assert mean_ci([None])["mean"] is None and mean_ci([0.3])["ci"] is None


# ------------------------------------------------------------------ foresight quality
def test_quality_uses_only_changing_pixels_and_the_heads_blur():
    cur = torch.zeros(2, 3, 8, 8)
    cur[:, :, :2, :2] = 1.0
    tgt = torch.zeros(2, 3, 8, 8)
    tgt[:, :, 2:4, 2:4] = 1.0  # a 2x2 block moves: 8 changing pixels per pair
    perfect = quality_sums(tgt, cur, tgt, context_size=2)
    q = summarize_quality(perfect)
    assert q["pixels"] == 16 and q["changing_fraction"] == pytest.approx(16 / 128)
    assert q["mse_changing"]["foresight"] == 0 and q["mse_changing"]["copy"] == 1.0
    assert 0 < q["mse_changing"]["blur"] < 1.0 and q["copy_over_foresight"] is None
    flat = torch.full((1, 3, 8, 8), 0.25)
    torch.testing.assert_close(blurred_context(flat, 2), flat)  # a constant frame blurs to itself
    below = quality_sums(cur, cur, cur * 0.96, context_size=2)  # under the threshold: nothing changes
    assert below["pixels"] == 0 and summarize_quality(below)["mse_changing"]["foresight"] is None


def test_model_card_section_is_replaced_in_place(tmp_path):
    card = tmp_path / "MODEL_CARD.md"
    card.write_text("# card\n\ntext\n")
    write_model_card_section(card, "| a |", title="FQ", note="first")
    write_model_card_section(card, "| b |", title="FQ", note="second")
    text = card.read_text()
    assert text.count(MARK_BEGIN) == 1 and "| b |" in text and "| a |" not in text and text.startswith("# card")


# ------------------------------------------------------------------ the pluggable loss, labels, CLI
def test_trainer_loss_fn_replaces_the_image_loss():
    backbone = SeededTinyBackbone(num_slots=2)
    seen = {}

    def loss_fn(bb, pairs, group):
        seen["keys"] = set(pairs.keys())
        return bb.adapted_parameters(group)["image_queries.weight"][pairs.get(("inputs", *K.SLOT_KEY))].pow(2).sum((1, 2))

    trainer = TTTTrainer(backbone, TTTConfig(batch_size=2, lr=0.1), loss_fn=loss_fn)
    before = backbone.image_queries.weight.detach().clone()
    trainer.observe(SeededTinyBackbone.random_pairs(2, slots=[1, 1]))
    assert trainer.update().slots.tolist() == [1]
    after = backbone.image_queries.weight.detach()
    assert after[1].norm() < before[1].norm() and torch.equal(after[0], before[0])
    assert "target_image" in seen["keys"]
    bad = TTTTrainer(SeededTinyBackbone(num_slots=1), TTTConfig(batch_size=2), loss_fn=lambda *a: torch.zeros(3))
    bad.observe(SeededTinyBackbone.random_pairs(2, slots=[0, 0]))
    with pytest.raises(ValueError, match="loss_fn returned shape"):
        bad.update()


def test_reference_action_loss_cached_equals_raw_and_reaches_the_image_queries():
    from t3vf_rl.modules import ReferenceVF, ReferenceVFConfig

    model = ReferenceVF(ReferenceVFConfig.tiny()).eval()
    n, c = 3, model.config
    g = torch.Generator().manual_seed(0)
    td = TensorDict({K.IMAGE_KEY: torch.randint(0, 256, (n, 3, c.image_size, c.image_size), dtype=torch.uint8,
                                                generator=g),
                     K.STATE_KEY: torch.randn(n, c.state_dim, generator=g),
                     K.INSTRUCTION_TOKENS_KEY: torch.randint(1, 100, (n, c.max_instruction_length), generator=g),
                     K.SLOT_KEY: torch.zeros(n, dtype=torch.long)}, [n])
    cached = model(td.clone()).select(*model.pair_input_keys)
    actions = torch.rand(n, c.chunk_size, c.action_dim) * 2 - 1
    mask = torch.zeros(n, c.chunk_size, dtype=torch.bool)
    mask[:, 0] = True
    torch.manual_seed(1)
    raw_loss = model.action_loss(td, actions, mask, group="image_queries")
    torch.manual_seed(1)
    cached_loss = model.action_loss(cached, actions, mask, group="image_queries")
    torch.testing.assert_close(raw_loss, cached_loss, atol=1e-5, rtol=1e-5)
    (grad,) = torch.autograd.grad(cached_loss.sum(), [model.image_queries.weight])
    assert grad.abs().sum() > 0


def test_video_panels_are_labelled():
    f = {"attained": torch.zeros(3, 3, 16, 16, dtype=torch.uint8),
         "foresight": torch.zeros(3, 3, 16, 16, dtype=torch.uint8),
         "foresight_before": torch.zeros(3, 3, 16, 16, dtype=torch.uint8)}
    assert [a for a, _ in panel_labels(f)] == ["observation o_t", "foresight of o_t", "foresight of o_t"]
    plain = compose_frames(f, gap=1, scale=4, labels=False)
    labelled = compose_frames(f, gap=1, scale=4)
    assert labelled.shape[1] == plain.shape[1] + 26
    assert labelled[:, :26].float().mean() > 0  # text drawn in the strip
    assert torch.equal(labelled[:, 26:], plain)  # the panels themselves unchanged


@pytest.mark.parametrize("argv, message", [
    (["--split", "eval"], "--split: got 'eval'; the diagnosis chooses hyperparameters"),
    (["--split", "eval-camera"], "refuses the eval* splits"),
    (["--method", "base"], "--method: invalid value 'base'"),
    (["--updates", "0"], "--updates: got 0"),
    (["--change-threshold", "1.5"], "--change-threshold: got 1.5"),
    (["--num-envs", "0"], "--num-envs: got 0"),
])
def test_bad_arguments_exit_2(argv, message, capsys):
    assert cli_diagnose.main(argv) == 2
    err = capsys.readouterr().err
    assert message in err and "Traceback" not in err


def test_cli_end_to_end(tmp_path, capsys):
    rc = cli_main(["diagnose", "--checkpoint", FAKE["checkpoint"], "--suite", FAKE["suite"], "--split",
                   "validation", "--episodes", "1", "--dimensions", "light", "--num-envs", "1", "--gap", "2",
                   "--batch-size", "2", "--updates", "1", "--no-plots", "--output-dir", str(tmp_path)])
    assert rc == 0
    assert "# Adaptation diagnosis" in capsys.readouterr().out
    assert json.loads((tmp_path / "diagnose.json").read_text())["overall"]["episodes"] == 1
    assert cli_main(["diagnose", "--group", "nope", *[a for k, v in FAKE.items() for a in (f"--{k}", v)],
                     "--output-dir", str(tmp_path)]) == 2


def test_oracle_adapts_with_expert_labels_and_resets_every_episode():
    cfg = _cfg(episodes=4, num_envs=2, lr=0.5, suite="eval.test_diagnose:ExpertFakeSuite",
               checkpoint="eval.test_diagnose:action_loss_tiny")
    suite, backbone = load_suite(cfg.suite), load_backbone(cfg.checkpoint)
    episodes = select_episodes(suite.episodes("validation"), per_dimension=4)
    base = {t.episode.key: t for t in run_method("base", method_for("base", cfg), episodes, backbone, suite, cfg)}
    torch.manual_seed(0)
    oracle = run_method("oracle", method_for("base", cfg), episodes, backbone, suite, cfg,
                        oracle=True)
    changed = 0
    for traj in oracle:
        ref = base[traj.episode.key]
        # every episode starts from the checkpoint q (reset), with the same observation and noise as base
        torch.testing.assert_close(traj.action[0], ref.action[0], atol=1e-6, rtol=0)
        n = min(traj.length, ref.length)
        changed += int(not torch.allclose(traj.action[:n], ref.action[:n], atol=1e-6))
    assert changed > 0  # the expert-label updates moved the actions
