"""The training side's configs, torch-free: :class:`CollectConfig`, :class:`TrainConfig` and its :class:`MetaConfig`.

Each is a dataclass whose field docs are its command's ``--help``
(``t3vf-rl collect`` / ``t3vf-rl train``, built by ``t3vf_rl.cli._builder``)
and whose ``validate()`` refuses a bad value before torch is imported, naming
the option, the value and what is expected. :class:`TrainConfig` holds the
ttt-meta hyperparameters as one nested :class:`MetaConfig` (options
``--meta-<field>``), so the objective and the command read the same fields.

A stored training config (``train_config.json``, a checkpoint's
``train_config`` metadata) written before the nesting holds flat ``meta_*``
keys; :meth:`TrainConfig.from_dict` reads both layouts.

Examples:
    >>> cfg = TrainConfig.from_dict({"steps": 10, "meta_inner_lr": 0.1, "meta_learn_lr": False})
    >>> cfg.steps, cfg.meta.inner_lr, cfg.meta.learn_inner_lr
    (10, 0.1, False)
    >>> TrainConfig.from_dict(cfg.to_dict()) == cfg
    True
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from t3vf_rl._fields import choice_field
from t3vf_rl.validation import (
    DEFAULT_MAX_MEMORY_GB,
    ConfigError,
    check_choice,
    check_float,
    check_int,
    check_output_dir,
    did_you_mean,
)

__all__ = ["MetaConfig", "TrainConfig", "CollectConfig", "PRESETS", "OBJECTIVES", "EVAL_MODES", "META_GROUPS",
           "INNER_RULES", "POOLS", "IMAGE_SIZES", "PACKAGED_DIR"]

#: Model sizes of ``--preset``.
PRESETS: tuple[str, ...] = ("default", "tiny")
#: Training objectives (``--objective``): plain behaviour cloning or training for test-time training.
OBJECTIVES: tuple[str, ...] = ("bc", "ttt-meta")
#: Action selection of the final clean evaluation (``--eval-mode``).
EVAL_MODES: tuple[str, ...] = ("random", "deterministic")
#: Per-slot parameter groups of the reference backbones: what the inner step may adapt (``--meta-group``).
META_GROUPS: tuple[str, ...] = ("image_queries", "action_queries", "query_norm", "encoder_norm", "query_lora")
#: Inner update rules of ttt-meta (``--meta-inner-rule``).
INNER_RULES: tuple[str, ...] = ("nsgd", "sgd")
#: Scene pools of ``t3vf-rl collect --pool``.
POOLS: tuple[str, ...] = ("none", "train")
#: Image sides the tabletop renderer accepts (``t3vf_rl.envs.tabletop.MAX_IMAGE_SIZE``).
IMAGE_SIZES: tuple[int, int] = (8, 1024)
#: Where packaged checkpoints live (``t3vf_rl.modules.checkpoint.PACKAGED_DIR``, without importing torch).
PACKAGED_DIR = Path(__file__).resolve().parent.parent / "checkpoints"
#: Bounds of the ttt-meta sizes and weights (a meta-batch's rows; a loss weight's scale).
MAX_META_SIZE, MAX_META_WEIGHT, MAX_INNER_LR = 1024, 1e3, 1e4


@dataclass
class MetaConfig:
    """Hyperparameters of the test-time-training-aware objective (``t3vf-rl train --objective ttt-meta``)."""

    group: str = choice_field(META_GROUPS, "image_queries")
    """Adapted group of the inner step (what T3VF adapts at test time)."""
    inner_rule: str = choice_field(INNER_RULES, "nsgd")
    """Inner step: ``nsgd`` (normalised SGD, ``q - alpha g / rms(g)`` per slot: the step's size is
    alpha per coordinate, as Adam's first step, its direction the gradient's) or ``sgd``; evaluate with
    ``--optimizer`` set to the same rule."""
    inner_steps: int = 1
    """Steps of the inner loop (test time: ``grad_steps``)."""
    inner_updates: int = 1
    """U, sequential inner updates (test time: ``--max-updates U``). 1: one update on B random early pairs
    before a random time tau, the outer loss after tau. U > 1 (ours) follows the test-time schedule instead:
    update u on the B pairs of steps (u-1) B .. u B - 1 of the episode, starting from update u-1's q, and
    each later step's outer loss with the q of the updates completed before it (the first from step n + B)."""
    inner_lr: float = 0.05
    """Initial inner step size alpha (test time: ``--optimizer <inner_rule> --lr alpha``)."""
    learn_inner_lr: bool = True
    """Learn alpha (one scalar, Meta-SGD style) with the other parameters."""
    first_order: bool = False
    """Treat the inner gradient as a constant (first-order MAML): cheaper, no Hessian terms."""
    episodes: int = 8
    """E, episodes (adaptation slots) per meta-batch; the run's batch_size is then the plain-loss batch."""
    inner_pairs: int = 4
    """B, early pairs per episode for the inner step (test time: ``batch_size``)."""
    outer_steps: int = 4
    """C, later steps per episode for the outer loss."""
    base_weight: float = 1.0
    """Weight of the plain Eq.-3 loss at the unadapted q on the caller's base batch (0 disables it)."""
    outer_image_weight: float = 1.0
    """Weight of L_img on the later steps with the adapted q (the held-out foresight term)."""
    oracle_weight: float = 0.0
    """Weight of the *oracle branch*: the same inner step with the expert's action loss on the early
    steps in place of L_img, then behaviour cloning on the later steps (makes q a lever: the most
    any test-time loss could give is what this step gives)."""
    align_weight: float = 0.0
    """Weight of ``1 - cos(grad_q L_img, grad_q L_act)`` on the early steps, per episode: trains the
    image loss to move q the way the action loss would (the condition under which TTT helps)."""

    def validate(self, prefix: str = "--meta-") -> MetaConfig:
        """Check every value; errors name the option (``prefix`` + the field, ``--meta-inner-lr``)."""

        def opt(name: str) -> str:
            return prefix + name.replace("_", "-")

        check_choice(opt("group"), self.group, META_GROUPS)
        check_choice(opt("inner_rule"), self.inner_rule, INNER_RULES)
        check_float(opt("inner_lr"), self.inner_lr, min=0.0, min_open=True, max=MAX_INNER_LR,
                    what=" (the inner step size alpha)")
        for name in ("inner_steps", "inner_updates", "episodes", "inner_pairs", "outer_steps"):
            check_int(opt(name), getattr(self, name), min=1, max=MAX_META_SIZE)
        for name in ("base_weight", "outer_image_weight", "oracle_weight", "align_weight"):
            check_float(opt(name), getattr(self, name), min=0.0, max=MAX_META_WEIGHT)
        if self.align_weight > 0 and self.first_order:
            raise ConfigError(f"{opt('align_weight')}: needs the second-order graph; drop {opt('first_order')} "
                              f"or set {opt('align_weight')} 0")
        return self


