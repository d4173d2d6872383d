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


def _fresh_python(code: str, drop: tuple[str, ...], **extra: str) -> str:
    """stdout of ``code`` in a fresh interpreter whose environment lacks ``drop`` and adds ``extra``."""
    env = {k: v for k, v in os.environ.items() if k not in drop} | extra
    env["PYTHONPATH"] = str(ROOT) + os.pathsep + env.get("PYTHONPATH", "")
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr[-2000:]
    return out.stdout


def test_a_fresh_process_without_mujoco_gl_renders_through_egl():
    code = ("import os, sys; import t3vf_rl, t3vf_rl.keys; before = os.environ.get('MUJOCO_GL'); "
            "from t3vf_rl.envs import EpisodeSpec, TabletopSim; sim = TabletopSim(image_size=16); "
            "obs = sim.reset(EpisodeSpec('lift_red')); "
            "print(before, os.environ.get('MUJOCO_GL'), obs['image'].shape, int(obs['image'].max()) > 0)")
    out = _fresh_python(code, drop=("MUJOCO_GL", "PYOPENGL_PLATFORM"))
    assert out.split() == ["None", "egl", "(16,", "16,", "3)", "True"], out


def _rasterizer_threads(value: str | None) -> tuple[str, int]:
    """``LP_NUM_THREADS`` after a render in a fresh process (``value``: what the user set) and its thread count."""
    code = ("import os; from t3vf_rl.envs import EpisodeSpec, TabletopSim; sim = TabletopSim(image_size=16); "
            "sim.reset(EpisodeSpec('lift_red')); "
            "print(os.environ.get('LP_NUM_THREADS'), len(os.listdir(f'/proc/{os.getpid()}/task')))")
    extra = {} if value is None else {"LP_NUM_THREADS": value}
    setting, threads = _fresh_python(code, drop=("LP_NUM_THREADS",), **extra).split()
    return setting, int(threads)


def test_the_software_rasterizer_renders_in_the_calling_thread_unless_the_user_says_otherwise():
    default, default_threads = _rasterizer_threads(None)
    assert default == "0"
    setting, threads = _rasterizer_threads("3")
    assert setting == "3"  # the user's value wins
    if os.environ.get("MUJOCO_GL", "egl") == "egl" and not pathlib.Path("/dev/nvidia0").exists():
        # without a GPU, EGL is Mesa's llvmpipe: it starts 3 rasterizer threads for LP_NUM_THREADS=3, none for 0
        assert default_threads < threads, (default_threads, threads)
