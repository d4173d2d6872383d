"""GPU check (issue 19): the shipped checkpoints on a device against the CPU, timings, host syncs, Ray.

One command, under 5 minutes on one GPU; every stage writes a row with a
``status`` (``ok``, ``fail`` or ``skipped``) and its figures; the exit code is 1
when any row failed.

* **actions** (per shipped checkpoint): the executed (K-sample mean) action and
  the K samples of a fixed batch of 8 inputs, with the same action noise, on
  ``--device`` and on the CPU: max abs difference <= ``--tolerance`` (1e-4).
* **eval** (per shipped checkpoint): ``t3vf-rl eval``'s pipeline
  (:func:`~t3vf_rl.eval.session.run_evaluation`), base and t3vf, on a fixed set
  of ``--episodes`` clean episodes, once with ``device="cpu"`` and once on
  ``--device``: the same success on every (method, episode).
* **timings**: one act-time policy forward (K samples, no grad) and one TTT
  update (every slot ready with B pairs: ``trainer.update()``) at batch
  (= envs = slots) 8/32/128, medians of ``--repeats`` runs, with
  ``torch.cuda.synchronize`` around each timed region.
* **syncs**: the TTT loop's per-step work (the seeded policy's forward,
  ``trainer.observe``, ``trainer.update``; what :func:`~t3vf_rl.ttt.loop.run_ttt`
  does per step, on tensors already on the device) for ``--sync-steps`` steps
  under ``torch.cuda.set_sync_debug_mode("warn")``: every host sync is counted
  and attributed to the first frame of this library that caused it; the row
  fails above ``--sync-budget`` syncs per step (0: the issue's bar). On the CPU
  the steps run but there is nothing to count (the debug mode covers CUDA only).
* **ray**: the eval stage's first checkpoint on ``--backend ray``, one worker
  reserving ``--gpus-per-worker`` GPUs (its model then on ``cuda``): the same
  successes as the local CPU run. Skipped when ray is not installed.

``--dry-run`` runs every stage on the CPU against the CPU (the same code path,
tiny sizes: 2 episodes, batch 8 only, 2 repeats): the tolerances are trivially
met, but every stage executes; CI runs it (``tests/test_gpu_check.py``).

Usage::

    python benchmarks/gpu_check.py --out gpu_check.json          # on cuda
    python benchmarks/gpu_check.py --dry-run --out /tmp/dry.json  # CPU only
"""

from __future__ import annotations

import argparse
import contextlib
import importlib.util
import json
import logging
import statistics
import sys
import tempfile
import time
import traceback
import warnings
from collections import Counter
from collections.abc import Callable, Iterator
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import InteractionType, set_interaction_type

from t3vf_rl import keys as K
from t3vf_rl.modules.checkpoint import PACKAGED_DIR, load_checkpoint
from t3vf_rl.tokenizer import ByteTokenizer

STAGES: tuple[str, ...] = ("actions", "eval", "timings", "syncs", "ray")
OK, FAIL, SKIPPED = "ok", "fail", "skipped"
#: The methods of the eval stage (an adapting one, so the TTT update runs on the device too).
EVAL_METHODS: tuple[str, ...] = ("base", "t3vf")


@dataclass
class Plan:
    """What one run checks (``--dry-run`` shrinks it)."""

    device: str = "cuda"
    checkpoints: tuple[str, ...] = ()
    episodes: int = 8
    batches: tuple[int, ...] = (8, 32, 128)
    repeats: int = 20
    sync_steps: int = 8
    sync_budget: int = 0
    tolerance: float = 1e-4
    gpus_per_worker: float = 1.0
    timing_checkpoint: str = "tabletop-perturbed"


@dataclass
class Row:
    """One checked item: a stage on one subject (checkpoint, batch, ...)."""

    stage: str
    subject: str
    status: str
    note: str = ""
    figures: dict[str, Any] = field(default_factory=dict)


def shipped_checkpoints() -> tuple[str, ...]:
    """The packaged checkpoint names (``t3vf_rl/checkpoints/*``), sorted."""
    return tuple(sorted(p.name for p in PACKAGED_DIR.iterdir() if (p / "config.json").is_file()))


def _sync(device: str) -> Callable[[], None]:
    if torch.device(device).type == "cuda":
        return torch.cuda.synchronize
    return lambda: None