#: Flat keys of a training config stored before :class:`MetaConfig` was nested whose name is not
#: ``meta_<field>`` (every other ``meta_<field>`` key maps to ``meta.<field>``).
_LEGACY_META_KEYS: dict[str, str] = {"meta_learn_lr": "learn_inner_lr"}


@dataclass
class TrainConfig:
    """Behaviour-cloning run configuration (every field is a ``t3vf-rl train`` option)."""

    dataset: str = "runs/demos/clean"
    """Dataset directory written by ``t3vf-rl collect``."""
    base_dataset: str = ""
    """Dataset of the plain-loss batches (empty: ``dataset``); e.g. expert demonstrations beside an
    on-policy ``dataset`` (``collect --policy``) whose episodes feed the ttt-meta batches."""
    output: str = "runs/bc"
    """Run directory (metrics, checkpoints, final model)."""
    preset: str = choice_field(PRESETS, "default")
    """Model size: ``default`` (ReferenceVF, ~1.9 M params) or ``tiny`` (tests)."""
    model_overrides: str = ""
    """JSON object of ReferenceVFConfig fields to override, e.g. '{"depth": 3}'."""
    steps: int = 5000
    """Optimizer steps."""
    batch_size: int = 32
    """Transitions per step."""
    lr: float = 5e-4
    """Peak learning rate."""
    min_lr_ratio: float = 0.05
    """Final LR as a fraction of the peak (cosine floor)."""
    shared_lr_ratio: float = 1.0
    """LR of every weight outside ``--meta-group`` (the shared weights) as a fraction of ``--lr``; the
    adapted group (q0) and ttt-meta's learned step size keep the full rate. 1: one rate for all (as the
    paper and every earlier run); below 1 keeps a fine-tuned base close to its start; 0 freezes it."""
    warmup_steps: int = 300
    """Linear warmup steps."""
    weight_decay: float = 0.01
    """AdamW weight decay (matrices only; see ``parameter_groups``)."""
    grad_clip: float = 1.0
    """Global gradient-norm clip (0 disables)."""
    action_weight: float = 1.0
    """lambda, the weight of L_act."""
    image_weight: float = 1.0
    """Weight of L_img."""
    gap: int = -1
    """Foresight gap n (-1: the model's ``foresight_gap``)."""
    seed: int = 0
    """Seed of the model init, the data order and the loss noise."""
    held_out: float = 0.05
    """Fraction of episodes (per task) held out for the image-loss report."""
    log_every: int = 50
    """Steps between CSV/TensorBoard rows."""
    checkpoint_every: int = 1000
    """Steps between training checkpoints."""
    keep_checkpoints: int = 2
    """Training checkpoints kept (older ones are deleted)."""
    resume: bool = True
    """Resume from the latest checkpoint in ``output`` if there is one."""
    stop_after: int = 0
    """Stop (as if killed) after this many steps of this invocation (0: run to the end; tests)."""
    max_minutes: float = 0.0
    """Stop the loop after this wall time, checkpointing first (0: no limit)."""
    eval_episodes: int = 10
    """Clean in-distribution episodes per task at the end (0 skips the evaluation)."""
    eval_mode: str = choice_field(EVAL_MODES, "random")
    """Action selection of the final evaluation: ``random`` (mean of K samples) or ``deterministic``."""
    eval_envs: int = 8
    """Envs stepped together in the evaluation (a SerialEnv)."""
    eval_seed: int = 100_000
    """Seed of the first evaluation episode (disjoint from collection seeds)."""
    num_threads: int = 1
    """torch intra-op threads (1 avoids stalls on shared CPUs)."""
    max_memory_gb: float = DEFAULT_MAX_MEMORY_GB
    """Refuse to start when the estimated memory (dataset in RAM, model and AdamW state, one step's
    activations, the final evaluation's envs; ``t3vf_rl.train.memory``) exceeds this (GB)."""
    tensorboard: bool = True
    """Also write TensorBoard logs (if tensorboard is installed)."""
    progress: bool = True
    """Show a progress bar."""
    objective: str = choice_field(OBJECTIVES, "bc")
    """``bc`` (paper Eq. 3, the default) or ``ttt-meta`` (train for test-time training: an inner
    image-loss step on q from early pairs, then BC + L_img on later steps; ``t3vf_rl.train.meta``)."""
    init_checkpoint: str = ""
    """Start from this checkpoint (name or directory) instead of a fresh model (preset is then
    ignored; model_overrides may change loss fields such as change_weight, not shapes)."""
    meta: MetaConfig = field(default_factory=MetaConfig)
    """ttt-meta (``--objective ttt-meta``): the inner step and the outer loss."""

    def validate(self) -> TrainConfig:
        """Check every value (no torch needed); raises :class:`ConfigError` naming the option."""
        _check_dataset("--dataset", self.dataset, "")
        if self.base_dataset:
            _check_dataset("--base-dataset", self.base_dataset, " (or empty: --dataset)")
        check_output_dir("--output", self.output)
        if not self.init_checkpoint:
            check_choice("--preset", self.preset, PRESETS)
        if self.model_overrides:
            _check_overrides_json(self.model_overrides)
        for name in ("steps", "batch_size", "log_every", "checkpoint_every", "keep_checkpoints", "eval_envs",
                     "num_threads"):
            check_int(_opt(name), getattr(self, name), min=1)
        for name in ("warmup_steps", "stop_after", "eval_episodes", "seed", "eval_seed"):
            check_int(_opt(name), getattr(self, name), min=0)
        gap = check_int("--gap", self.gap)
        if gap != -1 and gap < 1:
            raise ConfigError(f"--gap: got {gap}; expected an integer >= 1, or -1 for the model's foresight_gap")
        check_float("--lr", self.lr, min=0.0, min_open=True, max=1.0, what=" (the peak learning rate)")
        check_float("--min-lr-ratio", self.min_lr_ratio, min=0.0, max=1.0)
        check_float("--shared-lr-ratio", self.shared_lr_ratio, min=0.0, max=1.0,
                    what=" (a fraction of --lr for the weights outside --meta-group)")
        check_float("--max-memory-gb", self.max_memory_gb, min=0.0, min_open=True)
        for name in ("weight_decay", "grad_clip", "action_weight", "image_weight", "max_minutes"):
            check_float(_opt(name), getattr(self, name), min=0.0)
        if self.action_weight == 0 and self.image_weight == 0:
            raise ConfigError("--action-weight, --image-weight: both are 0; nothing would be trained")
        check_float("--held-out", self.held_out, min=0.0, max=1.0, max_open=True,
                    what=" (a fraction of each task's episodes)")
        check_choice("--eval-mode", self.eval_mode, EVAL_MODES)
        check_choice("--objective", self.objective, OBJECTIVES)
        self.meta.validate()
        return self

    def to_dict(self) -> dict[str, Any]:
        """The JSON-able config (``train_config.json``), ``meta`` as a nested object."""
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> TrainConfig:
        """A config from :meth:`to_dict`'s layout or the older flat one (``meta_inner_lr``, ...).

        Unknown keys are ignored, as in ``EvalConfig.from_dict`` (a stored config may name fields
        a later version dropped).
        """
        data = dict(data)
        meta = dict(data.pop("meta", None) or {})
        for key in [k for k in data if k.startswith("meta_")]:
            meta.setdefault(_LEGACY_META_KEYS.get(key, key[len("meta_"):]), data.pop(key))
        names = {f.name for f in dataclasses.fields(cls)} - {"meta"}
        meta_names = {f.name for f in dataclasses.fields(MetaConfig)}
        return cls(**{k: v for k, v in data.items() if k in names},
                   meta=MetaConfig(**{k: v for k, v in meta.items() if k in meta_names}))


