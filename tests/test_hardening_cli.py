"""Every user error of the CLIs: exit code 2, one line naming the option and the value, no traceback.

The cases are those of issue 10 ("Hardening"); each fails on the code before it.
"""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from t3vf_rl.cli import collect as cli_collect
from t3vf_rl.cli import eval as cli_eval
from t3vf_rl.cli import reproduce as cli_reproduce
from t3vf_rl.cli import train as cli_train

ROOT = Path(__file__).resolve().parents[1]
FAKE = ["--suite", "eval.fakes:FakeSuite", "--checkpoint", "eval.fakes:tiny_backbone"]


def _one_line_error(capsys, rc, message):
    out = capsys.readouterr()
    assert rc == 2, out
    lines = [x for x in out.err.splitlines() if x.strip()]
    assert len(lines) == 1, out.err
    assert "Traceback" not in out.err
    assert message in lines[0], lines[0]
    return lines[0]


# ------------------------------------------------------------------------------------ t3vf-rl eval
@pytest.mark.parametrize("argv, message", [
    (["--lr", "inf"], "--lr: got inf; expected a finite number > 0"),
    (["--lr", "1e38"], "--lr: got 1e+38"),
    (["--lr", "nan"], "--lr: got nan"),
    (["--weight-decay", "nan"], "--weight-decay: got nan"),
    (["--fixed-threshold", "nan"], "--fixed-threshold: got nan"),
    (["--fixed-threshold", "-1"], "--fixed-threshold: got -1.0; expected a finite number >= 0"),
    (["--device", "banana"], "--device: invalid value 'banana'"),
    (["--output-dir", "/proc/t3vf-run"], "--output-dir: '/proc/t3vf-run' is on a virtual filesystem"),
    (["--max-memory-gb", "0"], "--max-memory-gb: got 0.0"),
])
def test_eval_bad_values(argv, message, capsys):
    _one_line_error(capsys, cli_eval.main([*FAKE, *argv]), message)


def test_eval_output_dir_that_is_a_file(tmp_path, capsys):
    f = tmp_path / "file"
    f.write_text("x")
    _one_line_error(capsys, cli_eval.main([*FAKE, "--output-dir", str(f)]), "is a file; expected a directory")
    _one_line_error(capsys, cli_eval.main([*FAKE, "--output-dir", str(f / "sub")]), "which is a file")


@pytest.mark.skipif(torch.cuda.is_available(), reason="needs a machine without CUDA")
def test_eval_cuda_without_cuda(tmp_path, capsys):
    rc = cli_eval.main([*FAKE, "--device", "cuda", "--output-dir", str(tmp_path / "r")])
    _one_line_error(capsys, rc, "--device: got 'cuda' but CUDA is not available")


def test_eval_unknown_group_fails_before_any_env(tmp_path, capsys):
    rc = cli_eval.main([*FAKE, "--group", "banana", "--output-dir", str(tmp_path / "r")])
    _one_line_error(capsys, rc, "--group: group='banana' is not an adaptable parameter group")
    assert not (tmp_path / "r" / "episodes.jsonl").exists()


@pytest.mark.parametrize("argv, message", [
    (["--num-envs", "10000", "--episodes", "0"], "--max-memory-gb: these options need about"),
    (["--num-samples", "1000000"], "1000000 action samples"),
])
def test_eval_runaway_sizes_fail_with_the_estimate(argv, message, tmp_path, capsys):
    rc = cli_eval.main([*argv, "--output-dir", str(tmp_path / "r")])  # the real tabletop suite
    line = _one_line_error(capsys, rc, message)
    assert "raise --max-memory-gb" in line
    assert not (tmp_path / "r").exists()  # refused before the run directory is made


#: The child's own peak RSS in KB: ``VmHWM`` of its (post-exec) address space where /proc has it. Why not
#: ``ru_maxrss``: Linux carries the parent's high-water mark across fork + exec into it, so a test process
#: that has grown past 1 GB would fail the child for the parent's memory.
_PEAK_KB = ("def peak():\n"
            "    try:\n"
            "        return next(int(x.split()[1]) for x in open('/proc/self/status') if x.startswith('VmHWM'))\n"
            "    except OSError:\n"
            "        import resource; return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss\n")


