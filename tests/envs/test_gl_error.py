"""A GL context that cannot start is one line naming the system packages (exit code 2), not a traceback."""

import os
import pathlib
import subprocess
import sys

import mujoco
import pytest

from t3vf_rl.cli._args import run_command
from t3vf_rl.envs import render
from t3vf_rl.envs._gl import SYSTEM_PACKAGES, GLContextError, gl_context_error

ROOT = pathlib.Path(__file__).resolve().parents[2]
PACKAGES = "apt-get install " + " ".join(SYSTEM_PACKAGES["egl"])


def test_no_egl_vendor_is_one_line_naming_the_packages(tmp_path):
    """No EGL vendor library (what a machine without libegl-mesa0 has): glvnd finds no driver."""
    env = {**os.environ, "PYTHONPATH": str(ROOT), "MUJOCO_GL": "egl",
           "__EGL_VENDOR_LIBRARY_FILENAMES": str(tmp_path / "no-vendor.json")}
    out = subprocess.run([sys.executable, "-m", "t3vf_rl", "collect", "--output", str(tmp_path / "demos"),
                          "--episodes-per-task", "1", "--num-envs", "1", "--tasks", "push_blue_to_zone"],
                         cwd=tmp_path, env=env, capture_output=True, text=True, timeout=300)
    assert out.returncode == 2, out.stderr[-2000:]
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in out.stderr, out.stderr[-2000:]
    assert lines[0].startswith("t3vf-rl collect: error: cannot start the offscreen EGL context") and PACKAGES in lines[0]
    assert not (tmp_path / "demos").exists()


def test_renderer_context_failure_names_the_packages(monkeypatch):
    class NoEGL:
        def GLContext(self, *size):  # noqa: N802 - mujoco's name
            raise ImportError("libEGL.so.1: cannot open shared object file: No such file or directory")

    monkeypatch.setattr(render.SharedContextRenderer, "_context", None)  # as in a fresh process
    monkeypatch.setattr(render, "_gl_context_module", NoEGL)
    monkeypatch.setenv("MUJOCO_GL", "egl")
    model = mujoco.MjModel.from_xml_string("<mujoco><worldbody/></mujoco>")
    with pytest.raises(GLContextError, match=r"\(ImportError: libEGL\.so\.1: cannot open.*" + PACKAGES):
        render.SharedContextRenderer(model, 32, 32)


def test_cli_reports_it_as_a_user_error(capsys):
    def body():
        raise gl_context_error(RuntimeError("Failed to make the EGL context current."), "egl")

    assert run_command("t3vf-rl eval", body) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("t3vf-rl eval: error: cannot start") and PACKAGES in err
