"""t3vf_rl: test-time training for Visual-Foresight VLA models (T3VF) on TorchRL."""

import os

# mujoco fixes its GL backend at import (torchrl imports it); headless machines need EGL.
os.environ.setdefault("MUJOCO_GL", "egl")

from t3vf_rl._version import __version__  # noqa: E402  (one source with pyproject.toml)

__all__ = ["keys", "__version__"]


def __getattr__(name: str):
    # ``keys`` imports torchrl (seconds): loaded on first use so that the CLIs parse
    # and reject bad arguments before torch is imported.
    if name == "keys":
        import importlib

        return importlib.import_module("t3vf_rl.keys")
    raise AttributeError(f"module 't3vf_rl' has no attribute {name!r}")