def _median_ms(fn: Callable[[], object], repeats: int, sync: Callable[[], None],
               setup: Callable[[], object] | None = None, warmup: int = 2) -> float:
    """Median wall ms of ``fn()`` (``setup()`` before each run, untimed), the device synchronized around it."""
    for _ in range(warmup):
        if setup is not None:
            setup()
        fn()
    times = []
    for _ in range(repeats):
        if setup is not None:
            setup()
        sync()
        start = time.perf_counter()
        fn()
        sync()
        times.append(time.perf_counter() - start)
    return 1e3 * statistics.median(times)


def load(name: str, device: str, num_slots: int) -> torch.nn.Module:
    """A shipped checkpoint in eval mode on ``device`` with ``num_slots`` adaptation slots."""
    model = load_checkpoint(name, map_location=device).to(device).eval()
    model.set_num_slots(num_slots)
    return model


def make_inputs(model: torch.nn.Module, n: int, device: str, seed: int = 0) -> TensorDict:
    """A fixed batch of ``n`` observations, made on the CPU (the same values for every device), with its
    action noise, episode ids and step counters (what the env and :class:`EpisodeNoise` provide)."""
    from t3vf_rl.eval.seeding import hash_normal, noise_dim

    c = model.config
    g = torch.Generator().manual_seed(seed)
    s = c.image_size
    k, flat = noise_dim(model)
    ids = torch.arange(n)
    td = TensorDict(
        {
            K.IMAGE_KEY: torch.randint(0, 256, (n, 3, s, s), dtype=torch.uint8, generator=g),
            K.STATE_KEY: torch.randn(n, c.state_dim, generator=g),
            K.INSTRUCTION_TOKENS_KEY: ByteTokenizer(c.max_instruction_length)(
                ["put the red block on the plate"] * n),
            K.SLOT_KEY: ids % model.num_slots,
            K.EPISODE_ID_KEY: torch.zeros(n, 1, dtype=torch.long),
            "step_count": torch.zeros(n, 1, dtype=torch.long),
            K.ACTION_NOISE_KEY: hash_normal(ids + 1000 * seed, torch.zeros(n, dtype=torch.long),
                                            k * flat).reshape(n, k, flat),
        },
        batch_size=[n],
    )
    return td.to(device)


def _act(policy: torch.nn.Module, td: TensorDictBase) -> TensorDictBase:
    with torch.no_grad(), set_interaction_type(InteractionType.RANDOM):
        return policy(td.clone(False))


def check_actions(plan: Plan, name: str) -> Row:
    """Stage (a), actions: the same inputs and noise on the device and on the CPU."""
    from t3vf_rl.ttt.recipe import make_policy

    n = 8
    out = {}
    for dev in ("cpu", plan.device):
        model = load(name, dev, n)
        acted = _act(make_policy(model), make_inputs(model, n, dev))
        out[dev] = acted.select(K.ACTION_KEY, K.ACTION_SAMPLES_KEY).to("cpu")
    ref, got = out["cpu"], out[plan.device]
    diff = {str(key[-1] if isinstance(key, tuple) else key): float((ref[key] - got[key]).abs().max())
            for key in (K.ACTION_KEY, K.ACTION_SAMPLES_KEY)}
    worst = max(diff.values())
    ok = worst <= plan.tolerance
    return Row("actions", name, OK if ok else FAIL,
               f"max abs diff {plan.device} vs cpu {worst:.2e} (tolerance {plan.tolerance:g})",
               {"max_abs_diff": diff, "batch": n})


