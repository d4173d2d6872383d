"""Rollouts that adapt as test time does: ``t3vf-rl collect --policy CKPT --adapt`` (ours).

:func:`~t3vf_rl.train.onpolicy.collect_onpolicy` rolls a checkpoint's *unadapted* policy, so the
later windows of a ``--meta-inner-updates U`` training hold pairs of a policy no update has touched.
At test time those windows hold the pairs of the policy that the first updates adapted: it made
different mistakes, with less mismatch left to read (``docs/adaptation.md`` section 13). With
``--adapt`` the collecting policy runs the loop of ``t3vf-rl eval --methods t3vf`` instead:

* the env carries the T3VF transforms (:func:`~t3vf_rl.ttt.recipe.make_t3vf_env`: one adaptation slot
  per env, the gate, the delayed pairing, the familiarity test when the checkpoint sets one);
* after every batched step :class:`AdaptingStep` adds the step's valid pairs to a
  :class:`~t3vf_rl.ttt.trainer.TTTTrainer`, updates every ready slot and resets the slots whose
  episode ended (as :func:`~t3vf_rl.ttt.loop.run_ttt` does, in the same order);
* the test-time settings are the checkpoint's ``ttt`` metadata (the rule it was trained for and the
  schedule ``t3vf-rl set-ttt`` wrote), else the paper's (:func:`~t3vf_rl.eval.ttt_settings.resolve_ttt_settings`).

The labels stay the shift-aware expert's and the beta mix is unchanged
(:class:`~t3vf_rl.train.onpolicy.DAggerPolicy`); each episode's record counts its updates
(``ttt_updates``).

Examples:
    >>> import sys; sys.path.insert(0, "tests")
    >>> from mocks import TinyBackbone
    >>> from t3vf_rl.ttt.config import TTTConfig
    >>> from t3vf_rl.ttt.trainer import TTTTrainer
    >>> step = AdaptingStep(TTTTrainer(TinyBackbone(num_slots=2), TTTConfig(batch_size=2)), num_envs=2)
    >>> step.episode_updates.tolist()
    [0, 0]
"""

from __future__ import annotations

from typing import Any

import torch
from tensordict import TensorDictBase
from torchrl.envs import EnvBase

from t3vf_rl import keys as K

__all__ = ["AdaptingStep", "adapting_rollout"]


class AdaptingStep:
    """Called with each stepped tensordict: observe its pairs, update the ready slots, reset finished episodes.

    Args:
        trainer: the :class:`~t3vf_rl.ttt.trainer.TTTTrainer` of the collecting policy (one slot per env).
        num_envs: N.

    ``episode_updates[i]`` counts the updates of env ``i``'s running episode; when an episode ends,
    ``finished_updates[i]`` holds its count (read it before env ``i``'s next episode ends).
    """

    def __init__(self, trainer: Any, num_envs: int):
        self.trainer = trainer
        self.num_envs = int(num_envs)
        self.episode_updates = torch.zeros(self.num_envs, dtype=torch.long)
        self.finished_updates = torch.zeros(self.num_envs, dtype=torch.long)

    def __call__(self, stepped: TensorDictBase) -> None:
        n = self.num_envs
        nxt = stepped.get("next")
        pairs = nxt.get(K.PAIR_KEY, None)
        if pairs is not None:
            self.trainer.observe(pairs)
        result = self.trainer.update()
        slots = stepped.get(K.SLOT_KEY).reshape(n)
        if result.slots.numel():
            self.episode_updates += torch.isin(slots, result.slots).long()
        done = nxt.get("done").reshape(n)
        if bool(done.any()):
            self.trainer.end_episodes(slots[done])
            self.finished_updates[done] = self.episode_updates[done]
            self.episode_updates[done] = 0


def adapting_rollout(model: Any, base_env: EnvBase, checkpoint: str, *, image_size: int,
                     ) -> tuple[EnvBase, AdaptingStep, dict[str, dict[str, Any]]]:
    """The T3VF env over ``base_env``, its :class:`AdaptingStep` and the test-time settings table used.

    ``model`` is the loaded ``checkpoint``; its slots become one per env of ``base_env``.
    """
    from t3vf_rl.eval.config import EvalConfig
    from t3vf_rl.eval.oracle import ttt_config_of
    from t3vf_rl.eval.ttt_settings import resolve_ttt_settings
    from t3vf_rl.ttt.config import GateConfig
    from t3vf_rl.ttt.recipe import make_t3vf_env
    from t3vf_rl.ttt.trainer import TTTTrainer

    config = EvalConfig(checkpoint=checkpoint)
    table = resolve_ttt_settings(config)
    n = max(1, base_env.batch_size.numel())
    familiarity = None
    if config.familiarity is not None:
        from t3vf_rl.eval.suites.tabletop import TabletopSuite
        from t3vf_rl.transforms import FamiliarityGate

        reference, calibration = TabletopSuite().familiarity_frames(image_size=image_size)
        familiarity = FamiliarityGate.calibrate(n, reference, calibration, quantile=config.familiarity)
    gate = GateConfig(mode=config.gate_mode, window=config.window, rho=config.rho, warmup=config.warmup)
    env = make_t3vf_env(base_env, model, num_envs=n, gap=config.gap, gate=gate, group=config.group,
                        familiarity=familiarity)
    trainer = TTTTrainer(model, ttt_config_of(config))
    return env, AdaptingStep(trainer, n), table
