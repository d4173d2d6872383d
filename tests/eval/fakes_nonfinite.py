"""Fake suites whose envs emit a non-finite (or absurd) state mid-episode (the FiniteCheck tests)."""

from __future__ import annotations

from collections.abc import Sequence

from eval.fakes import IMG, FakeListEnv, FakeSuite
from t3vf_rl import keys as K
from t3vf_rl.eval.runner import EvalEpisode


class _BadStateEnv(FakeListEnv):
    value = float("nan")

    def _obs(self):
        out = super()._obs()
        if self.current == 1 and getattr(self, "t", 0) >= 2:  # the env's second episode, from step 2
            out.set(K.STATE_KEY, out.get(K.STATE_KEY) * 0 + self.value)
        return out


class NaNStateSuite(FakeSuite):
    """Episode 1 of every env gets a NaN state from step 2."""

    env_class = _BadStateEnv

    def make_env(self, episodes: Sequence[EvalEpisode], *, image_size: int):
        return self.env_class(episodes, image_size=IMG)


class _InfStateEnv(_BadStateEnv):
    value = float("inf")


class InfStateSuite(NaNStateSuite):
    env_class = _InfStateEnv


def nan_loss_backbone():
    """The test checkpoint with a NaN image loss: every query update is skipped."""
    import torch

    from eval.fakes import tiny_backbone

    model = tiny_backbone()
    original = model.image_loss

    def image_loss(inputs, target, group=None):
        return original(inputs, target, group) * torch.nan

    model.image_loss = image_loss
    return model
