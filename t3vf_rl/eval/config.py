"""The evaluation config: one dataclass whose field docs become ``--help``, and its validation.

Field docstrings (the string literal under each field) are read from the
source with :mod:`ast`, CleanRL-style, so the documentation lives in one place;
the command line is built from the dataclass by ``t3vf_rl.cli._builder``
(choices from the same constants :meth:`EvalConfig.validate` checks).
Every validation error names the argument, the value received and what is
expected, with a did-you-mean suggestion for names.
"""

from __future__ import annotations

import dataclasses
import importlib.util
import os
from dataclasses import dataclass
from typing import Any

from t3vf_rl._fields import choice_field, field_docs
from t3vf_rl.ttt.config import (  # noqa: F401 (MAX_LR, MAX_WEIGHT_DECAY: importable here as before)
    CONTINUAL_POLICIES,
    MAX_LR,
    MAX_WEIGHT_DECAY,
    OPTIMIZERS,
    RESET_POLICIES,
    GateConfig,
    TTTConfig,
)
from t3vf_rl.validation import (
    DEFAULT_MAX_MEMORY_GB,
    ConfigError,
    check_choice,
    check_device,
    check_float,
    check_int,
    check_output_dir,
    check_types,
    did_you_mean,
)

__all__ = [
    "ConfigError",
    "EvalConfig",
    "EVAL_METHODS",
    "GATE_MODES",
    "field_docs",
    "did_you_mean",
]

#: Methods selectable on the command line (the rows of Table 1 / Table 2, and the oracle ceiling:
#: test-time training on the expert's action labels, :mod:`t3vf_rl.eval.oracle`).
EVAL_METHODS: tuple[str, ...] = ("base", "ttt", "ttt-fixed", "t3vf", "oracle")
#: Gate modes of ``t3vf``: the paper's rolling window or the official code's whole-history gate.
GATE_MODES: tuple[str, ...] = ("rolling", "history")
#: Where the episodes run (``--backend``): this process, or Ray actors (:mod:`t3vf_rl.eval.ray_backend`).
BACKENDS: tuple[str, ...] = ("local", "ray")
#: How the --num-envs envs of a run are stepped (``--env-backend``): a ``SerialEnv`` of one env per
#: simulation, one batched env (a suite's ``make_batched_env``, e.g. the tabletop's ``BatchedTabletopEnv``),
#: or that batched env in one worker process per env group (``process``, :mod:`t3vf_rl.eval.overlap`).
ENV_BACKENDS: tuple[str, ...] = ("auto", "serial", "batched", "process")
#: How episodes reach the envs (``--assignment``): a queue shared by the envs, fixed per-env lists, or
#: the queue whenever results cannot depend on it (``--reset-policy episode`` and a suite that supports it).
ASSIGNMENTS: tuple[str, ...] = ("auto", "shared", "static")
#: Bounds of ``--workers`` / ``--overlap`` (each worker or group holds its own envs and model copy).
MAX_WORKERS: int = 4096
MAX_OVERLAP: int = 64


#: The defaults of the TTT and gate fields below are those of :class:`~t3vf_rl.ttt.config.TTTConfig`
#: and :class:`~t3vf_rl.ttt.config.GateConfig` (torch-free), and :meth:`EvalConfig.validate` runs their
#: ``validate()``. optimizer, lr, batch_size, group and grad_steps are unset (None) here: a run takes them
#: from the checkpoint's ``ttt`` metadata, else TTTConfig's (:mod:`t3vf_rl.eval.ttt_settings`).
_TTT, _GATE = TTTConfig(), GateConfig()
#: Choices of ``--optimizer`` / ``--reset-policy``: the trainer's own (:mod:`t3vf_rl.ttt.config`).
OPTIMIZER_CHOICES: tuple[str, ...] = OPTIMIZERS
RESET_CHOICES: tuple[str, ...] = RESET_POLICIES


