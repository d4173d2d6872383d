"""Layering: the import-linter contracts of pyproject.toml hold, and every module imports without the extras.

The contracts (``[tool.importlinter]``) are the layer picture of
docs/architecture.md: imports point down only (lazy ones included), envs know
no model and no evaluator, no circle among siblings. CI runs ``lint-imports``
too; this test runs the same check wherever import-linter (the ``dev`` extra)
is installed.
"""

from __future__ import annotations

import json
import os
import pathlib
import subprocess
import sys

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1]
PACKAGE = ROOT / "t3vf_rl"
# Top-level modules of the optional extras in pyproject.toml (``PIL`` comes with imageio).
EXTRAS = ("transformers", "matplotlib", "imageio", "imageio_ffmpeg", "PIL", "tensorboard", "ray",
          "libero", "robosuite")


def test_import_contracts_hold():
    pytest.importorskip("importlinter")
    code = ("import sys; from importlinter.cli import lint_imports; "
            f"sys.exit(lint_imports(config_filename={str(ROOT / 'pyproject.toml')!r}, no_cache=True))")
    env = {**os.environ, "PYTHONPATH": str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", "")}
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, env=env, capture_output=True, text=True,
                         timeout=600)
    assert out.returncode == 0, out.stdout[-6000:] + out.stderr[-2000:]
    assert "BROKEN" not in out.stdout and "Contracts: 3 kept, 0 broken" in out.stdout, out.stdout[-3000:]


def _modules() -> list[str]:
    names = []
    for path in sorted(PACKAGE.rglob("*.py")):
        parts = path.relative_to(ROOT).with_suffix("").parts
        if parts[-1] == "__main__":  # importing it runs the command line (`python -m t3vf_rl`)
            continue
        names.append(".".join(parts[:-1] if parts[-1] == "__init__" else parts))
    return names


# Runs in a subprocess: hides the extras from every finder (as if never installed: ``import`` raises
# ModuleNotFoundError and ``importlib.util.find_spec`` returns None, which is what optional-dependency
# probes such as torchrl's read), loads the heavy required dependencies once, then imports each t3vf_rl
# module in its own forked child, so every module starts from no t3vf_rl module imported (as a fresh
# ``python -c "import <m>"``) without paying torch's import ~100 times.
_IMPORT_EACH = r"""
import importlib.machinery, json, os, sys, traceback
BLOCKED = set(sys.argv[1].split(","))
_find = importlib.machinery.PathFinder.find_spec.__func__
def find_spec(cls, fullname, path=None, target=None):
    if fullname.partition(".")[0] in BLOCKED:
        return None
    return _find(cls, fullname, path, target)
importlib.machinery.PathFinder.find_spec = classmethod(find_spec)
for finder in list(sys.meta_path):  # editable installs and the like: their own finders
    if finder is not importlib.machinery.PathFinder and hasattr(finder, "find_spec"):
        orig = finder.find_spec
        finder.find_spec = (lambda orig: lambda name, *a, **k:
                            None if name.partition(".")[0] in BLOCKED else orig(name, *a, **k))(orig)
for name in BLOCKED:
    sys.modules.pop(name, None)
os.environ.setdefault("MUJOCO_GL", "egl")  # what t3vf_rl sets before mujoco is imported
import numpy, torch, tensordict, torchrl, mujoco, gymnasium  # required dependencies: loaded once
failures = {}
for module in sys.argv[2].split(","):
    r, w = os.pipe()
    pid = os.fork()
    if pid == 0:
        os.close(r)
        try:
            __import__(module)
            leaked = sorted(m for m in BLOCKED if m in sys.modules)
            message = f"imported {leaked}" if leaked else ""
        except BaseException:
            message = traceback.format_exc(limit=-3)
        os.write(w, message.encode())
        os._exit(0)
    os.close(w)
    with os.fdopen(r) as pipe:
        message = pipe.read()
    _, status = os.waitpid(pid, 0)
    if message or status:
        failures[module] = message or f"exit status {status}"
print(json.dumps(failures))
"""


@pytest.mark.skipif(not hasattr(os, "fork"), reason="the per-module fresh imports fork")
def test_every_module_imports_without_the_optional_extras():
    """`import <m>` works for every module with no extra installed: extras are imported where they are used."""
    modules = _modules()
    assert "t3vf_rl.validation" in modules and "t3vf_rl.eval.plots" in modules  # the walk finds them
    env = {**os.environ, "PYTHONPATH": str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", "")}
    out = subprocess.run([sys.executable, "-c", _IMPORT_EACH, ",".join(EXTRAS), ",".join(modules)], cwd=ROOT,
                         env=env, capture_output=True, text=True, timeout=900)
    assert out.returncode == 0, out.stderr[-3000:]
    failures = json.loads(out.stdout.strip().splitlines()[-1])
    assert failures == {}, "\n\n".join(f"{m}:\n{e}" for m, e in failures.items())


def test_the_blocker_hides_an_extra():
    """The check above can fail: with the blocker, importing an extra is a ModuleNotFoundError."""
    pytest.importorskip("matplotlib")
    out = subprocess.run([sys.executable, "-c", _IMPORT_EACH, "matplotlib", "matplotlib,json"], cwd=ROOT,
                         capture_output=True, text=True, timeout=300)
    failures = json.loads(out.stdout.strip().splitlines()[-1])
    assert list(failures) == ["matplotlib"] and "ModuleNotFoundError" in failures["matplotlib"], failures


def test_old_tokenizer_path_is_the_same_class():
    from t3vf_rl.modules.tokenizer import ByteTokenizer as Old
    from t3vf_rl.tokenizer import ByteTokenizer

    assert Old is ByteTokenizer
