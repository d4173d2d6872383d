"""Training: scripted demonstrations -> a dataset -> a behaviour-cloned (or TTT-meta-trained) VF-VLA.

* :mod:`~t3vf_rl.train.collect` — scripted (or noisy) expert rollouts written as a memory-mapped dataset;
* :mod:`~t3vf_rl.train.onpolicy` — DAgger-style rollouts of a checkpoint, labelled by the expert;
* :mod:`~t3vf_rl.train.dataset` — :class:`~t3vf_rl.train.dataset.DemoDataset` and its episode-aware sampler;
* :mod:`~t3vf_rl.train.bc` — behaviour cloning (paper Eq. 3), checkpoints and resume;
* :mod:`~t3vf_rl.train.meta` — the meta objective: training *for* the test-time step;
* :mod:`~t3vf_rl.train.evaluate` — the small clean-success evaluation at the end of a run;
* :mod:`~t3vf_rl.train.model_card` — a shipped checkpoint's ``MODEL_CARD.md`` from its reports.

Importing this package imports nothing (no torch): the commands parse and check
their options before the submodules they need are loaded.

Examples:
    >>> from t3vf_rl.train.dataset import split_episodes  # a submodule, imported by name
    >>> split_episodes.__module__
    't3vf_rl.train.dataset'
"""
