"""Suites and checkpoints for the fit checks (``tests/eval/test_fit.py``)."""

from __future__ import annotations

import torch

from eval.fakes import FakeSuite
from t3vf_rl.envs.shapes import SuiteShapes


class NineStateSuite(FakeSuite):
    """Declares a 9-D state; building an env fails (a refusal must come before any env)."""

    name = "nine"
    shapes = SuiteShapes(state_dim=9, fits="--checkpoint nine-model")

    def make_env(self, episodes, *, image_size):
        raise AssertionError("an env was built for a checkpoint that does not fit")


def nan_action_backbone():
    """The shipped tabletop checkpoint with a NaN action head: its first action is non-finite."""
    from t3vf_rl.eval.runner import load_backbone

    model = load_backbone("tabletop-perturbed")
    with torch.no_grad():
        for name, p in model.named_parameters():
            if name.startswith("action_head."):
                p.fill_(float("nan"))
    return model
