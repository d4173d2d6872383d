"""Hardening of the evaluation run: run-directory lock, weight fingerprints on resume, defaults on resume,
non-finite observations, skipped updates in the records and tables."""

import json
import os
import signal
import socket
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from t3vf_rl.cli import eval as cli_eval
from t3vf_rl.eval.config import ConfigError, EvalConfig
from t3vf_rl.eval.report import efficiency, efficiency_table
from t3vf_rl.eval.session import RunLock, _check_resume

ROOT = Path(__file__).resolve().parents[1]
FAKE = ["--suite", "eval.fakes:FakeSuite", "--checkpoint", "eval.fakes:tiny_backbone"]
SMALL = ["--episodes", "1", "--dimensions", "robot", "--num-envs", "1", "--batch-size", "2", "--videos", "0",
         "--no-plots"]


def _err(capsys):
    err = capsys.readouterr().err
    assert "Traceback" not in err
    return err


# ------------------------------------------------------------------------------------ the lock
def test_a_second_writer_is_refused_with_pid_and_host(tmp_path, capsys):
    run = tmp_path / "run"
    run.mkdir()
    holder = subprocess.Popen(
        [sys.executable, "-c", "import sys, time; from t3vf_rl.eval.session import RunLock; "
         "RunLock(sys.argv[1]).acquire(); print('locked', flush=True); time.sleep(60)", str(run)],
        stdout=subprocess.PIPE, text=True, cwd=ROOT)
    try:
        assert holder.stdout.readline().strip() == "locked"
        rc = cli_eval.main([*FAKE, *SMALL, "--output-dir", str(run)])
        err = _err(capsys)
        assert rc == 2
        assert f"in use by another run (pid {holder.pid} on {socket.gethostname()}" in err
        assert not (run / "episodes.jsonl").exists()
    finally:
        holder.send_signal(signal.SIGKILL)  # dies holding the lock: a stale lock file stays behind
        holder.wait()
    assert json.loads((run / ".lock").read_text())["pid"] == holder.pid
    assert cli_eval.main([*FAKE, *SMALL, "--output-dir", str(run)]) == 0  # taken over
    assert (run / ".lock").read_text() == ""  # released at the end


def test_lock_in_process():
    import tempfile

    d = tempfile.mkdtemp()
    with RunLock(d):
        with pytest.raises(ConfigError, match=f"pid {os.getpid()}"):
            RunLock(d).acquire()
    RunLock(d).acquire().release()


# ------------------------------------------------------------------------------------ resume
def test_resume_refuses_other_weights(tmp_path, capsys):
    out = tmp_path / "run"
    assert cli_eval.main([*FAKE, *SMALL, "--methods", "base", "--output-dir", str(out)]) == 0
    cfg = json.loads((out / "config.json").read_text())
    assert cfg["resolved"]["checkpoint_sha256"].startswith("state-sha256:")
    other = ["--suite", "eval.fakes:FakeSuite", "--checkpoint", "eval.fakes:tiny_backbone_b"]
    capsys.readouterr()
    assert cli_eval.main([*other, *SMALL, "--methods", "base", "--output-dir", str(out)]) == 2
    err = _err(capsys)
    assert "--checkpoint: " in err and "was run with other weights" in err


def _saved(tmp_path, checkpoint, fingerprint, **config):
    run = tmp_path / "run"
    run.mkdir(exist_ok=True)
    cfg = EvalConfig(checkpoint=checkpoint, **config).to_dict()
    (run / "config.json").write_text(json.dumps({"config": cfg, "resolved": {"checkpoint_sha256": fingerprint}}))
    return run


def test_resume_compares_weights_not_paths(tmp_path):
    from t3vf_rl.modules.checkpoint import PACKAGED_DIR, checkpoint_fingerprint

    fp = checkpoint_fingerprint("tabletop-perturbed")
    run = _saved(tmp_path, "tabletop-perturbed", fp)
    path = str(PACKAGED_DIR / "tabletop-perturbed")
    assert checkpoint_fingerprint(path) == fp
    assert _check_resume(run, EvalConfig(checkpoint=path), fp) is not None  # same weights, other spelling
    with pytest.raises(ConfigError, match="other weights"):  # same path, replaced weights
        _check_resume(run, EvalConfig(checkpoint="tabletop-perturbed"), "sha256:" + "0" * 64)


def test_weights_replaced_behind_the_same_path_change_the_fingerprint(tmp_path):
    from t3vf_rl.modules.checkpoint import checkpoint_fingerprint, save_checkpoint
    from t3vf_rl.modules.reference import ReferenceVF, ReferenceVFConfig

    torch.manual_seed(0)
    save_checkpoint(ReferenceVF(ReferenceVFConfig.tiny()), tmp_path / "ckpt")
    before = checkpoint_fingerprint(tmp_path / "ckpt")
    torch.manual_seed(1)
    save_checkpoint(ReferenceVF(ReferenceVFConfig.tiny()), tmp_path / "ckpt")
    assert checkpoint_fingerprint(tmp_path / "ckpt") != before


