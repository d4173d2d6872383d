"""``t3vf-rl reproduce``: re-measure the paper's Table 1, Table 2 and efficiency comparison on the tabletop suite.

* Table 1: both shipped checkpoints (w/ and w/o perturbed training) x {base, T3VF}
  x seven dimensions + Avg, with a Δ row (exact McNemar p per cell);
* Table 2: the Robot dimension with the perturbed-train checkpoint: base, TTT
  (unfiltered), + fixed-threshold filter, + adaptive buffer (= T3VF);
* efficiency: time per episode of base, unfiltered TTT and T3VF as ratios to
  base, from the same interleaved run as Table 2;
* the dynamics table (ours, not the paper's): per checkpoint, base, TTT, T3VF
  and the oracle ceiling (TTT on the expert's action labels,
  :mod:`t3vf_rl.eval.oracle`) on the dynamics shifts' eval set
  (``eval-dynamics``: bias, rotation, latency), with T3VF's share of the
  oracle's gain.

Each checkpoint gets its own resumable run directory under ``--output-dir``;
the tables are written beside them as markdown, JSON and CSV
(``reproduce.md`` collects everything with the command and the run time).
"""

from __future__ import annotations

import dataclasses
import json
import shlex
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from t3vf_rl._fields import choice_field
from t3vf_rl.cli._args import configure_logging, parse_or_code, run_command
from t3vf_rl.cli._builder import ConfigParser, build_config, build_parser
from t3vf_rl.eval.config import ConfigError, EvalConfig, check_choice

PROG = "t3vf-rl reproduce"
TABLES: tuple[str, ...] = ("table1", "table2", "efficiency", "dynamics")
#: Paper setting names of the shipped checkpoints.
SETTINGS: dict[str, str] = {"tabletop-perturbed": "w/ Perturbed Train", "tabletop-clean": "w/o Perturbed Train",
                            "tabletop-meta": "w/ Perturbed Train + ttt-meta",
                            "tabletop-onpolicy": "w/ Perturbed Train + ttt-meta on own rollouts",
                            "tabletop-dynamics": "w/ Perturbed Train + ttt-meta, three rounds of own rollouts"}
#: The dynamics dimensions (``t3vf_rl.envs.dynamics.DYNAMICS_DIMENSIONS``, written out: parsing imports no torch).
DYNAMICS_DIMENSIONS: tuple[str, ...] = ("bias", "rotation", "latency", "gain")
#: Methods of the dynamics table, in its row order.
DYNAMICS_METHODS: tuple[str, ...] = ("base", "ttt", "t3vf", "oracle")
#: TTT fields a sweep's ``best.json`` may set.
HPARAM_FIELDS: tuple[str, ...] = ("lr", "optimizer", "weight_decay", "grad_steps", "group", "reset_policy",
                                  "gate_mode", "rho", "window", "batch_size", "warmup")


