"""A checkpoint that does not fit the suite is refused before any env is built (issue 16, item 8).

The suites declare their shapes without building an env (``suite.shapes``);
the session, the diagnosis and the reproduction check the backbone against them
and refuse in one line naming both shapes and what to pass instead. A run whose
method fails while it is being built closes the envs it made at once (left to
the garbage collector, robosuite's renderers were freed at interpreter exit
and printed ``EGL_NOT_INITIALIZED`` tracebacks).
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest
import torch

from eval.fakes import IMG, FakeListEnv, FakeSuite, tiny_backbone
from eval.fakes_fit import NineStateSuite
from t3vf_rl.cli._args import ConfigError
from t3vf_rl.envs.shapes import SuiteShapes
from t3vf_rl.eval.fit import check_backbone_fits, mismatches
from t3vf_rl.eval.runner import TabletopSuite, load_backbone

ROOT = Path(__file__).resolve().parents[2]


def test_libero_declares_its_shapes_without_libero():
    """The declaration is a class attribute: no LIBERO, robosuite or env is imported or built for it."""
    code = ("import sys; from t3vf_rl.eval.suites.libero import LiberoSuite; s = LiberoSuite('libero_spatial').shapes; "
            "print(s.state_dim, s.action_dim, s.image_sizes, s.chunk_size, "
            "sorted(m for m in sys.modules if m.split('.')[0] in ('libero', 'robosuite')))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, cwd=ROOT)
    assert out.stdout.split("\n")[0] == "8 7 (16, None) None []"


def test_tabletop_checkpoint_on_libero_is_refused_naming_both_shapes_and_the_fix():
    from t3vf_rl.eval.suites.libero import LiberoSuite
    from t3vf_rl.modules.libero import reference_backbone

    suite = LiberoSuite("libero_spatial")
    with pytest.raises(ConfigError) as info:
        check_backbone_fits(suite, load_backbone("tabletop-perturbed"), checkpoint="tabletop-perturbed")
    line = str(info.value)
    assert "\n" not in line
    assert line.startswith("--checkpoint: 'tabletop-perturbed' does not fit suite 'libero_spatial': ")
    assert "state 4-D, the suite's is 8-D" in line and "action 4-D, the suite's is 7-D" in line
    assert "--checkpoint t3vf_rl.modules.libero:reference_backbone" in line
    check_backbone_fits(suite, reference_backbone(), checkpoint="libero")  # the backbone it names fits


def test_tabletop_declares_the_envs_shapes():
    from t3vf_rl.envs import TabletopEnv

    shapes = TabletopSuite().shapes
    env = TabletopEnv("lift_red", image_size=16)
    try:
        obs = env.observation_spec["observation"]
        assert shapes.state_dim == obs["state"].shape[-1] and shapes.action_dim == env.action_spec.shape[-1]
    finally:
        env.close()
    assert shapes.renders(8) and shapes.renders(1024) and not shapes.renders(2048)
    check_backbone_fits(TabletopSuite(), load_backbone("tabletop-perturbed"), checkpoint="tabletop-perturbed")


@pytest.mark.parametrize("shapes, backbone, phrase", [
    (SuiteShapes(state_dim=9), "reference", "state 4-D, the suite's is 9-D"),
    (SuiteShapes(action_dim=2), "reference", "action 4-D, the suite's is 2-D"),
    (SuiteShapes(image_sizes=(128, 256)), "reference", "image 64x64, the suite renders sides 128..256"),
    (SuiteShapes(image_sizes=(96, None)), "tiny", "image 64x64, the suite renders sides >= 96"),  # any-size: 64
    (SuiteShapes(chunk_size=8), "reference", "action chunk 4, the suite executes chunks of 8"),
])
def test_each_mismatch_is_named(shapes, backbone, phrase):
    model = load_backbone("tabletop-perturbed") if backbone == "reference" else tiny_backbone()
    assert mismatches(shapes, model) == [phrase]


def test_a_suite_without_shapes_and_undeclared_members_are_not_checked():
    check_backbone_fits(FakeSuite(), load_backbone("tabletop-perturbed"), checkpoint="x")  # no suite.shapes
    assert tiny_backbone().state_dim is None  # the contract's default: not declared
    assert mismatches(SuiteShapes(state_dim=9), tiny_backbone()) == []


# ------------------------------------------------------------------------------ through the commands
@pytest.fixture
def other_state_checkpoint(tmp_path):
    """A saved reference checkpoint whose config has a 9-D state (the tabletop's is 4-D)."""
    from t3vf_rl.modules.checkpoint import save_checkpoint
    from t3vf_rl.modules.reference import ReferenceVF, ReferenceVFConfig

    torch.manual_seed(0)
    return str(save_checkpoint(ReferenceVF(ReferenceVFConfig.tiny(image_size=16, state_dim=9)), tmp_path / "ckpt"))


def _one_line(capsys, rc):
    err = capsys.readouterr().err
    lines = [x for x in err.splitlines() if x.strip()]
    assert rc == 2 and len(lines) == 1 and "Traceback" not in err, err
    return lines[0]


def test_eval_refuses_before_any_env_or_file(tmp_path, capsys, monkeypatch, other_state_checkpoint):
    from t3vf_rl.cli import eval as cli_eval

    monkeypatch.setattr(TabletopSuite, "make_env", NineStateSuite.make_env)  # must not be called
    out = tmp_path / "run"
    line = _one_line(capsys, cli_eval.main(["--checkpoint", other_state_checkpoint, "--episodes", "1",
                                            "--output-dir", str(out)]))
    assert f"--checkpoint: {other_state_checkpoint!r} does not fit suite 'tabletop': state 9-D, the suite's is 4-D" in line
    assert "--checkpoint tabletop-perturbed" in line
    assert not out.exists()


def test_diagnose_and_reproduce_refuse_too(tmp_path, capsys):
    from t3vf_rl.cli import diagnose as cli_diagnose
    from t3vf_rl.cli import reproduce as cli_reproduce

    suite = "eval.fakes_fit:NineStateSuite"
    line = _one_line(capsys, cli_diagnose.main(["--suite", suite, "--checkpoint", "tabletop-perturbed",
                                                "--split", "validation", "--episodes", "1",
                                                "--output-dir", str(tmp_path / "diag")]))
    assert "does not fit suite 'nine': state 4-D, the suite's is 9-D; pass a backbone sized for it: " \
           "--checkpoint nine-model" in line
    out = tmp_path / "repro"
    line = _one_line(capsys, cli_reproduce.main(["--suite", suite, "--episodes", "1", "--output-dir", str(out)]))
    assert "does not fit suite 'nine'" in line
    assert not out.exists() and not (tmp_path / "diag").exists()


# ------------------------------------------------------------------------------ no env left to the GC
class _CountingEnv(FakeListEnv):
    built: list[_CountingEnv] = []

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self.closes = 0
        _CountingEnv.built.append(self)

    def close(self, *args, **kwargs):
        self.closes += 1
        return super().close(*args, **kwargs)


class _CountingSuite(FakeSuite):
    def make_env(self, episodes, *, image_size):
        return _CountingEnv(episodes, image_size=IMG)


def test_a_method_that_fails_while_being_built_closes_its_envs_at_once(tmp_path):
    """The collector's first call fails: the envs are closed before the error leaves, not at GC or exit."""
    from t3vf_rl.eval.config import EvalConfig
    from t3vf_rl.eval.runner import RecordStore, evaluate

    class Broken(type(tiny_backbone())):
        def forward(self, tensordict):
            raise ValueError("broken forward")

    _CountingEnv.built.clear()
    cfg = EvalConfig(num_envs=2, batch_size=2, videos=0, methods=("base",)).validate()
    with pytest.raises(ValueError, match="broken forward") as info:
        evaluate(cfg, _CountingSuite().episodes("eval")[:2], suite=_CountingSuite(),
                 backbone=Broken(num_slots=1, num_samples=5, seed=0), store=RecordStore(tmp_path / "r.jsonl"))
    assert info.value is not None  # the traceback (and the half-built collector) is still alive here
    assert len(_CountingEnv.built) >= 2 and all(e.closes >= 1 for e in _CountingEnv.built)


def test_no_teardown_traceback_after_a_mid_run_error(tmp_path):
    """Tabletop envs (MuJoCo + EGL) open when a NaN action stops the run: one line, nothing at exit."""
    code = f"""
import sys
sys.path.insert(0, {str(ROOT / 'tests')!r})
from t3vf_rl.cli.eval import main
raise SystemExit(main(["--checkpoint", "eval.fakes_fit:nan_action_backbone", "--episodes", "1",
                       "--dimensions", "camera", "--methods", "base", "--num-envs", "2", "--videos", "0",
                       "--no-plots", "--output-dir", {str(tmp_path / 'run')!r}]))
"""
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, timeout=600)
    lines = [x for x in proc.stderr.splitlines() if x.strip()]
    assert proc.returncode == 2, proc.stderr[-3000:]
    # the backbone refuses its own non-finite samples before the env-side FiniteCheck sees the action
    assert len(lines) == 1 and "non-finite" in lines[0] and "nothing was written" in lines[0], proc.stderr[-3000:]
    assert "Exception ignored" not in proc.stderr and "Traceback" not in proc.stderr