def test_resume_defaults_equal_their_explicit_values(tmp_path):
    run = _saved(tmp_path, "x", "sha256:a")
    assert _check_resume(run, EvalConfig(checkpoint="x", rho=0.3), "sha256:a") is not None
    with pytest.raises(ConfigError, match=r"--rho \(run has 0.3, got 0.4\)"):
        _check_resume(run, EvalConfig(checkpoint="x", rho=0.4), "sha256:a")
    run = _saved(tmp_path, "x", "sha256:a", gate_mode="history")
    assert _check_resume(run, EvalConfig(checkpoint="x", gate_mode="history", rho=0.7), "sha256:a") is not None


def test_resume_with_explicit_default_end_to_end(tmp_path, capsys):
    out = tmp_path / "run"
    assert cli_eval.main([*FAKE, *SMALL, "--methods", "t3vf", "--output-dir", str(out)]) == 0
    assert cli_eval.main([*FAKE, *SMALL, "--methods", "t3vf", "--rho", "0.3", "--output-dir", str(out)]) == 0


# ------------------------------------------------------------------------------------ non-finite inputs
@pytest.mark.parametrize("suite, what", [("NaNStateSuite", "nan"), ("InfStateSuite", "inf")])
def test_non_finite_observation_is_a_named_error(suite, what, tmp_path, capsys):
    out = tmp_path / "run"
    rc = cli_eval.main(["--suite", f"eval.fakes_nonfinite:{suite}", "--checkpoint", "eval.fakes:tiny_backbone",
                        "--episodes", "2", "--dimensions", "robot", "--num-envs", "1", "--methods", "base",
                        "--videos", "0", "--no-plots", "--output-dir", str(out)])
    err = _err(capsys)
    assert rc == 2, err
    line = err.strip().splitlines()[-1]
    assert "method 'base', episode reach_" in line and "env 0 (episode id 1)" in line
    assert "non-finite observation ('observation', 'state')" in line and "before the policy read it" in line
    records = [json.loads(x) for x in (out / "episodes.jsonl").read_text().splitlines()]
    assert len(records) == 1  # the episode before the bad one is kept (resumable)


def test_non_finite_action_from_finite_observations_names_the_action():
    from tensordict import TensorDict

    from t3vf_rl import keys as K
    from t3vf_rl.transforms import FiniteCheck, NonFiniteError

    # a finite but absurd state overflows the policy (x * x in float32 -> inf - inf = nan); the env's
    # FiniteCheck refuses the action with the observations' magnitudes
    state = torch.tensor([[0.5, 0.5], [1e30, 0.0]])
    td = TensorDict({K.STATE_KEY: state, K.ACTION_KEY: state * state - state * state,
                     K.EPISODE_ID_KEY: torch.tensor([[3], [4]])}, [2])
    with pytest.raises(NonFiniteError, match=r"env 1 \(episode id 4\): the policy's action 'action' is non-finite "
                                             r"\(observations: \('observation', 'state'\) max \|x\| = 1e\+30"):
        FiniteCheck(observation_keys=[K.STATE_KEY])(td)
    ok = TensorDict({K.STATE_KEY: torch.ones(2, 2), K.ACTION_KEY: torch.zeros(2, 2)}, [2])
    assert FiniteCheck()(ok) is ok


# ------------------------------------------------------------------------------------ skipped updates
def test_skipped_updates_in_records_csv_and_tables(tmp_path, capsys):
    out = tmp_path / "run"
    rc = cli_eval.main(["--suite", "eval.fakes:FakeSuite", "--checkpoint", "eval.fakes_nonfinite:nan_loss_backbone",
                        *SMALL, "--methods", "base", "t3vf", "--gate-mode", "history", "--warmup", "100",
                        "--output-dir", str(out)])
    assert rc == 0
    printed = capsys.readouterr().out
    records = [json.loads(x) for x in (out / "episodes.jsonl").read_text().splitlines()]
    t3vf = next(r for r in records if r["method"] == "t3vf")
    base = next(r for r in records if r["method"] == "base")
    assert t3vf["skipped_updates"] > 0 and t3vf["updates"] == 0 and base["skipped_updates"] == 0
    assert "skipped_updates" in (out / "episodes.csv").read_text().splitlines()[0]
    assert "query update(s) were skipped" in printed
    eff = efficiency(records, methods=("base", "t3vf"))
    assert eff["t3vf"]["skipped_per_episode"] == t3vf["skipped_updates"]
    assert "Skipped / episode" in efficiency_table(eff)


def test_plots_are_optional(tmp_path, monkeypatch, capsys):
    """Without matplotlib (the ``plots`` extra) an eval still runs; plots are skipped with a warning."""
    monkeypatch.setitem(sys.modules, "matplotlib", None)  # `import matplotlib` now raises ImportError
    out = tmp_path / "run"
    assert cli_eval.main([*FAKE, *SMALL, "--methods", "base", "--plots", "--output-dir", str(out)]) == 0
    assert (out / "results.md").exists() and not list((out / "plots").glob("*.png"))


def test_smoke_test_passes_without_the_plots_extra(tmp_path, monkeypatch, capsys):
    sys.path.insert(0, str(ROOT / "tests"))
    from eval import test_cli

    monkeypatch.setitem(sys.modules, "matplotlib", None)
    monkeypatch.setitem(sys.modules, "imageio", None)
    test_cli.test_smoke_writes_the_run_directory(tmp_path, capsys)
