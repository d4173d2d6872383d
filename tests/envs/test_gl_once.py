"""MUJOCO_GL is set in one place, where the GL context is made, and that is enough to render headless."""

from __future__ import annotations

import os
import pathlib
import re
import subprocess
import sys

ROOT = pathlib.Path(__file__).resolve().parents[2]
SETS = re.compile(r"""environ(\.setdefault\(|\[)\s*["']MUJOCO_GL["']""")


def test_mujoco_gl_is_set_in_one_module():
    setters = [p.relative_to(ROOT).as_posix() for p in sorted((ROOT / "t3vf_rl").rglob("*.py"))
               if SETS.search(p.read_text())]
    assert len(setters) == 1, setters


def test_a_fresh_process_without_mujoco_gl_renders_through_egl():
    code = ("import os, sys; import t3vf_rl, t3vf_rl.keys; before = os.environ.get('MUJOCO_GL'); "
            "from t3vf_rl.envs import EpisodeSpec, TabletopSim; sim = TabletopSim(image_size=16); "
            "obs = sim.reset(EpisodeSpec('lift_red')); "
            "print(before, os.environ.get('MUJOCO_GL'), obs['image'].shape, int(obs['image'].max()) > 0)")
    env = {k: v for k, v in os.environ.items() if k not in ("MUJOCO_GL", "PYOPENGL_PLATFORM")}
    env["PYTHONPATH"] = str(ROOT) + os.pathsep + env.get("PYTHONPATH", "")
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr[-2000:]
    assert out.stdout.split() == ["None", "egl", "(16,", "16,", "3)", "True"], out.stdout + out.stderr[-2000:]