def test_eval_runaway_sizes_allocate_under_1gb(tmp_path):
    code = (_PEAK_KB + "import sys; from t3vf_rl.cli.main import main; "
            "rc = main(['eval', '--num-envs', '10000', '--episodes', '0', '--output-dir', sys.argv[1]]); "
            "print(rc, peak())")
    out = subprocess.run([sys.executable, "-c", code, str(tmp_path / "r")], capture_output=True, text=True,
                         cwd=ROOT, timeout=120)
    rc, maxrss_kb = out.stdout.split()
    assert rc == "2" and "Traceback" not in out.stderr
    assert int(maxrss_kb) < 1024**2, f"{int(maxrss_kb) / 1024:.0f} MB"


def test_eval_garbage_line_in_episodes_jsonl(tmp_path, capsys):
    out = tmp_path / "run"
    args = [*FAKE, "--episodes", "1", "--dimensions", "robot", "--num-envs", "1", "--methods", "base",
            "--videos", "0", "--no-plots", "--output-dir", str(out)]
    assert cli_eval.main(args) == 0
    lines = (out / "episodes.jsonl").read_text().splitlines()
    (out / "episodes.jsonl").write_text("\n".join([lines[0], "garbage{", lines[0]]) + "\n")
    capsys.readouterr()
    _one_line_error(capsys, cli_eval.main(args), "episodes.jsonl:2: not a JSON record")


def test_bad_arguments_are_refused_before_torch_is_imported(tmp_path):
    code = ("import sys; from t3vf_rl.cli.main import main; "
            "rcs = [main(a) for a in (['eval', '--lr', 'inf'], ['collect', '--num-envs', '0'], "
            "['train', '--dataset', sys.argv[1]], ['reproduce', '--rho', '2'])]; "
            "print(rcs, 'torch' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code, str(tmp_path / "none")], capture_output=True, text=True,
                         cwd=ROOT, timeout=60)
    assert out.stdout.strip() == "[2, 2, 2, 2] False", out.stdout + out.stderr
    assert len(out.stderr.strip().splitlines()) == 4 and "Traceback" not in out.stderr


def test_torchrl_info_lines_only_with_verbose(tmp_path):
    def run(*extra):
        cmd = [sys.executable, "-m", "t3vf_rl.cli.main", "eval", *FAKE, "--episodes", "1", "--dimensions",
               "robot", "--num-envs", "1", "--methods", "t3vf", "--batch-size", "2", "--videos", "0",
               "--no-plots", "--output-dir", str(tmp_path / f"r{len(extra)}"), *extra]
        env = {k: v for k, v in os.environ.items() if k != "RL_LOGGING_LEVEL"}
        env["PYTHONPATH"] = str(ROOT / "tests")
        out = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT, env=env, timeout=120)
        assert out.returncode == 0, out.stderr
        return out.stdout + out.stderr

    quiet, verbose = run(), run("--verbose")
    assert "[torchrl]" not in quiet and "INFO" not in quiet
    assert "[torchrl]" in verbose or "INFO" in verbose


# ------------------------------------------------------------------------------------ reproduce
@pytest.mark.parametrize("content, message", [
    ("{not json", "is not valid JSON"),
    ("[0.05, 2]", "holds a JSON list; expected an object"),
    ('{"lr": "fast"}', "--lr: got 'fast'; expected float"),
    ('{"grad_steps": true}', "--grad-steps: got True; expected int"),
])
def test_reproduce_bad_hparams(content, message, tmp_path, capsys):
    f = tmp_path / "best.json"
    f.write_text(content)
    rc = cli_reproduce.main([*FAKE[:2], "--hparams", str(f), "--output-dir", str(tmp_path / "r")])
    _one_line_error(capsys, rc, message)


