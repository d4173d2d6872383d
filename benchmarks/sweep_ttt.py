"""Choose T3VF's test-time hyperparameters on the validation set (never on the reported eval set).

One factor at a time around the paper's defaults (or the full grid with
``--full-grid``): every variant runs T3VF on the same validation episodes, the
base policy runs them once (its results do not depend on the TTT settings),
and each variant is scored by its paired success difference to base (exact
McNemar p reported). The best variant is written to ``best.json``, which
``t3vf-rl reproduce --hparams <out>/best.json`` (or the matching
``t3vf-rl eval`` options) then applies to the eval set.

Usage::

    python benchmarks/sweep_ttt.py --checkpoint tabletop-perturbed --episodes 8 --out runs/sweep
    python benchmarks/sweep_ttt.py --checkpoint tabletop-meta --around checkpoint --out runs/sweep-meta

``--around checkpoint`` centres the sweep on the test-time rule a ``ttt-meta``
checkpoint was trained for (its metadata ``"ttt"``: optimizer, lr, B, steps,
group), tries lr x{1/4, 1/2, 2} around it, and adds the paper's Adam lr 5e-2 as
one more variant; ``--around '{"optimizer": "sgd", "lr": 900}'`` gives the centre
by hand.
"""

from __future__ import annotations

import argparse
import itertools
import json
import time
from pathlib import Path

import torch

from t3vf_rl.eval.config import EvalConfig
from t3vf_rl.eval.runner import load_backbone, load_suite, select_episodes
from t3vf_rl.eval.session import run_evaluation
from t3vf_rl.eval.stats import paired_test, rate

#: The paper's defaults and the values tried for each factor.
DEFAULTS = {"optimizer": "adam", "lr": 5e-2, "grad_steps": 1, "gate_mode": "rolling", "reset_policy": "episode",
            "group": "image_queries", "window": 10, "batch_size": 4}
GRID = {"lr": [1e-2, 5e-2, 2e-1, 5e-1], "grad_steps": [1, 3], "gate_mode": ["rolling", "history"],
        "reset_policy": ["episode", "never"],
        "group": ["image_queries", "query_norm", "query_lora", "encoder_norm"],
        # short episodes: a smaller |V| starts gating (and updating) earlier, a smaller B updates more often
        "window": [4, 10], "batch_size": [2, 4]}


def centre(spec: str, checkpoint: str) -> dict:
    """The sweep's centre: the paper's defaults, or a checkpoint's trained-for rule (``--around``)."""
    if not spec:
        return {}
    if spec == "checkpoint":
        from t3vf_rl.modules.checkpoint import CONFIG_NAME, resolve_checkpoint

        payload = json.loads((resolve_checkpoint(checkpoint) / CONFIG_NAME).read_text())
        ttt = payload.get("metadata", {}).get("ttt")
        if not ttt:
            raise SystemExit(f"--around checkpoint: {checkpoint} has no 'ttt' metadata (not a ttt-meta run)")
        return {k: ttt[k] for k in ("optimizer", "lr", "batch_size", "grad_steps", "group") if k in ttt}
    return json.loads(spec)


def variants(full: bool) -> list[dict]:
    if full:
        names = list(GRID)
        return [dict(zip(names, values, strict=True)) for values in itertools.product(*GRID.values())]
    out = [dict(DEFAULTS)]
    for name, values in GRID.items():
        out += [{**DEFAULTS, name: v} for v in values if v != DEFAULTS[name]]
    return out


