"""`--group` naming a group the image loss cannot move is refused (rc 2, one line) before any env is built."""

import pytest

from t3vf_rl.cli import diagnose as cli_diagnose
from t3vf_rl.cli import eval as cli_eval

SUITE = ["--suite", "eval.fakes:FakeSuite"]


def tiny_reference():
    """The ``--checkpoint`` factory: an untrained tiny reference model (its groups are the shipped ones')."""
    import torch

    from t3vf_rl.modules.reference import ReferenceVF, ReferenceVFConfig

    torch.manual_seed(0)
    return ReferenceVF(ReferenceVFConfig.tiny())


def _line(capsys) -> str:
    err = capsys.readouterr().err
    assert "Traceback" not in err
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    return lines[0]


@pytest.mark.parametrize("checkpoint", ["eval.test_group_refusal:tiny_reference", "tabletop-perturbed"])
def test_eval_refuses_a_group_the_image_loss_cannot_move(checkpoint, tmp_path, capsys):
    out = tmp_path / "run"
    rc = cli_eval.main([*SUITE, "--checkpoint", checkpoint, "--group", "action_queries", "--methods", "base", "ttt",
                        "--dimensions", "robot", "--episodes", "8", "--no-plots", "--output-dir", str(out)])
    assert rc == 2
    line = _line(capsys)
    assert line.startswith("t3vf-rl eval: error: --group: group='action_queries' cannot be adapted with "
                           "ReferenceVF.image_loss"), line
    assert "image_queries" in line  # what it can adapt instead
    assert not (out / "episodes.jsonl").exists()


def test_diagnose_refuses_it_too(tmp_path, capsys):
    rc = cli_diagnose.main([*SUITE, "--checkpoint", "eval.test_group_refusal:tiny_reference", "--split",
                            "validation", "--group", "action_queries", "--no-plots", "--output-dir", str(tmp_path)])
    assert rc == 2
    assert "--group: group='action_queries' cannot be adapted with ReferenceVF.image_loss" in _line(capsys)
