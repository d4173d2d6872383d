"""``t3vf-rl eval`` end to end on the fake suite: output schema, bad arguments, kill-and-resume."""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from t3vf_rl.cli import eval as cli_eval
from t3vf_rl.eval.runner import RECORD_FIELDS

FAKE = ["--suite", "eval.fakes:FakeSuite", "--checkpoint", "eval.fakes:tiny_backbone"]
TESTS = Path(__file__).resolve().parents[1]


def test_smoke_writes_the_run_directory(tmp_path, capsys):
    out = tmp_path / "run"
    rc = cli_eval.main([*FAKE, "--episodes", "1", "--dimensions", "robot", "--num-envs", "1",
                        "--methods", "base", "t3vf", "--batch-size", "2", "--output-dir", str(out)])
    assert rc == 0
    printed = capsys.readouterr().out
    assert "| Model | Robot | Avg |" in printed and "| Base |" in printed and "| Δ |" in printed

    config = json.loads((out / "config.json").read_text())
    assert config["config"]["methods"] == ["base", "t3vf"] and "resolved" in config
    records = [json.loads(x) for x in (out / "episodes.jsonl").read_text().splitlines()]
    assert len(records) == 2
    for r in records:
        assert set(RECORD_FIELDS) <= set(r)
        assert r["dimension"] == "robot" and r["steps"] > 0 and isinstance(r["success"], bool)
    info = json.loads((out / "eval_info.json").read_text())
    assert len(info["per_episode"]) == 2
    agg = info["aggregated"]["t3vf"]
    assert {"overall", "per_dimension", "per_level", "per_task"} <= set(agg)
    assert {"n", "success"} <= set(agg["per_dimension"]["robot"])
    assert {"rate", "low", "high"} <= set(agg["overall"]["success"])
    assert "p_value" in info["summary"]["deltas"]["t3vf"]["avg"]
    assert (out / "results.md").read_text().count("|") > 10
    assert (out / "results.csv").read_text().startswith("method,dimension,n,")


def test_smoke_writes_plots_and_videos(tmp_path, capsys):
    pytest.importorskip("matplotlib", reason="needs the plots extra")
    pytest.importorskip("imageio", reason="needs the video extra")
    out = tmp_path / "run"
    rc = cli_eval.main([*FAKE, "--episodes", "1", "--dimensions", "robot", "--num-envs", "1",
                        "--methods", "base", "t3vf", "--batch-size", "2", "--output-dir", str(out)])
    assert rc == 0
    assert (out / "plots" / "success_by_dimension.png").stat().st_size > 0
    assert (out / "plots" / "adaptation.png").stat().st_size > 0
    videos = sorted(p.parent.name for p in (out / "videos").rglob("*.*"))
    assert videos == ["base", "t3vf"]


@pytest.mark.parametrize(
    "argv, message",
    [
        (["--methods", "tt3vf"], "--methods: invalid value 'tt3vf'; did you mean 't3vf'?"),
        (["--metods", "base"], "'--metods'; did you mean '--methods'?"),
        (["--gate-mode", "window"], "--gate-mode: invalid value 'window'"),
        (["--num-envs", "0"], "--num-envs: got 0; expected an integer >= 1"),
        (["--num-envs", "two"], "argument --num-envs: invalid int value 'two'"),
        (["--rho", "1.5"], "--rho: got 1.5"),
        (["--rho", "1.0"], "--rho: got 1.0"),
        (["--optimizer", "adamm"], "did you mean 'adam'?"),
        (["--reset-policy", "anchor", "--anchor-carry", "1.0"], "--anchor-carry: got 1.0; expected a fraction"),
        (["--anchor-carry", "-0.5"], "--anchor-carry: got -0.5"),
        (["--max-drift", "0"], "--max-drift: got 0.0; expected a finite number > 0"),
        (["--max-updates", "0"], "--max-updates: got 0; expected an integer >= 1"),
        (["--min-loss", "-0.1"], "--min-loss: got -0.1"),
        (["--familiarity", "0"], "--familiarity: got 0.0; expected a finite number > 0 and <= 1"),
        (["--familiarity", "1.5"], "--familiarity: got 1.5"),
        (["--env-backend", "serail"], "--env-backend: invalid value 'serail'; did you mean 'serial'?"),
        (["--levels", "7"], "--levels: got 7"),
        ([*FAKE, "--dimensions", "robto"], "--dimensions: invalid value 'robto'; did you mean 'robot'?"),
        (["--suite", "tabletop", "--split", "evl"], "--split: invalid value 'evl'; did you mean 'eval'"),
        (["--checkpoint", "no-such-checkpoint", "--split", "eval", "--episodes", "1"], "--checkpoint:"),
    ],
)
def test_bad_arguments_are_named(argv, message, capsys, tmp_path):
    rc = cli_eval.main([*argv, "--output-dir", str(tmp_path / "r")])
    err = capsys.readouterr().err
    assert rc == 2
    assert message in err


