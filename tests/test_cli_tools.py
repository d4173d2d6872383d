"""The former module scripts as ``t3vf-rl`` subcommands: registered, validated (exit code 2, one line), working."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from t3vf_rl.cli import main as cli

ROOT = Path(__file__).resolve().parents[1]
TOOLS = ["evaluate-checkpoint", "foresight-quality", "model-card", "evaluate-experts", "contact-sheet",
         "dynamics-sheet"]


@pytest.mark.parametrize("command", TOOLS)
def test_tool_is_a_subcommand_with_help(command, capsys):
    assert command in cli.COMMANDS
    assert cli.main([command, "--help"]) == 0
    assert f"usage: t3vf-rl {command}" in capsys.readouterr().out


@pytest.mark.parametrize("argv, message", [
    (["evaluate-checkpoint", "tabletop-clean", "--level", "9"], "--level: got 9; expected an integer in 1..5"),
    (["evaluate-checkpoint", "tabletop-clean", "--mode", "randm"], "--mode: invalid value 'randm'; did you mean 'random'?"),
    (["evaluate-checkpoint", "tabletop-clean", "--num-envs", "two"], "argument --num-envs: invalid int value 'two'"),
    (["evaluate-checkpoint", "tabletop-clean", "--dataset", "/nowhere"], "--dataset: '/nowhere/meta.json' does not exist"),
    (["foresight-quality", "--threshold", "1.5"], "--threshold: got 1.5; expected a finite number > 0 and < 1"),
    (["foresight-quality", "--from-diagnose", "/nowhere.json"], "--from-diagnose: '/nowhere.json' does not exist"),
    (["foresight-quality", "--episodes", "0"], "--episodes: got 0; expected an integer >= 1"),
    (["model-card", "tabletop-x", "/nowhere", "b.json"], "run_dir: '/nowhere/model/model.safetensors' does not exist"),
    (["model-card", "../evil", "run", "b.json"], "name: got '../evil'; expected a directory name"),
    (["evaluate-experts", "--pool", "test"], "--pool: invalid value 'test'"),
    (["evaluate-experts", "--out", "/proc/x.md"], "--out: '/proc' is on a virtual filesystem"),
    (["contact-sheet", "--image-size", "2"], "--image-size: got 2; expected an integer >= 8"),
    (["dynamics-sheet", "--tasks", "lift_rd"], "--tasks: invalid value 'lift_rd'; did you mean 'lift_red'?"),
    (["contact-sheet", "--bogus"], "unrecognized arguments: --bogus"),
    (["contact-sheet", "--suite", "libero_100"], "--suite: invalid value 'libero_100' (expected 'tabletop' or a LIBERO"),
])
def test_bad_arguments_are_one_line_with_exit_code_2(argv, message, capsys):
    assert cli.main(argv) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"t3vf-rl {argv[0]}: error: ") and message in err and err.count("\n") == 1, err


def test_bad_arguments_are_refused_before_torch_is_imported():
    code = ("import sys; from t3vf_rl.cli.main import main; "
            "rc = main(['evaluate-checkpoint', 'tabletop-clean', '--level', '0']); "
            "print(rc, 'torch' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, check=True)
    assert out.stdout.split() == ["2", "False"], out.stdout + out.stderr


def _quality(scale: float) -> dict:
    import torch

    from t3vf_rl.eval.foresight_quality import quality_sums, summarize_quality

    cur = torch.zeros(1, 3, 8, 8)
    tgt = cur.clone()
    tgt[..., :2, :2] = 1.0
    return summarize_quality(quality_sums(tgt * scale, cur, tgt, context_size=2))


def test_foresight_quality_from_a_diagnosis_writes_the_model_card(tmp_path, capsys):
    data = {"checkpoint": "tabletop-clean", "split": "validation-perturbed", "config": {"change_threshold": 0.07},
            "per_dimension": {"camera": {"foresight_quality": _quality(0.5)}},
            "overall": {"episodes": 8, "foresight_quality": _quality(0.5)}}
    (tmp_path / "diagnose.json").write_text(json.dumps(data))
    card = tmp_path / "MODEL_CARD.md"
    card.write_text("# card\n")
    rc = cli.main(["foresight-quality", "--from-diagnose", str(tmp_path / "diagnose.json"),
                   "--model-card", str(card)])
    assert rc == 0
    out = capsys.readouterr().out
    assert "| camera | 1 | " in out and f"updated {card}" in out
    text = card.read_text()
    assert text.startswith("# card\n") and "(8 base-policy episodes of `tabletop-clean`)" in text
    assert "(channel-mean change > 0.07)" in text and "`t3vf-rl foresight-quality --checkpoint" in text


def test_model_card_installs_a_run(tmp_path, monkeypatch, capsys):
    import t3vf_rl.train.model_card as model_card

    shipped = ROOT / "t3vf_rl" / "checkpoints" / "tabletop-clean"
    run, data = tmp_path / "run", tmp_path / "demos"
    (run / "model").mkdir(parents=True)
    data.mkdir()
    for f in ("model.safetensors", "config.json"):
        shutil.copy(shipped / f, run / "model" / f)
    train_cfg = {**json.loads((shipped / "train_config.json").read_text()), "dataset": str(data)}
    (run / "train_config.json").write_text(json.dumps(train_cfg))
    shutil.copy(shipped / "dataset_meta.json", data / "meta.json")
    (run / "summary.json").write_text(json.dumps({"held_out_episodes": 80, "steps": 5000, "target_steps": 5000,
                                                  "train_wall_s": 1800.0}))
    monkeypatch.setattr(model_card, "PACKAGED_DIR", tmp_path / "checkpoints")
    rc = cli.main(["model-card", "tabletop-clean", str(run), str(shipped / "benchmark.json")])
    assert rc == 0
    dest = tmp_path / "checkpoints" / "tabletop-clean"
    assert capsys.readouterr().out.strip() == str(dest)
    assert (dest / "model.safetensors").read_bytes() == (shipped / "model.safetensors").read_bytes()
    card = (dest / "MODEL_CARD.md").read_text()
    assert "Command: `t3vf-rl evaluate-checkpoint tabletop-clean`" in card and "5000 AdamW steps" in card


def test_contact_sheet_writes_a_png(tmp_path, capsys):
    pytest.importorskip("matplotlib")
    out = tmp_path / "sheet.png"
    assert cli.main(["contact-sheet", "--out", str(out), "--image-size", "8"]) == 0
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert capsys.readouterr().out.startswith(f"wrote {out} (176x64 px of tiles)")


def test_foresight_quality_default_threshold_is_the_library_default():
    from t3vf_rl.cli.foresight_quality import DEFAULT_THRESHOLD
    from t3vf_rl.eval import foresight_quality

    assert DEFAULT_THRESHOLD == foresight_quality.DEFAULT_THRESHOLD


def test_no_entry_point_outside_cli():
    """Every command line lives in t3vf_rl/cli/: no parser is built and no script guard sits elsewhere."""
    offenders = []
    for path in sorted((ROOT / "t3vf_rl").rglob("*.py")):
        rel = path.relative_to(ROOT).as_posix()
        if rel.startswith("t3vf_rl/cli/") or rel == "t3vf_rl/__main__.py":
            continue
        text = path.read_text()
        if "ArgumentParser(" in text or "__name__ == \"__main__\"" in text or "def main(" in text:
            offenders.append(rel)
    assert offenders == [], offenders