# ------------------------------------------------------------------------------------ t3vf-rl collect
@pytest.mark.parametrize("argv, message", [
    (["--tasks", "lift_banana"], "--tasks: invalid value 'lift_banana'"),
    (["--pool", "eval"], "--pool: invalid value 'eval'"),
    (["--episodes-per-task", "0"], "--episodes-per-task: got 0; expected an integer >= 1"),
    (["--episodes-per-task", "-1"], "--episodes-per-task: got -1"),
    (["--episodes-per-task", "1e9"], "--episodes-per-task: invalid int value '1e9'"),
    (["--episodes-per-task", "1000000000"], "--max-memory-gb: these options need about"),
    (["--image-size", "0"], "--image-size: got 0; expected an integer in 8..1024"),
    (["--noise-std", "nan"], "--noise-std: got nan"),
    (["--num-envs", "0"], "--num-envs: got 0"),
    (["--num-envs", "-2"], "--num-envs: got -2"),
    (["--clean-fraction", "2"], "--clean-fraction: got 2.0; expected a finite number >= 0 and <= 1"),
    (["--noise-fraction", "-1"], "--noise-fraction: got -1.0"),
])
def test_collect_bad_values(argv, message, tmp_path, capsys):
    rc = cli_collect.main([*argv, "--output", str(tmp_path / "demos"), "--no-progress"])
    _one_line_error(capsys, rc, message)
    assert not (tmp_path / "demos").exists()


def test_collect_existing_output(tmp_path, capsys):
    (tmp_path / "demos").mkdir()
    rc = cli_collect.main(["--output", str(tmp_path / "demos"), "--episodes-per-task", "1"])
    _one_line_error(capsys, rc, "already exists (pass --overwrite to replace it)")


# ------------------------------------------------------------------------------------ t3vf-rl train
@pytest.fixture
def dataset(tmp_path):
    d = tmp_path / "ds"
    d.mkdir()
    (d / "meta.json").write_text("{}")
    return str(d)


@pytest.mark.parametrize("argv, message", [
    (["--batch-size", "0"], "--batch-size: got 0; expected an integer >= 1"),
    (["--lr", "-1"], "--lr: got -1.0"),
    (["--lr", "nan"], "--lr: got nan"),
    (["--preset", "huge"], "--preset: invalid value 'huge'"),
    (["--model-overrides", "{depth: 3}"], "--model-overrides: not valid JSON"),
    (["--model-overrides", "[3]"], "--model-overrides: got a JSON list; expected an object"),
    (["--model-overrides", '{"depht": 3}'], "--model-overrides: "),
    (["--model-overrides", '{"depth": "three"}'], "--model-overrides: "),
    (["--held-out", "1.5"], "--held-out: got 1.5"),
    (["--steps", "0"], "--steps: got 0; expected an integer >= 1"),
    (["--steps", "-5"], "--steps: got -5"),
    (["--gap", "0"], "--gap: got 0; expected an integer >= 1, or -1"),
    (["--objective", "meta"], "--objective: invalid value 'meta'"),
    (["--objective", "ttt-meta", "--meta-inner-lr", "-1"], "--meta-inner-lr: got -1.0"),
    (["--objective", "ttt-meta", "--meta-inner-rule", "adam"], "--meta-inner-rule: invalid value 'adam'"),
    (["--objective", "ttt-meta", "--meta-group", "banana"], "--meta-group: invalid value 'banana'"),
    (["--objective", "ttt-meta", "--meta-episodes", "0"], "--meta-episodes: got 0"),
    (["--objective", "ttt-meta", "--meta-align-weight", "nan"], "--meta-align-weight: got nan"),
    (["--objective", "ttt-meta", "--meta-align-weight", "1", "--meta-first-order"],
     "--meta-align-weight: needs the second-order graph"),
])
def test_train_bad_values(argv, message, dataset, tmp_path, capsys):
    rc = cli_train.main(["--dataset", dataset, "--output", str(tmp_path / "run"), *argv])
    _one_line_error(capsys, rc, message)
    assert not (tmp_path / "run" / "final").exists()


