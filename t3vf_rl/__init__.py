"""t3vf_rl: test-time training for Visual-Foresight VLA models (T3VF) on TorchRL."""

import os

# mujoco fixes its GL backend at import (torchrl imports it); headless machines need EGL.
os.environ.setdefault("MUJOCO_GL", "egl")

from t3vf_rl import keys  # noqa: E402

__version__ = "0.1.0"
__all__ = ["keys", "__version__"]
