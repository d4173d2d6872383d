"""Test-suite setup: mocks importable, one thread (2-core machines stall otherwise), EGL rendering."""

import os
import sys

os.environ.setdefault("MUJOCO_GL", "egl")
sys.path.insert(0, os.path.dirname(__file__))

import torch  # noqa: E402

torch.set_num_threads(1)