def _opt(name: str) -> str:
    return "--" + name.replace("_", "-")


def _check_dataset(arg: str, value: str, alternative: str) -> None:
    """``value`` is a dataset directory written by ``t3vf-rl collect`` (it holds ``meta.json``)."""
    data = Path(value).expanduser()
    if not (data / "meta.json").is_file():
        why = "no such directory" if not data.exists() else "no meta.json in it"
        raise ConfigError(f"{arg}: {value!r}: {why}; expected a dataset written by t3vf-rl collect{alternative}")


def _check_overrides_json(text: str) -> None:
    """``--model-overrides`` is a JSON object (its fields are checked against the model config later)."""
    try:
        overrides = json.loads(text)
    except json.JSONDecodeError as err:
        raise ConfigError(f"--model-overrides: not valid JSON ({err.msg} at char {err.pos}); "
                          "expected an object such as '{\"depth\": 3}'") from None
    if not isinstance(overrides, dict):
        raise ConfigError(f"--model-overrides: got a JSON {type(overrides).__name__}; expected an object "
                          "such as '{\"depth\": 3}'")


@dataclass
class CollectConfig:
    """Scripted-demonstration collection on the tabletop suite (every field is a ``t3vf-rl collect`` option)."""

    output: str = "runs/demos/clean"
    """Dataset directory to create (written atomically)."""
    tasks: list[str] = field(default_factory=lambda: ["all"])
    """Task names, or ``all``."""
    episodes_per_task: int = 200
    """Expert episodes attempted per task (failed ones are dropped)."""
    pool: str = choice_field(POOLS, "none")
    """``none`` (clean scenes) or ``train`` (the train pools of all seven perturbation dimensions)."""
    clean_fraction: float = 0.25
    """With ``pool=train``: fraction of each task's episodes left clean."""
    seed: int = 0
    """Offset of the episode seeds (clean: 100000 + seed + i; perturbed: 200000 + seed + i)."""
    num_envs: int = 8
    """Envs stepped together (a SerialEnv in this process: the expert reads the simulators)."""
    image_size: int = 64
    """Image side."""
    noise_std: float = 0.2
    """Std of Gaussian noise added to the *executed* xyz actions (DART-style); labels stay the clean expert action."""
    noise_fraction: float = 0.5
    """Fraction of episodes collected with executed-action noise (the rest noise-free)."""
    overwrite: bool = False
    """Replace an existing dataset at ``output``."""
    progress: bool = True
    """Show a progress bar."""
    dimensions: list[str] = field(default_factory=lambda: ["all"])
    """With ``pool=train``: dimensions of the perturbed episodes (cycled with the levels), ``all`` for the
    seven visual ones, or names (dynamics ones and ``a+b`` combinations included)."""
    policy: str = ""
    """On-policy data (DAgger): roll this checkpoint's base policy instead of the expert, label every
    state with the shift-aware expert's action, keep failed episodes (``t3vf_rl.train.onpolicy``);
    the noise options are then unused. Empty: expert demonstrations."""
    beta: float = 0.0
    """With ``policy``: probability of executing the expert's action at a step (beta-DAgger; 0: pure on-policy)."""
    adapt: bool = False
    """With ``policy``: the policy adapts while it collects, as ``t3vf-rl eval --methods t3vf`` does (per-env
    slots, the delayed pairs, the gate and the updates, with the checkpoint's test-time settings, which
    ``t3vf-rl set-ttt`` writes), so the states after an update are the adapted policy's (ours; the default
    rolls the unadapted policy)."""

    def validate(self) -> CollectConfig:
        """Check every value (no torch needed: task and dimension names are checked by the command)."""
        check_int("--episodes-per-task", self.episodes_per_task, min=1)
        check_choice("--pool", self.pool, POOLS)
        check_float("--clean-fraction", self.clean_fraction, min=0.0, max=1.0)
        check_int("--seed", self.seed, min=0)
        check_int("--num-envs", self.num_envs, min=1)
        check_int("--image-size", self.image_size, min=IMAGE_SIZES[0], max=IMAGE_SIZES[1])
        check_float("--noise-std", self.noise_std, min=0.0, what=" (action units)")
        check_float("--noise-fraction", self.noise_fraction, min=0.0, max=1.0)
        if not self.tasks:
            raise ConfigError("--tasks: needs at least one task name, or 'all'")
        check_output_dir("--output", self.output, must_not_exist=not self.overwrite,
                         hint=" (pass --overwrite to replace it)")
        check_float("--beta", self.beta, min=0.0, max=1.0, what=" (the probability of executing the expert)")
        if self.policy:
            _check_policy(self.policy)
        elif self.beta > 0:
            raise ConfigError(f"--beta: got {self.beta} without --policy; beta mixes the expert into a "
                              "policy's rollouts: give --policy <checkpoint>, or leave --beta at 0")
        if self.adapt and not self.policy:
            raise ConfigError("--adapt: given without --policy; only a checkpoint's own rollouts can adapt: "
                              "give --policy <checkpoint>, or leave --adapt out")
        if not self.dimensions:
            raise ConfigError("--dimensions: needs at least one dimension name, or 'all'")
        if self.pool == "none" and self.dimensions not in (["all"], "all"):
            raise ConfigError(f"--dimensions: got {self.dimensions} with --pool none (clean scenes only); "
                              "pass --pool train to collect perturbed episodes")
        return self


def _check_policy(policy: str) -> None:
    """``--policy`` names a checkpoint directory or a packaged checkpoint (torch-free)."""
    path = Path(policy).expanduser()
    if (path / "config.json").is_file() or (PACKAGED_DIR / policy / "config.json").is_file():
        return
    names = sorted(p.name for p in PACKAGED_DIR.iterdir() if (p / "config.json").is_file())
    raise ConfigError(f"--policy: invalid value {policy!r}{did_you_mean(policy, names)} (expected a "
                      f"checkpoint directory or one of {names})")