@dataclass
class ReproduceConfig(EvalConfig):
    """Re-measure Table 1, Table 2 and the efficiency comparison (every rate with a 95% CI)."""

    checkpoints: tuple[str, ...] = ("tabletop-perturbed", "tabletop-clean")
    """Checkpoints of Table 1 (the paper's w/ and w/o perturbed train settings)."""
    ablation_checkpoint: str = "tabletop-perturbed"
    """Checkpoint of Table 2 and the efficiency comparison."""
    ablation_dimension: str = "robot"
    """Dimension of Table 2 and the efficiency comparison (the paper: Robot)."""
    dynamics_checkpoints: tuple[str, ...] = ("tabletop-dynamics", "tabletop-onpolicy", "tabletop-meta",
                                             "tabletop-perturbed", "tabletop-clean")
    """Checkpoints of the dynamics table (base, TTT, T3VF and the oracle on the dynamics shifts)."""
    dynamics_dimensions: tuple[str, ...] = choice_field(DYNAMICS_DIMENSIONS, DYNAMICS_DIMENSIONS)
    """Dynamics dimensions of the dynamics table."""
    dynamics_episodes: int = 0
    """Episodes per dynamics dimension (0: --episodes)."""
    tables: tuple[str, ...] = choice_field(TABLES, TABLES)
    """Which outputs to produce: table1, table2, efficiency, dynamics (a subset runs only what it needs)."""
    hparams: str = ""
    """JSON of chosen TTT hyperparameters (e.g. benchmarks/sweep_ttt.py's best.json); overrides the options."""
    episodes: int = 0
    """Episodes per dimension (0: the whole eval set, 160 per dimension)."""
    num_envs: int = 8
    """Envs stepped together in one SerialEnv (one adaptation slot each)."""
    output_dir: str = "runs/reproduce-eval"
    """Directory of the per-checkpoint run directories and the tables."""

    def validate(self) -> ReproduceConfig:
        super().validate()
        for t in self.tables:
            check_choice("--tables", t, TABLES)
        if not self.tables:
            raise ConfigError("--tables: needs at least one of " + ", ".join(TABLES))
        if "table1" in self.tables and not self.checkpoints:
            raise ConfigError("--checkpoints: table1 needs at least one checkpoint")
        if "dynamics" in self.tables:
            if not self.dynamics_checkpoints:
                raise ConfigError("--dynamics-checkpoints: the dynamics table needs at least one checkpoint")
            if not self.dynamics_dimensions:
                raise ConfigError("--dynamics-dimensions: the dynamics table needs at least one dimension")
            for d in self.dynamics_dimensions:
                check_choice("--dynamics-dimensions", d, DYNAMICS_DIMENSIONS)
        if self.dynamics_episodes < 0:
            raise ConfigError(f"--dynamics-episodes: got {self.dynamics_episodes}; expected an integer >= 0")
        if self.hparams and not Path(self.hparams).is_file():
            raise ConfigError(f"--hparams: no such file {self.hparams!r}")
        return self