def usable_cores() -> int:
    """CPU cores this process may run on (its affinity mask where the OS has one, else the CPU count)."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # no affinity call (macOS, Windows)
        return os.cpu_count() or 1


def effective_rho(rho: float | None, gate_mode: str) -> float:
    """The gate quantile a run uses: ``rho``, or the mode's default (0.3 rolling, 0.7 history).

    Examples:
        >>> effective_rho(None, "rolling"), effective_rho(None, "history"), effective_rho(0.5, "rolling")
        (0.3, 0.7, 0.5)
    """
    if rho is not None:
        return float(rho)
    return 0.7 if gate_mode == "history" else 0.3


@dataclass
class EvalConfig:
    """Evaluate a checkpoint with several test-time methods on the same episodes."""

    checkpoint: str = "tabletop-perturbed"
    """Shipped checkpoint name, checkpoint directory, or ``module:function`` returning a backbone."""
    methods: tuple[str, ...] = choice_field(EVAL_METHODS, ("base", "t3vf"))
    """Methods to compare: base, ttt (unfiltered), ttt-fixed (fixed threshold), t3vf (adaptive buffer), oracle
    (the ceiling: the same updates on the scripted expert's action labels; needs a suite with an expert)."""
    gate_mode: str | None = choice_field(GATE_MODES, None)
    """Gate of t3vf: rolling (the paper's |V|-window quantile) or history (the official code) (unset: the checkpoint's ttt setting, else rolling)."""
    split: str = "eval"
    """Episode set: eval (report), validation-perturbed (choose hyperparameters), clean, eval-<dim>, ..."""
    dimensions: tuple[str, ...] = ()
    """Perturbation dimensions to run (empty: all)."""
    levels: tuple[int, ...] = ()
    """Difficulty levels 1-5 to run (empty: all)."""
    tasks: tuple[str, ...] = ()
    """Tasks to run (empty: all)."""
    episodes: int = 8
    """Episodes per dimension, balanced over tasks and levels (0: every episode of the split)."""
    num_envs: int = 8
    """Envs stepped together in one SerialEnv (one adaptation slot each)."""
    overlap: int = 0
    """Env groups per method stepped concurrently in threads, one group's env steps overlapping another's forward (0: off, or with --env-backend process one group per usable CPU core; >= 2 splits --num-envs into that many groups)."""
    env_processes: bool = False
    """Step the --num-envs envs of each run in worker processes (TorchRL ParallelEnv, forkserver start) instead of one SerialEnv in this process; episodes then go to fixed per-env lists."""
    env_backend: str = choice_field(ENV_BACKENDS, "auto")
    """How the --num-envs envs of a run are stepped: auto (batched where the suite offers it and --env-processes is off, else serial), serial (a TorchRL SerialEnv of one env per simulation, in this process), batched (one env of batch size N holding the N simulations, sharing their renderers; the suite must offer it, the tabletop suite does), or process (the envs in --overlap groups, each group's simulations in one batched env in its own worker process, stepped while another group's forward runs here; --overlap 0 picks one group per usable CPU core, at most --num-envs; fixed per-env episode lists). Same per-episode results."""
    assignment: str = choice_field(ASSIGNMENTS, "auto")
    """How episodes reach the envs: shared (the next episode goes to whichever env resets first, so no env idles while others finish), static (episode j on env j mod N), auto (shared unless --reset-policy never)."""
    backend: str = choice_field(BACKENDS, "local")
    """Where episodes run: local (this process) or ray (--workers Ray actors; pip install -e ".[ray]")."""
    workers: int = 0
    """Ray actors, each loading the checkpoint once and running --num-envs envs (0: one per CPU of the cluster, or one per GPU when it has GPUs)."""
    address: str = ""
    """Ray cluster to join (auto, or ray://host:10001); empty: start a local Ray on this machine."""
    gpus_per_worker: float | None = None
    """GPUs each Ray worker reserves; with GPUs its model runs on cuda (default: the cluster's GPUs / --workers, at most 1)."""
    seed: int = 0
    """Run seed, mixed into every episode's policy-noise seed (same for all methods)."""
    output_dir: str = ""
    """Run directory (empty: runs/eval-<checkpoint>-<time>). An existing one is resumed."""
    device: str = "cpu"
    """Torch device of the model."""
    gap: int = 4
    """n: prediction gap (steps between o_t and the attained o_{t+n})."""
    batch_size: int | None = None
    """B: accepted pairs per query update (unset: the checkpoint's ttt setting, else 4, the paper's)."""
    num_samples: int = 5
    """K: action samples per step (the executed action is their mean, for every method)."""
    window: int = _GATE.window
    """|V|: size of the rolling variance buffer."""
    rho: float | None = None
    """Gate quantile (default: 0.3 rolling, 0.7 history)."""
    warmup: int = _GATE.warmup
    """history gate: accept-all steps at episode start."""
    fixed_threshold: float | None = None
    """tau of ttt-fixed (default: the rho-quantile of base variances on validation episodes)."""
    lr: float | None = None
    """Learning rate of the query optimizer (unset: the checkpoint's ttt setting, else 5e-2, the paper's)."""
    optimizer: str | None = choice_field(OPTIMIZER_CHOICES, None)
    """Query optimizer (unset: the checkpoint's ttt setting, else adam, the paper's)."""
    weight_decay: float = _TTT.weight_decay
    """Weight decay of the query optimizer."""
    grad_steps: int | None = None
    """Gradient steps per update on the same B pairs (unset: the checkpoint's ttt setting, else 1)."""
    group: str | None = None
    """Adapted parameter group of the backbone (unset: the checkpoint's ttt setting, else image_queries)."""
    reset_policy: str = choice_field(RESET_CHOICES, _TTT.reset_policy)
    """episode: restore q at every episode start (the paper); never: continual adaptation; anchor: continual,
    q pulled back to q0 + anchor_carry (q - q0) at every episode end (ours: its drift stays bounded)."""
    anchor_carry: float = _TTT.anchor_carry
    """--reset-policy anchor: fraction of q's offset from the checkpoint carried into the next episode, in [0, 1)."""
    max_drift: float | None = _TTT.max_drift
    """Largest RMS per coordinate of q - q0 in an episode (ours; unset: the checkpoint's ttt setting, else unbounded, the paper); q is pulled back onto it after every step."""
    max_updates: int | None = _TTT.max_updates
    """Most query updates per episode and env (ours; unset: the checkpoint's ttt setting, else no limit, the paper); later accepted pairs are dropped."""
    min_loss: float | None = _TTT.min_loss
    """A surprise test (ours; unset: the checkpoint's ttt setting, else none, the paper): an episode whose first B accepted pairs have an image loss below this takes no update."""
    familiarity: float | None = None
    """A first-frame familiarity test (ours; unset: the checkpoint's ttt setting, else none, the paper): an episode whose first frame is farther from the suite's clean reference frames than this quantile of clean validation frames is (a visual shift) takes no update, e.g. 0.95."""
    paper_schedule: bool = False
    """Ignore the test-time schedule a checkpoint carries (gate mode, max drift, max updates, min loss, familiarity): the paper's, unless given as options."""
    chunk: int = 0
    """Episodes a method runs before the next method's turn (interleaved timing; 0: num_envs)."""
    videos: int = 2
    """Episodes per method recorded as video (attained frames beside the foresight)."""
    plots: bool = True
    """Write the plots (needs matplotlib)."""
    progress: bool = True
    """Show a progress bar (only on a terminal)."""
    suite: str = "tabletop"
    """Environment suite: tabletop, libero_spatial/_object/_goal/_10/_90 (``libero`` extra), or ``module:object`` with episodes(split) and make_env(episodes, ...)."""
    threads: int = 1
    """torch intra-op threads (1 avoids stalls on small shared CPU machines; 0: torch's default)."""
    max_memory_gb: float = DEFAULT_MAX_MEMORY_GB
    """Refuse to start when the estimated memory of the envs and action samples exceeds this (GB)."""
    verbose: bool = False
    """Show library INFO logs and third-party (torchrl) log lines."""

    def __post_init__(self) -> None:
        self.methods = tuple(self.methods)
        self.dimensions = tuple(self.dimensions)
        self.levels = tuple(int(x) for x in self.levels)
        self.tasks = tuple(self.tasks)

    def validate(self) -> EvalConfig:
        """Check every value (types, ranges, choices); raises :class:`ConfigError` naming the argument.

        Imports no torch: the CLI calls it before loading anything.
        """
        check_types(self)
        if not self.methods:
            raise ConfigError("--methods: needs at least one method")
        for m in self.methods:
            check_choice("--methods", m, EVAL_METHODS)
        if len(set(self.methods)) != len(self.methods):
            raise ConfigError(f"--methods: duplicate methods in {list(self.methods)}")
        if self.gate_mode is not None:
            check_choice("--gate-mode", self.gate_mode, GATE_MODES)
        self._check_ttt_and_gate()
        check_choice("--backend", self.backend, BACKENDS)
        check_choice("--assignment", self.assignment, ASSIGNMENTS)
        check_choice("--env-backend", self.env_backend, ENV_BACKENDS)
        if self.env_processes and self.env_backend not in ("auto", "serial"):
            raise ConfigError(f"--env-backend: got {self.env_backend!r} with --env-processes; the worker "
                              "processes step one env each: use --env-backend serial (or --env-backend process "
                              "without --env-processes: one worker process per env group)")
        for flag, on in (("--env-processes", self.env_processes),
                         ("--env-backend process", self.env_backend == "process")):
            if on and self.assignment == "shared":
                raise ConfigError(f"--assignment: got 'shared' with {flag}; the episode queue is shared "
                                  "by the envs of one process only: use auto or static")
        if self.env_backend == "process" and "oracle" in self.methods:
            raise ConfigError("--env-backend: got 'process' with --methods oracle; the oracle reads the "
                              "simulations in this process: use --env-backend serial or batched")
        if self.assignment == "shared" and self.reset_policy in CONTINUAL_POLICIES:
            raise ConfigError(f"--assignment: got 'shared' with --reset-policy {self.reset_policy}; q carried from episode "
                              "to episode makes results depend on which env ran what before: use static or auto")
        check_int("--workers", self.workers, min=0, max=MAX_WORKERS)
        check_int("--overlap", self.overlap, min=0, max=MAX_OVERLAP)
        if self.overlap == 1:
            raise ConfigError("--overlap: got 1; expected 0 (off) or >= 2 env groups to overlap")
        if self.overlap > self.num_envs:
            raise ConfigError(f"--overlap: got {self.overlap} groups for --num-envs {self.num_envs}; "
                              "expected at most one group per env")
        if self.gpus_per_worker is not None:
            check_float("--gpus-per-worker", self.gpus_per_worker, min=0.0)
        if self.backend == "ray" and self.reset_policy in CONTINUAL_POLICIES:
            raise ConfigError(f"--backend ray: --reset-policy {self.reset_policy} carries q across episodes, so results "
                              "depend on which worker ran which episode; use --reset-policy episode "
                              "or --backend local")
        if self.backend != "ray":
            for opt, value, default in (("--workers", self.workers, 0), ("--address", self.address, ""),
                                        ("--gpus-per-worker", self.gpus_per_worker, None)):
                if value != default:
                    raise ConfigError(f"{opt}: got {value!r} with --backend {self.backend}; "
                                      "it applies to --backend ray only")
        elif importlib.util.find_spec("ray") is None:  # last: bad values are named first
            raise ConfigError('--backend ray: needs the optional extra ray (pip install -e ".[ray]")')
        for name in ("num_envs", "gap"):
            check_int(f"--{name.replace('_', '-')}", getattr(self, name), min=1)
        if self.num_samples < 2:
            raise ConfigError(f"--num-samples: got {self.num_samples}; the action variance needs K >= 2")
        for name in ("episodes", "chunk", "videos", "threads"):
            check_int(f"--{name}", getattr(self, name), min=0)
        check_float("--max-memory-gb", self.max_memory_gb, min=0.0, min_open=True)
        if self.familiarity is not None:
            check_float("--familiarity", self.familiarity, min=0.0, min_open=True, max=1.0,
                        what=" (a quantile of the clean frames' familiarity scores)")
        for level in self.levels:
            if not 1 <= level <= 5:
                raise ConfigError(f"--levels: got {level}; expected levels in 1..5")
        check_device("--device", self.device)
        if self.output_dir:
            check_output_dir("--output-dir", self.output_dir)
        return self

    @property
    def envs_in_workers(self) -> bool:
        """The envs step in other processes (``--env-processes`` or ``--env-backend process``), so they
        cannot take episodes from a queue that lives in this one.

        Examples:
            >>> EvalConfig().envs_in_workers, EvalConfig(env_backend="process").envs_in_workers
            (False, True)
        """
        return self.env_processes or self.env_backend == "process"

    def env_groups(self, cores: int | None = None) -> int:
        """Env groups of a run (:mod:`t3vf_rl.eval.overlap`): ``--overlap``, or its automatic value.

        With ``--env-backend process`` and ``--overlap 0``: one group (one worker
        process) per usable CPU core (``cores``, default the cores this process may
        run on), at least 2 so that one group's env steps overlap another's forward,
        at most ``--num-envs``.

        Examples:
            >>> EvalConfig(num_envs=8, overlap=2).env_groups(), EvalConfig(num_envs=8).env_groups()
            (2, 0)
            >>> [EvalConfig(num_envs=n, env_backend="process").env_groups(cores=4) for n in (1, 3, 8)]
            [1, 3, 4]
        """
        if self.overlap or self.env_backend != "process":
            return self.overlap
        if cores is None:
            cores = usable_cores()
        return max(1, min(self.num_envs, max(2, cores)))

    def _check_ttt_and_gate(self) -> None:
        """The test-time settings' own checks (:mod:`t3vf_rl.ttt.config`); an unset (None) one is not checked.

        The gate's ``threshold`` is ``--fixed-threshold`` (ttt-fixed's gate); t3vf's runs ``--gate-mode``.
        """
        given = {f.name: getattr(self, f.name) for f in dataclasses.fields(TTTConfig) if hasattr(self, f.name)}
        TTTConfig(**{name: value for name, value in given.items() if value is not None}).validate()
        GateConfig(mode=self.gate_mode or "rolling", window=self.window, rho=self.rho, warmup=self.warmup,
                   threshold=self.fixed_threshold).validate()

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> EvalConfig:
        names = {f.name for f in dataclasses.fields(cls)}
        return cls(**{k: v for k, v in data.items() if k in names})


#: Fields that do not change any episode's result (may differ when resuming a run directory).
NON_RESULT_FIELDS: frozenset[str] = frozenset(
    {"num_envs", "output_dir", "chunk", "videos", "plots", "progress", "device", "episodes",
     "dimensions", "levels", "tasks", "methods", "threads", "split", "max_memory_gb", "verbose",
     "backend", "workers", "address", "gpus_per_worker", "overlap", "assignment",
     "env_processes", "env_backend"}
)
