"""Rollouts that adapt as test time does: ``t3vf-rl collect --policy CKPT --adapt`` (ours).

:func:`~t3vf_rl.train.onpolicy.collect_onpolicy` rolls a checkpoint's *unadapted* policy, so the
later windows of a ``--meta-inner-updates U`` training hold pairs of a policy no update has touched.
At test time those windows hold the pairs of the policy that the first updates adapted: it made
different mistakes, with less mismatch left to read (``docs/adaptation.md`` section 13). With
``--adapt`` the collecting policy runs the loop of ``t3vf-rl eval --methods t3vf`` instead:

* the env carries the T3VF transforms (:func:`~t3vf_rl.ttt.recipe.make_t3vf_env`: one adaptation slot
  per env, the gate, the delayed pairing, the familiarity test when the checkpoint sets one);
* after every batched step :class:`AdaptingStep` runs :func:`~t3vf_rl.ttt.loop.ttt_step`, the step of
  :func:`~t3vf_rl.ttt.loop.run_ttt`: the step's valid pairs into a :class:`~t3vf_rl.ttt.trainer.TTTTrainer`,
  an update of every ready slot, the reset policy for the slots whose episode ended;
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
    >>> step.finished  # env -> the record of its last finished episode
    {}
"""

from __future__ import annotations

from typing import Any

from tensordict import TensorDictBase
from torchrl.envs import EnvBase

from t3vf_rl.ttt.loop import EpisodeRecord, EpisodeTracker, ttt_step
from t3vf_rl.ttt.trainer import TTTTrainer

__all__ = ["AdaptingStep", "adapting_rollout"]


class AdaptingStep:
    """Called with each stepped tensordict: :func:`~t3vf_rl.ttt.loop.ttt_step` (pairs, updates, resets).

    Args:
        trainer: the :class:`~t3vf_rl.ttt.trainer.TTTTrainer` of the collecting policy (one slot per env).
        num_envs: N.

    ``finished[i]`` is the :class:`~t3vf_rl.ttt.loop.EpisodeRecord` of env ``i``'s last finished
    episode (its updates, accept rate, ...); read it before env ``i``'s next episode ends.
    """

    def __init__(self, trainer: TTTTrainer, num_envs: int):
        self.trainer = trainer
        self.tracker = EpisodeTracker(int(num_envs))
        self.finished: dict[int, EpisodeRecord] = {}

    def __call__(self, stepped: TensorDictBase) -> None:
        for record in ttt_step(self.trainer, stepped, self.tracker):
            self.finished[record.env] = record


def adapting_rollout(model: Any, base_env: EnvBase, checkpoint: str, *, image_size: int,
                     ) -> tuple[EnvBase, AdaptingStep, dict[str, dict[str, Any]]]:
    """The T3VF env over ``base_env``, its :class:`AdaptingStep` and the test-time settings table used.

    ``model`` is the loaded ``checkpoint``; its slots become one per env of ``base_env``.

    Examples:
        >>> import tempfile
        >>> from t3vf_rl.envs import EpisodeSpec
        >>> from t3vf_rl.modules import ReferenceVF, ReferenceVFConfig
        >>> from t3vf_rl.modules.checkpoint import load_checkpoint, save_checkpoint
        >>> from t3vf_rl.train.evaluate import tabletop_envs
        >>> path = save_checkpoint(ReferenceVF(ReferenceVFConfig.tiny(image_size=32)), tempfile.mkdtemp() + "/c")
        >>> base = tabletop_envs([[EpisodeSpec("lift_red", "clean", 0, 7)]] * 2, image_size=32)
        >>> env, step, table = adapting_rollout(load_checkpoint(path), base, str(path), image_size=32)
        >>> table["optimizer"], env.reset()["t3vf", "slot"].tolist()  # no ttt metadata: the paper's rule
        ({'value': 'adam', 'source': 'default'}, [0, 1])
        >>> env.close()
    """
    from t3vf_rl.eval.config import EvalConfig
    from t3vf_rl.eval.method_run import familiarity_gate, method_for
    from t3vf_rl.eval.oracle import ttt_config_of
    from t3vf_rl.eval.suites.tabletop import TabletopSuite
    from t3vf_rl.eval.ttt_settings import resolve_ttt_settings
    from t3vf_rl.ttt.recipe import make_t3vf_env

    config = EvalConfig(checkpoint=checkpoint)
    table = resolve_ttt_settings(config)  # the checkpoint's test-time settings, else the paper's
    gate = method_for("t3vf", config).gate
    n = max(1, base_env.batch_size.numel())
    env = make_t3vf_env(base_env, model, num_envs=n, gap=config.gap, gate=gate, group=config.group,
                        familiarity=familiarity_gate(TabletopSuite(), config, n, image_size))
    trainer = TTTTrainer(model, ttt_config_of(config))
    return env, AdaptingStep(trainer, n), table
