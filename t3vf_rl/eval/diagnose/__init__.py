"""Adaptation diagnostics (``t3vf-rl diagnose``): does test-time training help, and where does it break?

For a checkpoint (any backbone meeting :mod:`t3vf_rl.modules.contract`), a
suite and a *validation* split, per dimension, level and overall, with counts
and 95% intervals:

* **held-out foresight gain** after the k-th update of an episode,
  ``1 - L_adapted / L_checkpoint`` on the pairs whose input step is at or after
  the step the update is first used (none of them reached the trainer),
  replayed on the base trajectory and in the method's own closed loop;
* **action shift** per update (mean ||Δā|| of the executed action on the next
  steps) beside the shift another noise seed causes on the same steps;
* **outcome flips** gained / lost vs base (paired: same episodes, same
  per-episode action noise; exact McNemar p);
* **within-level AUC** of the early foresight error (checkpoint L_img on an
  episode's first pairs) for failure;
* the **oracle ceiling**: the same group and schedule adapted with the expert's
  action labels (``backbone.action_loss``, :meth:`Suite.expert_actions`) in
  place of L_img, and L_img's net flips as a fraction of the oracle's;
* **foresight quality** on changing pixels vs copying o_t and the blurred o_t
  (:mod:`t3vf_rl.eval.foresight_quality`).

Everything reuses the evaluation runner (:class:`~t3vf_rl.eval.runner.MethodRun`:
suites, episode selection, seeding, collector loop) through policy wrappers.
See ``docs/diagnose.md``.
"""

from t3vf_rl._lazy import lazy_getattr

#: Public name -> defining submodule (imported on first use: the config stays torch-free for the CLI).
_EXPORTS = {
    "DIAGNOSE_METHODS": "_config", "EXCLUDED_OPTIONS": "_config", "DiagnoseConfig": "_config",
    "ExpertOracle": "_record", "Trajectory": "_record", "TrajectoryRecorder": "_record", "Version": "_record",
    "expert_action_loss": "_record", "run_method": "_record",
    "SlotBank": "_replay", "action_shifts": "_replay", "heldout_gains": "_replay", "replay_versions": "_replay",
    "aggregate_cell": "_report", "auc_within": "_report", "mean_ci": "_report",
    "DiagnoseResult": "_run", "base_foresight_quality": "_run", "diagnose_episodes": "_run", "diagnose_on": "_run", "diagnose_ray": "_run",
    "iter_diagnose": "_run", "merge_quality_sums": "_run", "summarize_quality_sums": "_run", "run_diagnose": "_run",
}

__all__ = sorted(_EXPORTS)


__getattr__ = lazy_getattr(__name__, _EXPORTS, globals())
