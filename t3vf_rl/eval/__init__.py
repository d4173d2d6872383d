"""Evaluation: episodes -> batched envs -> collector -> per-episode records -> tables, plots, videos.

* :mod:`~t3vf_rl.eval.config` — :class:`EvalConfig` (its field docs are ``t3vf-rl eval --help``);
* :mod:`~t3vf_rl.eval.runner` — :func:`evaluate` and :func:`iter_records` (re-exports the pieces below);
* :mod:`~t3vf_rl.eval.suites` — :class:`EvalEpisode`, the :class:`Suite` protocol, the tabletop and LIBERO suites;
* :mod:`~t3vf_rl.eval.selection` — split resolution, episode selection, env assignment, noise seeds;
* :mod:`~t3vf_rl.eval.records` — :class:`RecordStore` (resumable JSONL) and the record fields;
* :mod:`~t3vf_rl.eval.method_run` — :class:`MethodRun`, :func:`method_for`, :func:`calibrate_threshold`;
* :mod:`~t3vf_rl.eval.backbone` — :func:`load_backbone` (``--checkpoint``);
* :mod:`~t3vf_rl.eval.seeding` — per-episode action noise (the fair-comparison rule);
* :mod:`~t3vf_rl.eval.session` — one run directory end to end (:func:`run_evaluation`);
* :mod:`~t3vf_rl.eval.stats` — Wilson intervals, exact McNemar, aggregation;
* :mod:`~t3vf_rl.eval.report` — Table 1 / Table 2 / efficiency layouts, ``eval_info.json``;
* :mod:`~t3vf_rl.eval.plots`, :mod:`~t3vf_rl.eval.video` — matplotlib / imageio, imported lazily.
"""

from t3vf_rl.eval.config import ConfigError, EvalConfig
from t3vf_rl.eval.stats import mcnemar_exact, paired_test, rate, wilson_interval

__all__ = ["ConfigError", "EvalConfig", "mcnemar_exact", "paired_test", "rate", "wilson_interval"]