def _apply_hparams(config: ReproduceConfig) -> dict[str, Any]:
    if not config.hparams:
        return {}
    try:
        data = json.loads(Path(config.hparams).read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise ConfigError(f"--hparams: {config.hparams} is not valid JSON ({err})") from None
    chosen = data.get("hparams", data) if isinstance(data, dict) else data
    if not isinstance(chosen, dict):
        raise ConfigError(f"--hparams: {config.hparams} holds a JSON {type(chosen).__name__}; expected an object "
                          f"of TTT fields such as {{\"lr\": 0.05}} (or {{\"hparams\": {{...}}}})")
    unknown = sorted(set(chosen) - set(HPARAM_FIELDS))
    if unknown:
        raise ConfigError(f"--hparams: {config.hparams} sets unknown fields {unknown}; expected {list(HPARAM_FIELDS)}")
    for k, v in chosen.items():
        setattr(config, k, v)
    config.validate()
    return chosen


def _label(checkpoint: str) -> str:
    """The paper's setting name for a shipped checkpoint (or a directory holding one in its path)."""
    for name, label in SETTINGS.items():
        if checkpoint == name or name in Path(checkpoint).parts:
            return label
    return checkpoint


def _run_name(checkpoint: str) -> str:
    """A directory name unique per checkpoint (the whole path, sanitised)."""
    return "".join(c if c.isalnum() or c in "-_." else "_" for c in checkpoint.strip("/")) or "checkpoint"


def plan(config: ReproduceConfig) -> list[tuple[str, tuple[str, ...], bool]]:
    """``(checkpoint, methods, with_ablation_rows)`` per run directory.

    The ablation checkpoint's run also holds ``ttt`` and ``ttt-fixed`` on the
    ablation dimension only, interleaved with base and T3VF, so Table 2 and the
    efficiency ratios come from one run.

    Examples:
        >>> plan(ReproduceConfig(tables=("table2",)))
        [('tabletop-perturbed', ('base', 'ttt', 'ttt-fixed', 't3vf'), True)]
    """
    ablation = bool({"table2", "efficiency"} & set(config.tables))
    ckpts = list(config.checkpoints) if "table1" in config.tables else []
    if ablation and config.ablation_checkpoint not in ckpts:
        ckpts.insert(0, config.ablation_checkpoint)
    out = []
    for ckpt in ckpts:
        if ckpt == config.ablation_checkpoint and ablation:
            methods = ("base", "ttt", "t3vf") if "table2" not in config.tables else ("base", "ttt", "ttt-fixed", "t3vf")
            out.append((ckpt, methods, True))
        else:
            out.append((ckpt, ("base", "t3vf"), False))
    return out


#: ReproduceConfig fields with no option: each table fixes its checkpoints and methods.
EXCLUDED_OPTIONS: tuple[str, ...] = ("methods", "checkpoint")


def parser() -> ConfigParser:
    """The parser of ``t3vf-rl reproduce`` (the fields of :class:`ReproduceConfig` but :data:`EXCLUDED_OPTIONS`)."""
    return build_parser(ReproduceConfig, prog=PROG, exclude=EXCLUDED_OPTIONS)


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``t3vf-rl reproduce``; returns the exit code."""
    argv = list(sys.argv[1:] if argv is None else argv)

    def parse() -> tuple[ReproduceConfig, dict[str, Any]]:
        config = build_config(ReproduceConfig, parser().parse_args(argv))
        return config, _apply_hparams(config)

    parsed = parse_or_code(PROG, parse)
    if isinstance(parsed, int):
        return parsed
    config, chosen = parsed
    configure_logging(config.verbose)
    return run_command(PROG, lambda: _reproduce(config, argv, chosen))


def _reproduce(config: ReproduceConfig, argv: list[str], chosen: dict[str, Any]) -> int:
    out = Path(config.output_dir)
    start = time.perf_counter()
    suite, results = _run_all(config)
    dynamics = _run_dynamics(config) if with_any(config, "dynamics") else {}
    out.mkdir(parents=True, exist_ok=True)  # the runs made it, unless none ran
    elapsed = time.perf_counter() - start
    command = "t3vf-rl reproduce " + " ".join(shlex.quote(a) for a in argv)
    sections = [f"# Reproduction on the {getattr(suite, 'name', config.suite)} suite\n\nCommand: `{command.strip()}`  \n"
                f"Run time of this invocation: {elapsed / 60:.1f} min (resumed runs count only the new part).\n"]
    if chosen:
        sections.append(f"TTT hyperparameters from `{config.hparams}`: `{json.dumps(chosen)}`\n")
    from t3vf_rl.eval.ttt_settings import describe_ttt_settings

    # each checkpoint runs the rule it was trained for unless an option (or --hparams) says otherwise
    sections.append("Test-time settings (source: option, checkpoint metadata or the paper's default):\n\n"
                    + "\n".join(f"- `{c}`: {describe_ttt_settings(r.ttt_settings)}"
                                for c, r in {**results, **dynamics}.items())
                    + "\n")
    payload: dict[str, Any] = {"command": command, "seconds": elapsed, "hparams": chosen,
                               "ttt_settings": {c: r.ttt_settings for c, r in {**results, **dynamics}.items()}}
    for table, write in (("table1", _table1), ("table2", _table2), ("efficiency", _efficiency)):
        if with_any(config, table):
            md, payload[table] = write(config, results, out)
            sections.append(md)
    if dynamics:
        md, payload["dynamics"] = _dynamics(config, dynamics, out)
        sections.append(md)
    (out / "reproduce.md").write_text("\n".join(sections))
    (out / "reproduce.json").write_text(json.dumps(payload, indent=1, default=str))
    print("\n".join(sections))
    print(f"written: {out}/reproduce.md (+ table*.md/json/csv, efficiency.*, per-checkpoint run directories)")
    return 0


def _run_all(config: ReproduceConfig) -> tuple[Any, dict[str, Any]]:
    """Every run of :func:`plan` (resumable): ``(suite, {checkpoint: its evaluation result})``."""
    from t3vf_rl.eval.fit import check_backbone_fits
    from t3vf_rl.eval.runner import load_backbone, load_suite, select_episodes
    from t3vf_rl.eval.session import run_evaluation

    out = Path(config.output_dir)
    suite = load_suite(config.suite)
    for ckpt, _, _ in plan(config):  # every checkpoint fits the suite before the first run starts
        check_backbone_fits(suite, load_backbone(ckpt, config.device), checkpoint=ckpt)
    episodes = select_episodes(suite.episodes(config.split), dimensions=config.dimensions, levels=config.levels,
                               tasks=config.tasks, per_dimension=config.episodes)
    ad = config.ablation_dimension
    # the ablation dimension first: its episodes of every method then run interleaved (efficiency)
    episodes = [e for e in episodes if e.dimension == ad] + [e for e in episodes if e.dimension != ad]
    ablation_eps = [e for e in episodes if e.dimension == ad]
    eval_fields = {f.name for f in dataclasses.fields(EvalConfig)}
    results: dict[str, Any] = {}
    for ckpt, methods, with_ablation in plan(config):
        if with_ablation and not ablation_eps:
            raise ConfigError(f"--ablation-dimension: no {ad!r} episode in the selection")
        values = {k: v for k, v in dataclasses.asdict(config).items() if k in eval_fields}
        values.update(checkpoint=ckpt, methods=methods, output_dir=str(out / _run_name(ckpt)))
        ecfg = EvalConfig(**values).validate()
        in_table1 = "table1" in config.tables and ckpt in config.checkpoints
        eps = episodes if in_table1 else ablation_eps
        per_method = {m: ablation_eps for m in ("ttt", "ttt-fixed")} if with_ablation else None
        print(f"[{PROG}] {ckpt}: {', '.join(methods)} on {len(eps)} episodes -> {ecfg.output_dir}", flush=True)
        results[ckpt] = run_evaluation(ecfg, episodes=eps, method_episodes=per_method)
    return suite, results


def _run_dynamics(config: ReproduceConfig) -> dict[str, Any]:
    """The dynamics table's runs (resumable, ``<output-dir>/dynamics/<checkpoint>``): ``{checkpoint: result}``."""
    from t3vf_rl.eval.session import run_evaluation

    out = Path(config.output_dir) / "dynamics"
    eval_fields = {f.name for f in dataclasses.fields(EvalConfig)}
    results: dict[str, Any] = {}
    for ckpt in config.dynamics_checkpoints:
        values = {k: v for k, v in dataclasses.asdict(config).items() if k in eval_fields}
        # --split eval with dynamics dimensions: the run takes their eval set (eval-dynamics)
        values.update(checkpoint=ckpt, methods=DYNAMICS_METHODS, dimensions=tuple(config.dynamics_dimensions),
                      split="eval", episodes=config.dynamics_episodes or config.episodes,
                      output_dir=str(out / _run_name(ckpt)))
        ecfg = EvalConfig(**values).validate()
        print(f"[{PROG}] dynamics {ckpt}: {', '.join(DYNAMICS_METHODS)} -> {ecfg.output_dir}", flush=True)
        results[ckpt] = run_evaluation(ecfg)
    return results


def _dynamics(config: ReproduceConfig, results: dict[str, Any], out: Path) -> tuple[str, Any]:
    """The dynamics table as ``dynamics.md/json/csv``: ``(markdown, json)``."""
    from t3vf_rl.eval.report import (
        oracle_share,
        rows_to_csv,
        success_table,
        summarize,
        summary_rows,
    )

    blocks, rows, js = [], [], {}
    for ckpt, result in results.items():
        s = summarize(result.records)
        s["t3vf_share_of_oracle"] = oracle_share(s, "t3vf")
        js[ckpt] = s
        share = s["t3vf_share_of_oracle"]
        share_txt = "; ".join(f"{d.capitalize() if d != 'avg' else 'Avg'} {v:.2f}" if v is not None
                              else f"{d.capitalize() if d != 'avg' else 'Avg'} –" for d, v in share.items())
        blocks.append(success_table(s, setting=_label(ckpt))
                      + f"\n\nT3VF's share of the oracle's gain (Δ T3VF / Δ oracle, – where the oracle gains "
                        f"nothing): {share_txt}")
        rows += summary_rows(s, checkpoint=ckpt, setting=_label(ckpt))
    md = ("## Dynamics table: success rate (%) under dynamics shifts (eval-dynamics)\n\n"
          "Base, TTT, T3VF and the oracle ceiling (the same test-time updates on the scripted expert's "
          "action labels: the room an episode's own data gives the adapted group). 95% Wilson intervals in "
          "brackets; Δ in points vs base, p = exact McNemar on the paired episodes.\n\n"
          + "\n\n".join(blocks) + "\n")
    (out / "dynamics.md").write_text(md)
    (out / "dynamics.json").write_text(json.dumps(js, indent=1))
    (out / "dynamics.csv").write_text(rows_to_csv(rows))
    return md, js


def _table1(config: ReproduceConfig, results: dict[str, Any], out: Path) -> tuple[str, Any]:
    """Table 1 (base vs T3VF per checkpoint and dimension) as ``table1.md/json/csv``: ``(markdown, json)``."""
    from t3vf_rl.eval.report import rows_to_csv, success_table, summarize, summary_rows

    blocks, rows, js = [], [], {}
    for ckpt in config.checkpoints:
        recs = [r for r in results[ckpt].records if r["method"] in ("base", "t3vf")]
        s = summarize(recs)
        js[ckpt] = s
        blocks.append(success_table(s, setting=_label(ckpt)))
        rows += summary_rows(s, checkpoint=ckpt, setting=_label(ckpt))
    md = ("## Table 1: success rate (%) by perturbation dimension\n\n"
          "95% Wilson intervals in brackets; Δ = T3VF − base in points, p = exact McNemar on the paired "
          "episodes.\n\n" + "\n\n".join(blocks) + "\n")
    (out / "table1.md").write_text(md)
    (out / "table1.json").write_text(json.dumps(js, indent=1))
    (out / "table1.csv").write_text(rows_to_csv(rows))
    return md, js


def _table2(config: ReproduceConfig, results: dict[str, Any], out: Path) -> tuple[str, Any]:
    """Table 2 (the ablation on one dimension) as ``table2.md/json/csv``: ``(markdown, json)``."""
    from t3vf_rl.eval.report import ablation_table, rows_to_csv

    ad = config.ablation_dimension
    md2, rows2 = ablation_table(results[config.ablation_checkpoint].records, dimension=ad)
    md = (f"## Table 2: ablation on the {ad.capitalize()} dimension ({_label(config.ablation_checkpoint)})\n\n"
          + md2 + "\n")
    (out / "table2.md").write_text(md)
    (out / "table2.json").write_text(json.dumps(rows2, indent=1))
    (out / "table2.csv").write_text(rows_to_csv([
        {"method": r["method"], "ttt": r["ttt"], "var_filter": r["var_filter"],
         "adaptive_buffer": r["adaptive_buffer"], **{f"success_{k}": v for k, v in r["success"].items()},
         "delta_vs_base": (r["delta_vs_base"] or {}).get("delta", ""),
         "p_mcnemar": (r["delta_vs_base"] or {}).get("p_value", "")} for r in rows2]))
    return md, rows2


def _efficiency(config: ReproduceConfig, results: dict[str, Any], out: Path) -> tuple[str, Any]:
    """The time-per-episode ratios as ``efficiency.md/json/csv`` (and a plot): ``(markdown, json)``."""
    from t3vf_rl.eval.report import efficiency, efficiency_table, rows_to_csv

    ad = config.ablation_dimension
    eff = efficiency(results[config.ablation_checkpoint].records, dimension=ad)
    md = (f"## Efficiency: time per episode on the {ad.capitalize()} dimension, interleaved in one run "
          f"({config.num_envs} envs)\n\n" + efficiency_table(eff) + "\n")
    (out / "efficiency.md").write_text(md)
    (out / "efficiency.json").write_text(json.dumps(eff, indent=1))
    (out / "efficiency.csv").write_text(rows_to_csv([{"method": m, **e} for m, e in eff.items()]))
    if config.plots:
        from t3vf_rl.eval.plots import plot_efficiency

        plot_efficiency(eff, out / "efficiency.png")
    return md, eff


def with_any(config: ReproduceConfig, table: str) -> bool:
    return table in config.tables


if __name__ == "__main__":
    raise SystemExit(main())