def _name(v: dict) -> str:
    changed = [f"{k}={v[k]}" for k in v if v[k] != DEFAULTS.get(k)]
    return "_".join(changed) or "defaults"


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--checkpoint", default="tabletop-perturbed")
    p.add_argument("--suite", default="tabletop")
    p.add_argument("--split", default="validation-perturbed", help="validation split (not the eval set)")
    p.add_argument("--episodes", type=int, default=8, help="episodes per dimension")
    p.add_argument("--dimensions", nargs="*", default=[])
    p.add_argument("--num-envs", type=int, default=8)
    p.add_argument("--full-grid", action="store_true")
    p.add_argument("--out", default="runs/sweep")
    p.add_argument("--around", default="", help="'checkpoint' or a JSON object: centre of the sweep")
    p.add_argument("--factors", nargs="*", default=[], help="only vary these factors (default: all)")
    args = p.parse_args(argv)
    around = centre(args.around, args.checkpoint)
    if around:
        DEFAULTS.update(around)
        lr = DEFAULTS["lr"]
        GRID["lr"] = [lr / 4, lr / 2, lr, 2 * lr]
    if args.factors:
        for name in list(GRID):
            if name not in args.factors:
                GRID.pop(name)
    torch.set_num_threads(1)
    if args.split.startswith("eval"):
        p.error(f"--split {args.split!r} is the reported set; choose hyperparameters on a validation split")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    suite = load_suite(args.suite)
    eps = select_episodes(suite.episodes(args.split), dimensions=args.dimensions, per_dimension=args.episodes)
    backbone = load_backbone(args.checkpoint)
    common = dict(checkpoint=args.checkpoint, suite=args.suite, split=args.split, num_envs=args.num_envs,
                  videos=0, plots=False, progress=True)
    start = time.perf_counter()
    base = run_evaluation(EvalConfig(methods=("base",), output_dir=str(out / "base"), **common).validate(),
                          episodes=eps, backbone=backbone)
    base_s = {r["key"]: r["success"] for r in base.records}
    rows = []
    todo = variants(args.full_grid)
    if around and DEFAULTS["optimizer"] != "adam":  # the paper's rule on the same checkpoint
        todo.append({**DEFAULTS, "optimizer": "adam", "lr": 5e-2})
    for v in todo:
        cfg = EvalConfig(methods=("t3vf",), output_dir=str(out / _name(v)), **common, **v).validate()
        res = run_evaluation(cfg, episodes=eps, backbone=backbone)
        s = {r["key"]: r["success"] for r in res.records}
        t = paired_test(base_s, s)
        n_upd = sum(r["updates"] for r in res.records) / max(len(res.records), 1)
        rows.append({"hparams": v, "success": rate(s.values()).to_dict(), "delta": t.delta, "p_value": t.p_value,
                     "only_base": t.only_a, "only_t3vf": t.only_b, "updates_per_episode": n_upd})
        print(f"{_name(v)}: {100 * rows[-1]['success']['rate']:.1f}% (Δ {100 * t.delta:+.1f}, p={t.p_value:.2g})",
              flush=True)
    # best Δ; ties go to the variant closest to the paper's defaults (fewest changed factors)
    best = max(rows, key=lambda r: (r["delta"], -sum(r["hparams"][k] != DEFAULTS[k] for k in DEFAULTS)))
    b = rate(base_s.values())
    lines = [f"# T3VF hyperparameter sweep on `{args.split}` ({len(eps)} episodes, checkpoint `{args.checkpoint}`)\n",
             f"Base: {100 * b.rate:.1f}% [{100 * b.low:.1f}, {100 * b.high:.1f}]. "
             f"Run time {(time.perf_counter() - start) / 60:.1f} min.\n",
             "| " + " | ".join(DEFAULTS) + " | T3VF success | Δ vs base | p (McNemar) | updates / ep |",
             "|" + "---|" * (len(DEFAULTS) + 4)]
    for r in rows:
        mark = " **(chosen)**" if r is best else ""
        s = r["success"]
        lines.append("| " + " | ".join(str(r["hparams"][k]) for k in DEFAULTS)
                     + f" | {100 * s['rate']:.1f} [{100 * s['low']:.1f}, {100 * s['high']:.1f}]{mark}"
                     + f" | {100 * r['delta']:+.1f} | {r['p_value']:.2g} | {r['updates_per_episode']:.1f} |")
    text = "\n".join(lines) + "\n"
    (out / "sweep.md").write_text(text)
    (out / "sweep.json").write_text(json.dumps({"base": b.to_dict(), "rows": rows}, indent=1))
    (out / "best.json").write_text(json.dumps({"hparams": best["hparams"], "selected_on": args.split,
                                               "episodes": len(eps), "delta": best["delta"]}, indent=1))
    print(text)
    print(f"chosen: {best['hparams']} -> {out / 'best.json'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