def eval_episodes(count: int) -> list:
    """``count`` clean tabletop episodes spread over the tasks (a fixed set)."""
    from t3vf_rl.eval.runner import load_suite, select_episodes

    pool = select_episodes(load_suite("tabletop").episodes("clean"), per_dimension=0)
    step = max(1, len(pool) // count)
    return pool[::step][:count]


def run_eval(name: str, episodes: list, work: Path, tag: str, **options: Any) -> dict[tuple[str, str], bool]:
    """``t3vf-rl eval`` on ``episodes`` (base, t3vf) through :func:`run_evaluation`: success per (method, key)."""
    from t3vf_rl.eval.config import EvalConfig
    from t3vf_rl.eval.session import run_evaluation

    options.setdefault("num_envs", min(8, len(episodes)))
    cfg = EvalConfig(checkpoint=name, methods=EVAL_METHODS, videos=0, plots=False, progress=False,
                     output_dir=str(work / f"{name}-{tag}"), **options).validate()
    res = run_evaluation(cfg, episodes=episodes)
    return {(r["method"], r["key"]): bool(r["success"]) for r in res.records}


def compare_successes(stage: str, subject: str, ref: dict, got: dict, what: str) -> Row:
    """A row: the same success on every (method, episode) of ``ref`` and ``got``."""
    differ = sorted(f"{m} {k}" for m, k in ref if got.get((m, k)) != ref[(m, k)])
    counts = {side: {m: sum(v for (mm, _), v in res.items() if mm == m) for m in EVAL_METHODS}
              for side, res in (("cpu", ref), (what, got))}
    ok = not differ and set(ref) == set(got)
    note = f"successes {counts[what]} vs cpu {counts['cpu']}"
    if differ:
        note += f"; differ on {len(differ)}: {', '.join(differ[:4])}"
    return Row(stage, subject, OK if ok else FAIL, note,
               {"episodes": len(ref) // len(EVAL_METHODS), "successes": counts, "differ": differ})


def _trainer(model: torch.nn.Module, name: str):
    """The eval's TTT trainer for ``name`` (its checkpoint's test-time settings, else the paper's)."""
    from t3vf_rl.eval.config import EvalConfig
    from t3vf_rl.eval.oracle import ttt_config_of
    from t3vf_rl.eval.ttt_settings import resolve_ttt_settings
    from t3vf_rl.ttt.trainer import TTTTrainer

    cfg = EvalConfig(checkpoint=name)
    resolve_ttt_settings(cfg)
    model.prepare_group(cfg.group)
    return TTTTrainer(model, ttt_config_of(cfg))


def make_pairs(model: torch.nn.Module, acted: TensorDictBase, target: torch.Tensor) -> TensorDict:
    """Pairs as :class:`~t3vf_rl.transforms.DelayedPairing` writes them: stored inputs, target, valid, age."""
    from t3vf_rl.modules.contract import pairing_keys

    n = acted.shape[0]
    return TensorDict({"inputs": acted.select(*pairing_keys(model)), "target_image": target,
                       "valid": torch.ones(n, dtype=torch.bool, device=target.device),
                       "age": torch.full((n,), 4, dtype=torch.long, device=target.device)},
                      batch_size=[n], device=target.device)


def check_timings(plan: Plan, n: int) -> Row:
    """Stage (b): the act-time forward and one TTT update (every slot ready) at batch ``n``.

    A failing update still reports the forward's time (the row fails, naming the error).
    """
    from t3vf_rl.ttt.recipe import make_policy

    sync = _sync(plan.device)
    model = load(plan.timing_checkpoint, plan.device, n)
    trainer = _trainer(model, plan.timing_checkpoint)
    policy = make_policy(model)
    td = make_inputs(model, n, plan.device)
    figures: dict[str, Any] = {"batch": n, "checkpoint": plan.timing_checkpoint,
                               "pairs_per_slot": trainer.config.batch_size}
    figures["forward_ms"] = _median_ms(lambda: _act(policy, td), plan.repeats, sync)
    note = f"forward {figures['forward_ms']:.2f} ms"
    pairs = make_pairs(model, _act(policy, td), make_inputs(model, n, plan.device, seed=1)[K.IMAGE_KEY])

    def fill() -> None:  # B pairs in every slot: the next update adapts all n slots
        for _ in range(trainer.config.batch_size):
            trainer.observe(pairs)

    updated: list[int] = []
    try:
        figures["update_ms"] = _median_ms(lambda: updated.append(trainer.update().slots.numel()),
                                          plan.repeats, sync, setup=fill)
    except Exception as err:  # noqa: BLE001 - reported in the row
        return Row("timings", f"batch {n}", FAIL, f"{note}; update failed: {_error_text(err)}", figures)
    ok = all(u == n for u in updated)
    if not ok:
        figures["slots_updated"] = sorted(set(updated))
    return Row("timings", f"batch {n}", OK if ok else FAIL,
               f"{note}, update {figures['update_ms']:.2f} ms ({n} slots x B={trainer.config.batch_size} pairs)",
               figures)


class SyncLog:
    """Host syncs reported by ``torch.cuda.set_sync_debug_mode("warn")``, each with its library frame.

    ``"warn"`` rather than ``"error"``: every sync of a step is counted (an error would stop at the
    first); :attr:`sites` lists them in order, so ``sites[0]`` is what ``"error"`` would have raised at.
    """

    def __init__(self) -> None:
        self.sites: list[str] = []
        self._phase = ""

    @contextlib.contextmanager
    def phase(self, counts: dict[str, int], name: str) -> Iterator[None]:
        """Count the syncs inside into ``counts[name]``; their sites are prefixed with ``[name]``."""
        before, self._phase = len(self.sites), name
        try:
            yield
        finally:
            counts[name] = len(self.sites) - before
            self._phase = ""

    @staticmethod
    def site() -> str:
        """The innermost frame of this library (or this script) that led to the warning, and the innermost frame."""
        stack = [f for f in traceback.extract_stack()
                 if Path(f.filename).name != "warnings.py" and f.name not in ("hook", "site")]
        ours = [f for f in stack if "t3vf_rl" in f.filename or f.filename == __file__]
        inner = stack[-1] if stack else None
        where = ours[-1] if ours else inner
        if where is None:
            return "?"
        text = f"{Path(where.filename).name}:{where.lineno} {where.line}"
        if inner is not None and inner is not where:
            text += f" (in {Path(inner.filename).name}:{inner.lineno})"
        return text

    @contextlib.contextmanager
    def record(self) -> Iterator[None]:
        """Count every warning about a synchronizing operation issued inside (the debug mode set elsewhere)."""
        def hook(message, category, filename, lineno, file=None, line=None) -> None:
            if "synchroniz" in str(message):
                self.sites.append(f"[{self._phase}] {self.site()}" if self._phase else self.site())

        with warnings.catch_warnings():
            warnings.simplefilter("always")
            warnings.showwarning = hook
            yield

    @contextlib.contextmanager
    def watch(self) -> Iterator[None]:
        """:meth:`record` with ``torch.cuda.set_sync_debug_mode("warn")`` (CUDA only)."""
        with self.record():
            torch.cuda.set_sync_debug_mode("warn")
            try:
                yield
            finally:
                torch.cuda.set_sync_debug_mode("default")


#: The per-step work of :func:`~t3vf_rl.ttt.loop.run_ttt`, in order.
PHASES: tuple[str, ...] = ("forward", "observe", "update")


def _ttt_steps(policy, trainer, td: TensorDictBase, target: torch.Tensor, model, steps: int, log: SyncLog,
               done: list[dict[str, int]]) -> None:
    """``steps`` steps of the loop's per-step work on the device; one dict per finished step appended to
    ``done``: the syncs of each phase and whether the step updated (kept when a later step raises)."""
    for _ in range(steps):
        step: dict[str, int] = {}
        with log.phase(step, "forward"):
            acted = _act(policy, td)
        with log.phase(step, "observe"):
            pairs = make_pairs(model, acted, target)
            live = pairs.get("valid") & (td.get(K.EPISODE_ID_KEY).reshape(-1) >= 0)
            trainer.observe(pairs, live)
        with log.phase(step, "update"):
            step["updated"] = int(trainer.update().slots.numel() > 0)
        td.set("step_count", td.get("step_count") + 1)
        done.append(step)


def check_syncs(plan: Plan, n: int = 8, count: bool | None = None) -> Row:
    """Stage (c): host syncs of the TTT loop's per-step work (forward, observe, update), per phase.

    The first 2B steps warm up (lazy storage, caches, optimizer state) and are not counted; a step
    that raises ends the stage with what was counted so far. ``count``: watch for syncs (default:
    on CUDA, the only device ``set_sync_debug_mode`` covers).
    """
    from t3vf_rl.eval.seeding import EpisodeNoise, SeededPolicy, noise_dim
    from t3vf_rl.ttt.recipe import make_policy

    name = plan.timing_checkpoint
    model = load(name, plan.device, n)
    trainer = _trainer(model, name)
    k, flat = noise_dim(model)
    noise = EpisodeNoise(torch.arange(n).unsqueeze(1), num_samples=k, flat_dim=flat)
    policy = SeededPolicy(noise, make_policy(model), model).to(plan.device)
    td = make_inputs(model, n, plan.device).exclude(K.ACTION_NOISE_KEY)
    target = make_inputs(model, n, plan.device, seed=1)[K.IMAGE_KEY]
    warm, steps = 2 * trainer.config.batch_size, max(plan.sync_steps, trainer.config.batch_size)
    cuda = torch.device(plan.device).type == "cuda" if count is None else count
    log, done, error, mark = SyncLog(), [], "", None
    try:
        with log.watch() if cuda else contextlib.nullcontext():
            _ttt_steps(policy, trainer, td, target, model, warm, log, done)
            mark = len(log.sites)  # the counted steps' syncs start here
            _ttt_steps(policy, trainer, td, target, model, steps, log, done)
    except Exception as err:  # noqa: BLE001 - reported in the row (CPU: raised, nothing to report)
        if not cuda:
            raise
        error = f"step {len(done) + 1} raised {_error_text(err)}"
    watched = done[warm:]
    updates = sum(s["updated"] for s in watched)
    if not cuda:
        return Row("syncs", name, SKIPPED, f"set_sync_debug_mode covers CUDA only; {steps} steps ran on "
                   f"{plan.device} ({updates} with an update), no sync counted", {"steps": len(watched)})
    # the counted steps' sites; those of the warm-up when it raised before any step was counted
    sites = Counter(log.sites[mark or 0:]).most_common()
    totals = {p: sum(s.get(p, 0) for s in watched) for p in PHASES}
    worst = max((sum(s.get(p, 0) for p in PHASES) for s in watched), default=0)
    note = (f"{sum(totals.values())} syncs in {len(watched)} steps ({updates} with an update): "
            + ", ".join(f"{p} {c}" for p, c in totals.items()) + f"; at most {worst} per step")
    if error:
        note += f"; {error}"
    first = log.sites[mark or 0] if len(log.sites) > (mark or 0) else ""  # what "error" mode would raise at
    if first:
        note += f"; first: {first}"
    ok = not error and len(watched) == steps and worst <= plan.sync_budget
    return Row("syncs", name, OK if ok else FAIL, note,
               {"steps": len(watched), "updates": updates, "per_phase": totals, "per_step": watched,
                "warmup_per_step": done[:warm], "budget": plan.sync_budget,
                "sites": [{"site": s, "count": c} for s, c in sites]})


def check_ray(plan: Plan, name: str, episodes: list, ref: dict | None, work: Path) -> Row:
    """Stage (d): the same episodes on one Ray worker reserving ``gpus_per_worker`` GPUs."""
    if importlib.util.find_spec("ray") is None:
        return Row("ray", name, SKIPPED, 'skipped: ray not installed (pip install -e ".[ray]")')
    if ref is None:
        return Row("ray", name, SKIPPED, "skipped: no local CPU run to compare with (the eval stage failed)")
    got = run_eval(name, episodes, work, "ray", backend="ray", workers=1, gpus_per_worker=plan.gpus_per_worker)
    row = compare_successes("ray", name, ref, got, "ray")
    row.figures["gpus_per_worker"] = plan.gpus_per_worker
    return row


def _error_text(err: BaseException) -> str:
    """``Type: message at file:line`` (the innermost frame of this library, else the innermost one)."""
    tb = traceback.extract_tb(err.__traceback__)
    ours = [f for f in tb if "t3vf_rl" in f.filename] or tb
    where = f" at {Path(ours[-1].filename).name}:{ours[-1].lineno}" if ours else ""
    return f"{type(err).__name__}: {err}{where}"[:400]


def _guarded(stage: str, subject: str, fn: Callable[[], Row]) -> Row:
    """``fn()``, or a failed row naming the exception (one broken stage does not hide the others)."""
    try:
        return fn()
    except Exception as err:  # noqa: BLE001 - reported, and the exit code says it failed
        return Row(stage, subject, FAIL, _error_text(err))


def run_checks(plan: Plan, log: Callable[[str], None] = print) -> list[Row]:
    """Every stage of ``plan``; rows in stage order."""
    rows: list[Row] = []

    def add(row: Row) -> None:
        rows.append(row)
        log(f"  {row.stage:8s} {row.subject:22s} {row.status:7s} {row.note}")

    for name in plan.checkpoints:
        add(_guarded("actions", name, lambda name=name: check_actions(plan, name)))
    episodes = eval_episodes(plan.episodes)
    refs: dict[str, dict] = {}
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)

        def evaluate(name: str) -> Row:
            refs[name] = run_eval(name, episodes, work, "cpu", device="cpu")
            got = run_eval(name, episodes, work, "device", device=plan.device)
            return compare_successes("eval", name, refs[name], got, plan.device)

        for name in plan.checkpoints:
            add(_guarded("eval", name, lambda name=name: evaluate(name)))
        for n in plan.batches:
            add(_guarded("timings", f"batch {n}", lambda n=n: check_timings(plan, n)))
        add(_guarded("syncs", plan.timing_checkpoint, lambda: check_syncs(plan)))
        first = plan.checkpoints[0]
        add(_guarded("ray", first, lambda: check_ray(plan, first, episodes, refs.get(first), work)))
    return rows


def table(rows: list[Row]) -> str:
    """The rows as a markdown table."""
    lines = ["| stage | subject | status | result |", "|---|---|---|---|"]
    lines += [f"| {r.stage} | {r.subject} | {r.status} | {r.note} |" for r in rows]
    return "\n".join(lines)


def plan_of(args: argparse.Namespace) -> Plan:
    """The :class:`Plan` of the command line (``--dry-run``: CPU against CPU, tiny sizes)."""
    checkpoints = tuple(args.checkpoints) if args.checkpoints else shipped_checkpoints()
    if args.dry_run:
        return Plan(device="cpu", checkpoints=checkpoints, episodes=2, batches=(8,), repeats=2, sync_steps=4,
                    tolerance=args.tolerance, gpus_per_worker=0.0, timing_checkpoint=args.timing_checkpoint)
    return Plan(device=args.device, checkpoints=checkpoints, episodes=args.episodes, batches=tuple(args.batches),
                repeats=args.repeats, sync_steps=args.sync_steps, sync_budget=args.sync_budget,
                tolerance=args.tolerance, gpus_per_worker=args.gpus_per_worker,
                timing_checkpoint=args.timing_checkpoint)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--device", default="cuda", help="device checked against the CPU")
    p.add_argument("--dry-run", action="store_true", help="every stage on the CPU against the CPU, tiny sizes")
    p.add_argument("--out", default="", help="write the rows as JSON here")
    p.add_argument("--checkpoints", nargs="*", default=[], help="checkpoints (default: every shipped one)")
    p.add_argument("--timing-checkpoint", default="tabletop-perturbed", help="checkpoint of the timings and syncs")
    p.add_argument("--episodes", type=int, default=8, help="clean episodes of the eval stage")
    p.add_argument("--batches", type=int, nargs="+", default=[8, 32, 128], help="batches (envs = slots) timed")
    p.add_argument("--repeats", type=int, default=20, help="timed repetitions (median reported)")
    p.add_argument("--sync-steps", type=int, default=8, help="TTT steps watched for host syncs")
    p.add_argument("--sync-budget", type=int, default=0, help="host syncs allowed per TTT step")
    p.add_argument("--tolerance", type=float, default=1e-4, help="max abs action difference to the CPU")
    p.add_argument("--gpus-per-worker", type=float, default=1.0, help="GPUs the Ray worker reserves")
    args = p.parse_args(argv)
    from t3vf_rl.validation import UserError, check_device, check_device_available

    plan = plan_of(args)
    try:
        check_device("--device", plan.device)
        check_device_available("--device", plan.device)
    except UserError as err:
        print(f"gpu_check: {err}", file=sys.stderr)
        return 2
    torch.set_num_threads(1)
    logging.getLogger("torchrl").setLevel(logging.WARNING)  # its storage INFO lines would bury the table
    start = time.perf_counter()
    print(f"gpu_check: {plan.device} against cpu{' (dry run)' if args.dry_run else ''}", file=sys.stderr)
    rows = run_checks(plan, log=lambda line: print(line, file=sys.stderr))
    report = {"command": "python benchmarks/gpu_check.py " + " ".join(sys.argv[1:] if argv is None else argv),
              "dry_run": args.dry_run, "plan": asdict(plan), "torch": torch.__version__,
              "device_name": torch.cuda.get_device_name(plan.device) if plan.device.startswith("cuda") else "cpu",
              "seconds": round(time.perf_counter() - start, 1), "rows": [asdict(r) for r in rows]}
    print(table(rows))
    if args.out:
        Path(args.out).write_text(json.dumps(report, indent=1, default=str))
    failed = sum(r.status == FAIL for r in rows)
    print(f"{len(rows) - failed}/{len(rows)} rows ok or skipped, {report['seconds']} s", file=sys.stderr)
    return exit_code(rows)


def exit_code(rows: list[Row]) -> int:
    """1 when any row failed, else 0."""
    return 1 if any(r.status == FAIL for r in rows) else 0


if __name__ == "__main__":
    raise SystemExit(main())