def test_train_missing_dataset_and_output_file(dataset, tmp_path, capsys):
    _one_line_error(capsys, cli_train.main(["--dataset", str(tmp_path / "none")]), "--dataset: ")
    f = tmp_path / "out"
    f.write_text("")
    _one_line_error(capsys, cli_train.main(["--dataset", dataset, "--output", str(f)]), "--output: ")


# ------------------------------------------------------------------------------------ defaults
def test_eval_takes_its_ttt_and_gate_settings_from_their_configs(monkeypatch):
    """EvalConfig's TTT/gate defaults, choices and range checks are TTTConfig's and GateConfig's (no copy)."""
    import dataclasses

    from t3vf_rl.eval.config import OPTIMIZER_CHOICES, RESET_CHOICES, EvalConfig
    from t3vf_rl.eval.ttt_settings import TTT_SETTINGS, resolve_ttt_settings
    from t3vf_rl.modules.contract import DEFAULT_GROUP
    from t3vf_rl.transforms import gate as gate_transform
    from t3vf_rl.ttt import OPTIMIZERS, RESET_POLICIES, GateConfig, TTTConfig
    from t3vf_rl.ttt import config as ttt_config
    from t3vf_rl.validation import ConfigError

    cfg, ttt, gate = EvalConfig(), TTTConfig(), GateConfig()
    assert all(getattr(cfg, name) is None for name in TTT_SETTINGS)  # unset: the checkpoint's, else the paper's
    resolve_ttt_settings(cfg)  # tabletop-perturbed has no ttt metadata: the paper's defaults
    shared = [f.name for f in dataclasses.fields(TTTConfig) if hasattr(cfg, f.name)]
    assert len(shared) == 11 and all(getattr(cfg, name) == getattr(ttt, name) for name in shared), shared
    assert (cfg.window, cfg.warmup, cfg.rho) == (gate.window, gate.warmup, gate.rho)
    assert OPTIMIZER_CHOICES is OPTIMIZERS and RESET_CHOICES is RESET_POLICIES
    # below the ttt layer the torch side keeps its own copies: they must agree
    assert ttt_config.GATE_MODES == gate_transform.GATE_MODES
    assert ttt_config.INTERPOLATIONS == gate_transform._INTERPOLATIONS
    assert ttt_config.DEFAULT_GROUP == DEFAULT_GROUP
    # EvalConfig.validate() runs TTTConfig.validate(): a tighter bound there is one here too
    EvalConfig(lr=2.0).validate()
    monkeypatch.setattr(ttt_config, "MAX_LR", 1.0)
    with pytest.raises(ConfigError, match="--lr: got 2.0; expected a finite number > 0 and <= 1"):
        EvalConfig(lr=2.0).validate()


def test_eval_help_imports_no_torch():
    code = ("import sys; from t3vf_rl.cli.main import main; rc = main(['eval', '--help']); "
            "print(rc, 'torch' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, timeout=60)
    assert out.stdout.split()[-2:] == ["0", "False"], out.stdout[-2000:] + out.stderr
    assert "--reset-policy {episode,never,anchor,deferred}" in out.stdout and "--optimizer {adam,adamw,sgd,nsgd}" in out.stdout


def test_collect_image_size_range_is_the_env_range():
    from t3vf_rl.envs.tabletop import MAX_IMAGE_SIZE

    assert cli_collect.IMAGE_SIZES == (8, MAX_IMAGE_SIZE)


def test_help_lists_options_from_the_config_source(capsys):
    assert cli_collect.main(["--help"]) == 0 and cli_train.main(["--help"]) == 0
    text = capsys.readouterr().out
    assert "--episodes-per-task" in text and "Expert episodes attempted per task" in text
    assert "--max-memory-gb" in text and "--held-out" in text and "--verbose" in text


def test_json_of_an_eval_config_round_trips():
    from t3vf_rl.eval.config import EvalConfig

    cfg = EvalConfig(max_memory_gb=16.0, verbose=True)
    assert EvalConfig.from_dict(json.loads(json.dumps(cfg.to_dict()))) == cfg
