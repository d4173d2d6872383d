"""Render a shipped checkpoint's ``MODEL_CARD.md`` from the run's measured JSON reports.

``t3vf-rl model-card NAME RUN_DIR BENCHMARK_JSON [WALL_TIME_JSON]`` (:func:`install`) copies
the final model, training config and dataset meta of ``RUN_DIR`` into
``t3vf_rl/checkpoints/NAME/`` and writes the card: data, steps, wall time and
the success table, every number read from the files (nothing typed by hand).
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path
from typing import Any

from t3vf_rl.modules.checkpoint import PACKAGED_DIR
from t3vf_rl.train.config import TrainConfig

__all__ = ["render_card", "install"]

_DESCRIPTIONS = {
    "tabletop-clean": (
        "Trained on clean demonstrations only: the paper's *w/o perturbed train* setting. "
        "Every perturbation at evaluation is out of distribution."
    ),
    "tabletop-perturbed": (
        "Trained on demonstrations where 75% of each task's episodes carry one perturbation from the "
        "*train* pools of the seven dimensions (levels 1-5) and 25% are clean: the paper's "
        "*w/ perturbed train* setting. Evaluation uses the disjoint *eval* pools."
    ),
    "tabletop-meta": (
        "`tabletop-perturbed` fine-tuned on the same perturbed demonstrations with the "
        "test-time-training-aware objective (`t3vf-rl train --objective ttt-meta`, docs/training.md "
        "section 3b): an inner image-loss step on the image queries q from early pairs of an episode, "
        "then behaviour cloning and L_img on its later steps with the adapted q, back-propagated "
        "through the inner step (second order), plus the plain loss at the unadapted q; an oracle "
        "branch (the same step on the expert's action loss, then BC later) and a gradient-alignment "
        "term (1 - cos of grad_q L_img and grad_q L_act) make the image-loss step move q the way the "
        "actions need. L_img is weighted toward the pixels that change (change_weight 2)."
    ),
    "tabletop-onpolicy": (
        "`tabletop-meta` meta-trained on its own mistakes (issue 17): the ttt-meta objective on "
        "DAgger-style rollouts of `tabletop-meta` itself under the train pools of the dynamics shifts "
        "(bias, rotation, latency, weighted x2) and the seven visual dimensions, labelled by the "
        "shift-aware scripted expert. The inner image-loss step on q sees the policy's own early pairs, "
        "where an uncompensated action meets the shift; the outer loss is behaviour cloning of the "
        "expert's labels on the policy's later states with the adapted q. The plain-loss batches come "
        "from expert demonstrations of the seven visual dimensions, so it stays a general model."
    ),
    "tabletop-dynamics": (
        "`tabletop-onpolicy` after two more rounds on its own mistakes (issue 17, docs/adaptation.md "
        "sections 9-11): each round collects DAgger-style rollouts of the previous round's model under the "
        "train pools (round 2: rotation x3, bias and latency x2; round 3: gain x3, rotation and latency x2; "
        "beside bias and the seven visual dimensions), labelled by the shift-aware expert, and meta-trains "
        "one update of three inner nsgd steps on the policy's early pairs. It carries the test-time "
        "schedule chosen for it on validation (below): one update per episode, q within the region its "
        "training covered, only when the first pairs surprise it and the first frame looks clean (an "
        "actuation shift, not a visual one). `--paper-schedule` runs the paper's instead. Its test-time results "
        "held out (T3VF against base, the oracle beside) are in docs/adaptation.md sections 10-11."
    ),
}


def _pct(x: float) -> str:
    return f"{100 * x:.1f}"


def _wall_line(meta: dict[str, Any], wall: dict[str, Any] | None) -> str:
    """The reproduction script's own end-to-end measure when it wrote one (every dataset collected).

    Examples:
        >>> _wall_line({"wall_time_s": 60}, {"collect_s": 180, "train_and_eval_s": 1200, "total_s": 1380})[:57]
        '; the one-command reproduction end to end 23.0 min (every'
        >>> _wall_line({"wall_time_s": 60}, {"train_and_eval_s": 1200})
        '; collection + training + final evaluation 21.0 min'
    """
    if not wall:
        return ""
    if "total_s" in wall and "collect_s" in wall:
        source = wall.get("source", "`wall_time.json` of the script")
        return (f"; the one-command reproduction end to end {wall['total_s'] / 60:.1f} min (every collection "
                f"{wall['collect_s'] / 60:.1f} min, training + final evaluation {wall['train_and_eval_s'] / 60:.1f} "
                f"min, {source})")
    return f"; collection + training + final evaluation {(meta['wall_time_s'] + wall['train_and_eval_s']) / 60:.1f} min"


def _schedule_line(summary: dict[str, Any], ttt: dict[str, Any] | None) -> list[str]:
    """The test-time schedule a checkpoint carries beyond the rule it was trained for (``t3vf-rl set-ttt``).

    Examples:
        >>> _schedule_line({"ttt": {"lr": 0.05}}, {"lr": 0.05, "max_updates": 1, "gate_mode": "history"})[0][-48:]
        'schedule: `--max-updates 1 --gate-mode history`.'
    """
    rule = summary.get("ttt") or {}
    extra = {k: v for k, v in (ttt or {}).items() if k not in rule}
    if not extra:
        return []
    flags = " ".join(f"--{k.replace('_', '-')} {v}" for k, v in extra.items())
    return [f"- The checkpoint's `ttt` metadata also carries the test-time schedule: `{flags}`."]


def render_card(name: str, summary: dict[str, Any], bench: dict[str, Any], meta: dict[str, Any],
                train_cfg: dict[str, Any], wall: dict[str, Any] | None, command: str,
                ttt: dict[str, Any] | None = None) -> str:
    """The markdown of the model card (``train_cfg``: a ``train_config.json``, flat ``meta_*`` or nested;
    ``ttt``: the installed config's ``metadata["ttt"]``)."""
    meta_cfg = TrainConfig.from_dict(train_cfg).meta
    lines = [
        f"# `{name}`",
        "",
        _DESCRIPTIONS.get(name, ""),
        "",
        "Reference VF-VLA (`ReferenceVF`, default config: ~1.9 M parameters, foresight bottleneck, "
        "flow-matching action chunks of 4, foresight gap n = 4) behaviour-cloned with "
        f"L_img + λ L_act (λ = {train_cfg['action_weight']}, image weight {train_cfg['image_weight']}).",
        "",
        "```python",
        "from t3vf_rl.modules.checkpoint import load_checkpoint",
        f'model = load_checkpoint("{name}")',
        "```",
        "",
        "## Data",
        "",
        *_data_lines(meta, summary, train_cfg),
        "",
        "## Training",
        "",
        f"- {summary['steps']} AdamW steps (target {summary['target_steps']}), batch {train_cfg['batch_size']}, "
        f"peak lr {train_cfg['lr']}, {train_cfg['warmup_steps']} warmup steps then cosine to "
        f"{train_cfg['min_lr_ratio']}x, weight decay {train_cfg['weight_decay']}, seed {train_cfg['seed']}.",
        f"- Wall time on the shared 2-core CPU machine (other jobs running beside it): collection "
        f"{meta['wall_time_s'] / 60:.1f} min, training {summary['train_wall_s'] / 60:.1f} min"
        + _wall_line(meta, wall)
        + f"; mean step time {summary['train_wall_s'] / max(1, summary['steps']):.2f} s with the load of the other jobs.",
        *(
            [
                f"- Objective `ttt-meta` from `{train_cfg['init_checkpoint']}`: inner rule "
                f"`{summary['ttt']['optimizer']}`, learned step alpha = {summary['ttt']['lr']:.4f}, "
                f"{meta_cfg.episodes} episodes x {meta_cfg.inner_pairs} inner pairs / "
                f"{meta_cfg.outer_steps} outer steps per meta-batch, plain batch "
                f"{train_cfg['batch_size']}. Test-time rule it was trained for: "
                f"`--optimizer {summary['ttt']['optimizer']} --lr {summary['ttt']['lr']:.4f} "
                f"--batch-size {summary['ttt']['batch_size']} --group {summary['ttt']['group']}`.",
            ]
            if train_cfg.get("objective") == "ttt-meta" and "ttt" in summary
            else []
        ),
        *_schedule_line(summary, ttt),
        f"- Reproduce: `{command}` (config in `train_config.json`, dataset meta in `dataset_meta.json`).",
        "",
    ]
    return "\n".join([*lines, *_results_lines(name, summary, bench)])


def _policy_name(policy: str) -> str:
    """A packaged name as is, a run's ``.../model`` directory by its path (its last part says nothing).

    Examples:
        >>> _policy_name("tabletop-meta"), _policy_name("runs/r2/run3/model")
        ('tabletop-meta', 'runs/r2/run3/model')
    """
    p = Path(str(policy))
    return str(p) if p.name == "model" else p.name


def _data_lines(meta: dict[str, Any], summary: dict[str, Any], train_cfg: dict[str, Any]) -> list[str]:
    """The card's data section: expert demonstrations, or on-policy rollouts (``collect --policy``)."""
    cfg = meta["config"]
    held = f"Held out for the foresight report: {summary['held_out_episodes']} episodes."
    if cfg.get("kind") == "onpolicy":
        dims = ", ".join(dict.fromkeys(cfg["dimensions"]))
        return [
            f"- {meta['num_episodes']} on-policy episodes ({meta['num_transitions']} transitions, failed ones "
            f"kept) of `{_policy_name(cfg['policy'])}`: 8 tasks x {cfg['episodes_per_task']} episodes, "
            f"pool `{cfg['pool']}`, dimensions drawn from [{dims}] (the list "
            f"`{' '.join(cfg['dimensions'])}`, so repeated ones are weighted), clean fraction "
            f"{cfg['clean_fraction']}. The executed action is the policy's (K-sample mean), or with "
            f"probability beta = {cfg['beta']} the expert's; the label is the shift-aware scripted expert's "
            "action on the state reached.",
            f"- Plain-loss batches: `{train_cfg.get('base_dataset') or train_cfg['dataset']}` (expert "
            "demonstrations, `t3vf-rl collect --pool train`).",
            f"- Seeds from the training ranges, disjoint from every validation and evaluation set. {held}",
        ]
    return [
        f"- {meta['num_episodes']} successful scripted-expert episodes ({meta['num_transitions']} transitions), "
        f"{meta['num_dropped']} failed expert episodes dropped; 8 tasks x "
        f"{cfg['episodes_per_task']} episodes, pool `{cfg['pool']}`"
        + (f", clean fraction {cfg['clean_fraction']}" if cfg["pool"] == "train" else "")
        + ".",
        f"- DART-style noise: {int(100 * cfg['noise_fraction'])}% of episodes executed with "
        f"xyz action noise std {cfg['noise_std']} (labels: the clean expert action).",
        "- Seeds from the training ranges (clean 100000+, perturbed 200000+), disjoint from every "
        f"evaluation set. {held}",
    ]


def _results_lines(name: str, summary: dict[str, Any], bench: dict[str, Any]) -> list[str]:
    """The card's results (success tables, held-out foresight) and limitations."""
    lvl_key = next((k for k in bench if k.startswith("level") and not k.endswith("_s")), None)
    lines = [
        "## Results",
        "",
        f"Base policy (no TTT), `{bench['mode']}` mode: mean of K = 5 sampled chunks, first step executed, "
        "re-planned every step. Command: "
        f"`t3vf-rl evaluate-checkpoint {name}` (sets `clean` and `eval` at level 3 of "
        "`t3vf_rl.envs.get_episode_set`).",
        "",
        "| set | episodes | success % |",
        "| --- | ---: | ---: |",
        f"| clean (in distribution) | {bench['clean']['episodes']} | {_pct(bench['clean']['success_rate'])} |",
    ]
    if lvl_key:
        ood = bench[lvl_key]
        for dim, rate in ood["by_dimension"].items():
            n = ood["episodes"] // max(1, len(ood["by_dimension"]))
            lines.append(f"| {dim} ({lvl_key.replace('level', 'level ')}) | {n} | {_pct(rate)} |")
        lines.append(f"| **7-dim average, level {lvl_key[5:]}** | {ood['episodes']} | **{_pct(bench['seven_dim_average'])}** |")
    lines += ["", "Clean success per task:", "", "| task | success % |", "| --- | ---: |"]
    lines += [f"| {t} | {_pct(r)} |" for t, r in bench["clean"]["by_task"].items()]
    fs = bench.get("held_out_foresight") or summary.get("held_out_foresight")
    if fs:
        lines += [
            "",
            "Foresight on held-out episodes (per-pixel MSE in [0, 1] units, exact o_{t+4} targets, "
            f"{fs['rows']} pairs): model **{fs['image_mse']:.5f}** vs copy-the-current-frame baseline "
            f"{fs['copy_baseline_mse']:.5f} (ratio {fs['ratio']:.2f}).",
        ]
    lines += [
        "",
        "## Limitations",
        "",
        f"A CPU-sized model trained for {summary['train_wall_s'] / 60:.0f} minutes on one simulated tabletop "
        "suite; numbers are from one training seed and one evaluation seed (32 episodes per dimension "
        "at level 3: a 95% interval is about +-15 points per dimension, +-6 points on the average).",
        "",
    ]
    return lines


def install(name: str, run_dir: str, bench_json: str, wall_json: str | None = None) -> Path:
    """Copy the run's final model into ``t3vf_rl/checkpoints/<name>/`` and write its card."""
    run = Path(run_dir)
    dest = PACKAGED_DIR / name
    dest.mkdir(parents=True, exist_ok=True)
    for f in ("model.safetensors", "config.json"):
        shutil.copy(run / "model" / f, dest / f)
    shutil.copy(run / "train_config.json", dest / "train_config.json")
    summary = json.loads((run / "summary.json").read_text())
    train_cfg = json.loads((run / "train_config.json").read_text())
    meta = json.loads((Path(train_cfg["dataset"]) / "meta.json").read_text())
    (dest / "dataset_meta.json").write_text(json.dumps(meta, indent=2) + "\n")
    bench = json.loads(Path(bench_json).read_text())
    shutil.copy(bench_json, dest / "benchmark.json")
    wall = json.loads(Path(wall_json).read_text()) if wall_json else None
    command = f"scripts/reproduce_checkpoint.sh {name}"
    ttt = (json.loads((dest / "config.json").read_text()).get("metadata") or {}).get("ttt")
    (dest / "MODEL_CARD.md").write_text(render_card(name, summary, bench, meta, train_cfg, wall, command, ttt))
    return dest

