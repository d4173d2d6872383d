"""t3vf_rl: test-time training for Visual-Foresight VLA models (T3VF) on TorchRL."""

# MUJOCO_GL (EGL by default) is set once, where the GL context is made: t3vf_rl.envs.render.
from t3vf_rl._version import __version__  # one source with pyproject.toml

__all__ = ["keys", "__version__"]


def __getattr__(name: str):
    # ``keys`` imports torchrl (seconds): loaded on first use so that the CLIs parse
    # and reject bad arguments before torch is imported.
    if name == "keys":
        import importlib

        return importlib.import_module("t3vf_rl.keys")
    raise AttributeError(f"module 't3vf_rl' has no attribute {name!r}")
