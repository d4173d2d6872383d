"""The README's composition example runs exactly as written; its commands match .ci/run."""

import pathlib
import re
import subprocess
import sys

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1]
README = (ROOT / "README.md").read_text()


def test_readme_example_runs():
    block = README.split("<!-- readme-example -->", 1)[1]
    code = re.search(r"```python\n(.*?)```", block, re.S).group(1)
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stderr[-3000:]
    records = re.findall(r"^(True|False) (\d+) (\d+) (\d\.\d\d)$", out.stdout, re.M)
    assert len(records) == 2, out.stdout
    assert all(int(steps) > 0 for _, steps, _, _ in records)


def test_ci_runs_the_readme_commands():
    ci = (ROOT / ".ci" / "run").read_text()
    commands = re.findall(r"```bash\n(.*?)\n```", README, re.S)
    setup, tests = commands[0], commands[1]
    install = setup.split(" && .venv/bin/t3vf-rl eval")[0]
    assert install in ci and tests in ci


def _readme_pipeline(monkeypatch, env_class, group: str | None = None) -> dict:
    """Run the README example up to its loop, in this process, with ``TabletopEnv`` replaced by ``env_class``
    (and the trainer adapting ``group``)."""
    import t3vf_rl.envs

    monkeypatch.setattr(t3vf_rl.envs, "TabletopEnv", env_class)
    block = README.split("<!-- readme-example -->", 1)[1]
    code = re.search(r"```python\n(.*?)```", block, re.S).group(1)
    if group is not None:
        assert code.count("TTTConfig(") == 1
        code = code.replace("TTTConfig(", f"TTTConfig(group={group!r}, ")
    namespace: dict = {}
    exec(code.split("for record in run_ttt")[0], namespace)  # noqa: S102 - the README's own code
    return namespace


def _counting_tabletop():
    """A TabletopEnv that counts its steps and emits a NaN state from step ``bad_from`` (never by default)."""
    from t3vf_rl import keys as K
    from t3vf_rl.envs import TabletopEnv

    class Counting(TabletopEnv):
        stepped = 0
        bad_from: int | None = None

        def _step(self, tensordict):
            out = super()._step(tensordict)
            self.stepped += 1
            if self.bad_from is not None and self.stepped >= self.bad_from:
                out.set(K.STATE_KEY, out.get(K.STATE_KEY) * float("nan"))
            return out

    return Counting


def test_readme_pipeline_refuses_a_non_finite_observation_naming_env_and_key(monkeypatch):
    from t3vf_rl.transforms import NonFiniteError

    ns = _readme_pipeline(monkeypatch, _counting_tabletop())
    ns["env"].base_env._envs[1].bad_from = 3  # the second env of the README's SerialEnv goes bad at step 3
    try:
        with pytest.raises(NonFiniteError, match=r"env 1 \(episode id -?\d+\): non-finite observation "
                                                 r"\('observation', 'state'\) \(NaN or inf\) from the env"):
            for _ in ns["run_ttt"](ns["collector"], ns["trainer"], num_envs=ns["N"], max_episodes=2):
                pass
    finally:
        ns["collector"].shutdown()


def test_readme_pipeline_refuses_a_nan_action_before_the_env_steps_it(monkeypatch):
    import torch

    from t3vf_rl.transforms import NonFiniteError

    ns = _readme_pipeline(monkeypatch, _counting_tabletop())
    env = ns["env"]
    try:
        td = ns["policy"](env.reset())
        td["action"][0, 2] = float("nan")
        with pytest.raises(NonFiniteError, match=r"env 0 \(episode id -?\d+\): the policy's action 'action' is "
                                                 r"non-finite .*stopped before the action reached the env"):
            env.step(td)
        assert [e.stepped for e in env.base_env._envs] == [0, 0]  # neither env stepped
        td["action"] = torch.zeros_like(td["action"])
        env.step(td)
        assert [e.stepped for e in env.base_env._envs] == [1, 1]
    finally:
        ns["collector"].shutdown()


def test_readme_pipeline_with_a_prefix_group_is_refused_when_the_trainer_is_built(monkeypatch):
    # the README composes the pairing from pair_input_keys without prepare_group: encoder_norm's pairs would
    # hold only the prefix cache, so the trainer refuses it when built (it used to be a KeyError at the 1st update)
    with pytest.raises(ValueError, match=r"group='encoder_norm' adapts the prefix.*prepare_group\('encoder_norm'\)"):
        _readme_pipeline(monkeypatch, _counting_tabletop(), group="encoder_norm")
    with pytest.raises(ValueError, match=r"group='action_queries' cannot be adapted with ReferenceVF.image_loss"):
        _readme_pipeline(monkeypatch, _counting_tabletop(), group="action_queries")
