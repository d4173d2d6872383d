"""``--dimensions latency`` etc.: eval and diagnose run the dynamics sets (issue 17)."""

import json

from t3vf_rl.cli import eval as cli_eval
from t3vf_rl.cli.eval import config_from_args
from t3vf_rl.eval.diagnose import DiagnoseConfig
from t3vf_rl.eval.runner import TabletopSuite, resolve_split, select_episodes

TINY = ["--suite", "tabletop", "--checkpoint", "eval.test_dynamics_cli:tiny_tabletop_backbone"]


def tiny_tabletop_backbone():
    """The tests' tiny backbone with the tabletop's 4-D state and action."""
    from mocks import TinyBackbone

    return TinyBackbone(num_slots=1, num_samples=5, action_dim=4, state_dim=4)


def test_dynamics_dimensions_pick_the_dynamics_counterpart_of_the_split():
    suite = TabletopSuite()
    for argv, split in ((["--dimensions", "latency"], "eval-dynamics"),
                        (["--dimensions", "bias,rotation", "--split", "validation-perturbed"],
                         "validation-dynamics"),
                        (["--dimensions", "bias", "--split", "validation-bias"], "validation-bias"),
                        (["--dimensions", "camera"], "eval"), ([], "eval")):
        config = resolve_split(config_from_args(argv), suite)
        assert config.split == split, argv
        eps = select_episodes(suite.episodes(config.split), dimensions=config.dimensions, per_dimension=8)
        assert eps and {e.dimension for e in eps} <= set(config.dimensions or {e.dimension for e in eps})
    diag = resolve_split(DiagnoseConfig(dimensions=("rotation",)).validate(), suite)
    assert diag.split == "validation-dynamics"  # never an eval set: the diagnosis picks hyperparameters


def test_eval_runs_a_dynamics_dimension(tmp_path, capsys, monkeypatch):
    from t3vf_rl.eval import video

    written = []
    monkeypatch.setattr(video, "write_video", lambda path, frames, **kw: written.append((frames, kw)))
    out = tmp_path / "run"
    rc = cli_eval.main([*TINY, "--dimensions", "latency", "--episodes", "1", "--num-envs", "1",
                        "--methods", "base", "--videos", "1", "--no-plots", "--output-dir", str(out)])
    printed = capsys.readouterr()
    assert rc == 0, printed.err
    assert "split 'eval-dynamics'" in printed.out and "| Latency |" in printed.out
    assert json.loads((out / "config.json").read_text())["config"]["split"] == "eval-dynamics"
    (record,) = [json.loads(x) for x in (out / "episodes.jsonl").read_text().splitlines()]
    assert record["dimension"] == "latency"
    # the video gets what its command-vs-motion panel needs: states, actions, the tabletop's scale
    ((frames, kw),) = written
    assert kw["motion_scale"] == 0.025 and frames["state"].shape[0] == frames["action"].shape[0] > 1


def test_visual_and_dynamics_dimensions_together_are_refused(tmp_path, capsys):
    rc = cli_eval.main([*TINY, "--dimensions", "camera", "bias", "--output-dir", str(tmp_path / "r")])
    assert rc == 2
    err = capsys.readouterr().err
    assert "--dimensions: visual dimensions ['camera'] and dynamics dimensions ['bias']" in err


def test_tabletop_action_scale_is_the_envs():
    from t3vf_rl.envs.experts import MAX_DELTA

    assert TabletopSuite.action_scale == MAX_DELTA