def test_help_comes_from_the_field_docs(capsys):
    assert cli_eval.main(["--help"]) == 0
    text = " ".join(capsys.readouterr().out.split())  # undo argparse's line wrapping
    assert "--num-envs" in text and "one adaptation slot each" in text and "--reset-policy" in text


def test_killed_run_resumes_without_loss_or_double_count(tmp_path):
    out = tmp_path / "run"
    argv = [sys.executable, "-m", "t3vf_rl", "eval", *FAKE, "--episodes", "0", "--num-envs", "2",
            "--methods", "base", "ttt", "t3vf", "--videos", "0", "--no-plots", "--output-dir", str(out)]
    env = {**os.environ, "PYTHONPATH": str(TESTS) + os.pathsep + os.environ.get("PYTHONPATH", "")}
    proc = subprocess.Popen(argv, cwd=TESTS, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    jsonl = out / "episodes.jsonl"
    deadline = time.time() + 180  # generous: start-up (torch import) takes minutes on a loaded 2-core machine
    while time.time() < deadline and proc.poll() is None:
        if jsonl.exists() and jsonl.read_text().count("\n") >= 5:
            break
        time.sleep(0.01)
    assert proc.poll() is None, "run finished before it could be killed"
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    partial = jsonl.read_text().count("\n")
    assert 5 <= partial < 108
    done = subprocess.run(argv, cwd=TESTS, env=env, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-2000:]
    assert f"({108 - partial} run now)" in done.stdout
    records = [json.loads(x) for x in jsonl.read_text().splitlines()]
    assert len(records) == 108 == len({(r["method"], r["key"]) for r in records})


@pytest.mark.slow
def test_shipped_checkpoint_on_the_tabletop_suite(tmp_path, capsys):
    """The real thing, one Robot episode per method (opt-in: ``pytest -m slow``)."""
    out = tmp_path / "run"
    rc = cli_eval.main(["--episodes", "1", "--dimensions", "robot", "--num-envs", "1", "--videos", "1",
                        "--output-dir", str(out)])
    assert rc == 0
    records = [json.loads(x) for x in (out / "episodes.jsonl").read_text().splitlines()]
    assert [r["method"] for r in records] == ["base", "t3vf"]
    assert records[0]["key"] == records[1]["key"]
    assert sorted(p.parent.name for p in (out / "videos").rglob("*.mp4")) == ["base", "t3vf"]


def test_familiarity_keeps_a_visual_shift_from_adapting(tmp_path):
    """``--familiarity``: camera level-5 episodes are unfamiliar from their first frame (no step accepted, no
    update); clean validation episodes adapt as without the test."""
    out = tmp_path / "run"
    common = ["--checkpoint", "tabletop-perturbed", "--methods", "ttt", "--max-updates", "1", "--familiarity",
              "0.95", "--num-envs", "2", "--videos", "0", "--no-plots", "--no-progress"]
    assert cli_eval.main([*common, "--split", "validation-perturbed", "--dimensions", "camera", "--levels", "5",
                          "--episodes", "2", "--output-dir", str(out / "camera")]) == 0
    assert cli_eval.main([*common, "--split", "validation", "--episodes", "2", "--output-dir", str(out / "clean")]) == 0
    camera = [json.loads(x) for x in (out / "camera" / "episodes.jsonl").read_text().splitlines()]
    clean = [json.loads(x) for x in (out / "clean" / "episodes.jsonl").read_text().splitlines()]
    assert len(camera) == len(clean) == 2
    assert all(r["updates"] == 0 and r["accept_rate"] == 0 for r in camera)
    assert all(r["updates"] == 1 and r["accept_rate"] == 1 for r in clean)
    config = json.loads((out / "camera" / "config.json").read_text())
    assert config["config"]["familiarity"] == 0.95


def test_familiarity_needs_a_suite_with_reference_frames(capsys, tmp_path):
    rc = cli_eval.main([*FAKE, "--methods", "ttt", "--familiarity", "0.95", "--episodes", "1", "--num-envs", "1",
                        "--videos", "0", "--no-plots", "--output-dir", str(tmp_path / "r")])
    assert rc == 2
    assert "--familiarity: suite 'fake' offers no clean reference frames" in capsys.readouterr().err
