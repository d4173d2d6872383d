"""The test-time settings a run uses: the options given, else the checkpoint's ``ttt`` metadata, else the paper's.

A checkpoint meta-trained for test-time training (``t3vf-rl train --objective
ttt-meta``) was trained for one update rule: its inner step (optimizer ``nsgd``
with the learned step size, B pairs, the adapted group, the inner steps). The
run writes it into the checkpoint's ``config.json`` as ``metadata["ttt"]``::

    {"optimizer": "nsgd", "lr": 0.0469, "batch_size": 4, "group": "image_queries", "grad_steps": 1}

``t3vf-rl eval``, ``reproduce`` and ``diagnose`` leave these five options unset
by default (``None``); :func:`resolve_ttt_settings` fills each unset one from
that metadata, or, for a checkpoint without it (``tabletop-clean``,
``tabletop-perturbed``, a ``module:function`` backbone), from the paper's
defaults (Adam, lr 5e-2, B = 4, image queries, one step: exactly what those
checkpoints ran before). An option given explicitly always wins. The returned
table (value and source per setting) goes into the run's ``config.json``
(``resolved.ttt_settings``) and the command's output.

The checkpoint may also carry a test-time *schedule* chosen for it on validation (ours, all unset in the
paper): ``gate_mode``, ``max_drift``, ``max_updates``, ``min_loss`` and ``familiarity``
(:data:`SCHEDULE_SETTINGS`, written by ``t3vf-rl set-ttt``). They resolve the same way (an option
given wins), and ``--paper-schedule`` ignores the checkpoint's: the paper's rolling gate, unbounded,
every batch, no test.

Examples:
    >>> from t3vf_rl.eval.config import EvalConfig
    >>> cfg = EvalConfig(checkpoint="tabletop-meta", lr=0.01)
    >>> table = resolve_ttt_settings(cfg)
    >>> cfg.optimizer, table["optimizer"]["source"], cfg.lr, table["lr"]["source"]
    ('nsgd', 'checkpoint', 0.01, 'option')
    >>> table = resolve_ttt_settings(EvalConfig(checkpoint="tabletop-perturbed"))
    >>> table["optimizer"], table["lr"]
    ({'value': 'adam', 'source': 'default'}, {'value': 0.05, 'source': 'default'})
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from t3vf_rl.ttt.config import TTTConfig
from t3vf_rl.validation import ConfigError

__all__ = ["TTT_SETTINGS", "RULE_SETTINGS", "SCHEDULE_SETTINGS", "PAPER_TTT_SETTINGS", "checkpoint_ttt",
           "resolve_ttt_settings", "describe_ttt_settings", "write_checkpoint_ttt"]

#: The update rule a meta-trained checkpoint was trained for (``--optimizer --lr --batch-size --group --grad-steps``).
RULE_SETTINGS: tuple[str, ...] = ("optimizer", "lr", "batch_size", "group", "grad_steps")
#: The schedule chosen for a checkpoint on validation (``t3vf-rl set-ttt``); ``--paper-schedule`` ignores it.
SCHEDULE_SETTINGS: tuple[str, ...] = ("gate_mode", "max_drift", "max_updates", "min_loss", "familiarity")
#: The options a checkpoint's ``ttt`` metadata may set.
TTT_SETTINGS: tuple[str, ...] = RULE_SETTINGS + SCHEDULE_SETTINGS
#: The paper's values (:class:`~t3vf_rl.ttt.config.TTTConfig`'s defaults, the rolling gate, no schedule option
#: of ours), used where neither an option nor the checkpoint says.
PAPER_TTT_SETTINGS: dict[str, Any] = {**{n: getattr(TTTConfig(), n) for n in RULE_SETTINGS}, "gate_mode": "rolling",
                                      "max_drift": None, "max_updates": None, "min_loss": None, "familiarity": None}
#: Attribute of a resolved config holding the table (not a dataclass field: never an option).
_TABLE_ATTR = "_ttt_settings"


def _number(value: Any) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)


def _valid(name: str, value: Any) -> bool:
    if name in ("optimizer", "group"):
        return isinstance(value, str) and bool(value)
    if name == "gate_mode":
        from t3vf_rl.ttt.config import GATE_MODES

        return value in GATE_MODES
    if name in ("lr", "max_drift"):
        return _number(value) and value > 0
    if name == "min_loss":
        return _number(value) and value >= 0
    if name == "familiarity":
        return _number(value) and 0 < value <= 1
    return isinstance(value, int) and not isinstance(value, bool) and value >= 1


def checkpoint_ttt(checkpoint: str, names: Sequence[str] = TTT_SETTINGS) -> dict[str, Any]:
    """The ``metadata["ttt"]`` settings ``names`` of a checkpoint directory or packaged name (``{}``: none).

    A ``module:function`` backbone, or a path that is no checkpoint, has none
    (loading it reports that). A malformed entry among ``names`` raises
    :class:`ConfigError` naming the checkpoint, the setting and the value.
    """
    if ":" in checkpoint and not Path(checkpoint).exists():
        return {}
    from t3vf_rl.modules.checkpoint import CONFIG_NAME, CheckpointError, resolve_checkpoint

    try:
        path = resolve_checkpoint(checkpoint) / CONFIG_NAME
        data = json.loads(path.read_text())
    except (CheckpointError, OSError, json.JSONDecodeError, UnicodeDecodeError):
        return {}  # not a checkpoint (or unreadable): load_backbone names the problem
    ttt = (data.get("metadata") or {}).get("ttt") if isinstance(data, dict) else None
    if not isinstance(ttt, dict):
        return {}
    out = {}
    for name in names:
        if name in ttt:
            if not _valid(name, ttt[name]):
                raise ConfigError(f"--checkpoint: {path}: metadata ttt.{name} = {ttt[name]!r} is not a valid "
                                  f"--{name.replace('_', '-')}; fix the checkpoint or pass the option explicitly")
            floats = ("lr", "max_drift", "min_loss", "familiarity")
            out[name] = float(ttt[name]) if name in floats else ttt[name]
    return out


def resolve_ttt_settings(config: Any) -> dict[str, dict[str, Any]]:
    """Fill ``config``'s unset test-time settings in place; return ``{name: {"value", "source"}}``.

    ``source`` is ``option`` (given explicitly), ``checkpoint`` (its ``ttt``
    metadata) or ``default`` (the paper's). Idempotent: a second call returns
    the first call's table.
    """
    table = getattr(config, _TABLE_ATTR, None)
    if table is not None and all(getattr(config, n) == table.get(n, {"value": None})["value"] for n in TTT_SETTINGS):
        return table
    unset = [n for n in TTT_SETTINGS if getattr(config, n) is None]
    paper = bool(getattr(config, "paper_schedule", False))
    wanted = [n for n in unset if not (paper and n in SCHEDULE_SETTINGS)]
    from_ckpt = checkpoint_ttt(config.checkpoint, wanted) if wanted else {}
    table = {}
    for name in TTT_SETTINGS:
        if name not in unset:
            source = "option"
        elif name in from_ckpt:
            setattr(config, name, from_ckpt[name])
            source = "checkpoint"
        else:
            setattr(config, name, PAPER_TTT_SETTINGS[name])
            source = "default"
        if source == "default" and PAPER_TTT_SETTINGS[name] is None:
            continue  # an option of ours, unset: the paper's behaviour, not worth a line
        table[name] = {"value": getattr(config, name), "source": source}
    object.__setattr__(config, _TABLE_ATTR, table)
    if unset and hasattr(config, "validate"):
        config.validate()  # a checkpoint's value must pass the same checks as the option
    return table


def describe_ttt_settings(table: dict[str, dict[str, Any]]) -> str:
    """One line for the command's output, e.g. ``optimizer nsgd (checkpoint), lr 0.0469 (checkpoint), ...``.

    Examples:
        >>> describe_ttt_settings({"lr": {"value": 0.05, "source": "default"}})
        'lr 0.05 (default)'
    """
    def fmt(v: Any) -> str:
        return f"{v:.4g}" if isinstance(v, float) else str(v)

    return ", ".join(f"{n.replace('_', '-')} {fmt(e['value'])} ({e['source']})" for n, e in table.items())


def write_checkpoint_ttt(checkpoint_dir: str | Path, settings: dict[str, Any]) -> dict[str, Any]:
    """Merge ``settings`` (names of :data:`TTT_SETTINGS`) into a checkpoint directory's ``metadata["ttt"]``.

    Each value must pass the option's own check (:class:`ConfigError` naming it otherwise); ``None`` removes
    a setting. The ``config.json`` is replaced atomically (a crash leaves the old one). Returns the new
    ``ttt`` metadata. The weights are not touched.

    Examples:
        >>> import tempfile
        >>> from t3vf_rl.modules import ReferenceVF, ReferenceVFConfig
        >>> from t3vf_rl.modules.checkpoint import save_checkpoint
        >>> path = save_checkpoint(ReferenceVF(ReferenceVFConfig.tiny()), tempfile.mkdtemp() + "/ckpt")
        >>> write_checkpoint_ttt(path, {"max_updates": 1, "gate_mode": "history"})
        {'max_updates': 1, 'gate_mode': 'history'}
        >>> checkpoint_ttt(str(path))
        {'gate_mode': 'history', 'max_updates': 1}
    """
    from t3vf_rl.modules.checkpoint import CONFIG_NAME

    path = Path(checkpoint_dir) / CONFIG_NAME
    data = json.loads(path.read_text())
    if not isinstance(data, dict):
        raise ConfigError(f"checkpoint: {path} holds no checkpoint config (a JSON object)")
    metadata = data.get("metadata") or {}
    data["metadata"] = metadata
    ttt = dict(metadata.get("ttt") or {})
    for name, value in settings.items():
        if name not in TTT_SETTINGS:
            raise ConfigError(f"{name}: not a test-time setting; expected one of {list(TTT_SETTINGS)}")
        if value is None:
            ttt.pop(name, None)
        elif not _valid(name, value):
            raise ConfigError(f"--{name.replace('_', '-')}: got {value!r}; not a valid value for it")
        else:
            ttt[name] = value
    metadata["ttt"] = ttt
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(data, indent=1) + "\n")
    os.replace(tmp, path)
    return ttt
