"""kill -9 an evaluation at random moments, resume it, and check that no episode is lost or duplicated.

Runs ``t3vf-rl eval`` once uninterrupted (the reference), then the same command
into a second run directory, killed with SIGKILL ``--kills`` times at random
moments and restarted after each kill, then run to completion. Checks that the
second ``episodes.jsonl`` holds every (method, episode) exactly once, that no
line is torn or duplicated, and that every record's outcome (success, steps,
updates, skipped updates, accept rate) equals the reference's; the TTT loss
agrees to ``LOSS_RTOL`` (other batch partners after a resume: amplified float rounding).

    python benchmarks/kill_resume.py                      # tabletop, 2 episodes/dimension, 2 envs
    python benchmarks/kill_resume.py --fake --episodes 4  # the fast fake suite of the tests

Prints a JSON summary; exit code 1 if a check failed.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import random
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
OUTCOME = ("success", "steps", "updates", "skipped_updates", "accept_rate")


def _command(args: argparse.Namespace, out: Path) -> list[str]:
    cmd = [sys.executable, "-m", "t3vf_rl.cli.main", "eval", "--episodes", str(args.episodes),
           "--num-envs", str(args.num_envs), "--methods", *args.methods, "--videos", "0", "--no-plots",
           "--no-progress", "--output-dir", str(out)]
    if args.fake:
        cmd += ["--suite", "eval.fakes:FakeSuite", "--checkpoint", "eval.fakes:tiny_backbone", "--batch-size", "2"]
    return cmd


def _env() -> dict[str, str]:
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(ROOT / "tests"), env.get("PYTHONPATH", "")])
    return env


def _records(path: Path) -> tuple[list[dict], int]:
    """All lines of ``episodes.jsonl`` as records, and the number of lines that are not JSON."""
    good, bad = [], 0
    for line in path.read_text().splitlines():
        if not line.strip():
            continue
        try:
            good.append(json.loads(line))
        except json.JSONDecodeError:
            bad += 1
    return good, bad


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=2, help="episodes per dimension")
    parser.add_argument("--num-envs", type=int, default=2)
    parser.add_argument("--methods", nargs="+", default=["base", "t3vf"])
    parser.add_argument("--kills", type=int, default=6)
    parser.add_argument("--seed", type=int, default=0, help="seed of the kill moments")
    parser.add_argument("--fake", action="store_true", help="the fake suite and model of the tests (seconds)")
    parser.add_argument("--workdir", default="runs/kill-resume")
    args = parser.parse_args()
    rng = random.Random(args.seed)
    work = Path(args.workdir)
    if work.exists():
        shutil.rmtree(work)
    work.mkdir(parents=True)
    ref_dir, run_dir = work / "reference", work / "killed"

    start = time.perf_counter()
    ref = subprocess.run(_command(args, ref_dir), env=_env(), cwd=ROOT, capture_output=True, text=True)
    ref_seconds = time.perf_counter() - start
    if ref.returncode != 0:
        print(ref.stderr, file=sys.stderr)
        return 1
    reference, _ = _records(ref_dir / "episodes.jsonl")

    kills, counts = [], []
    per_record = ref_seconds / max(1, len(reference))
    path = run_dir / "episodes.jsonl"

    def lines() -> int:
        return len(path.read_bytes().split(b"\n")) - 1 if path.exists() else 0

    for i in range(args.kills):
        before = lines()
        # a random moment, spread over the run: after 1..remaining/(kills left + 1) new records,
        # then a random part of one more (mid-episode, or mid-write)
        remaining = len(reference) - before
        target = before + (rng.randint(1, max(1, remaining // (args.kills - i + 1))) if remaining > 1 else 0)
        proc = subprocess.Popen(_command(args, run_dir), env=_env(), cwd=ROOT, stdout=subprocess.DEVNULL,
                                stderr=subprocess.DEVNULL)
        t0 = time.perf_counter()
        while proc.poll() is None and lines() < target:
            time.sleep(0.02)
        time.sleep(rng.uniform(0.0, per_record))
        killed = proc.poll() is None
        if killed:
            proc.send_signal(signal.SIGKILL)
        proc.wait()
        kills.append({"after_s": round(time.perf_counter() - t0, 2), "killed": killed,
                      "lines_before": before, "lines_after": lines()})
        counts.append(lines())
    final = subprocess.run(_command(args, run_dir), env=_env(), cwd=ROOT, capture_output=True, text=True)
    records, torn = _records(run_dir / "episodes.jsonl")

    keys = [(r["method"], r["key"]) for r in records]
    ref_by_key = {(r["method"], r["key"]): r for r in reference}
    by_key = {(r["method"], r["key"]): r for r in records}
    mismatched = [f"{m}/{k}: {f}" for (m, k), r in ref_by_key.items() if (m, k) in by_key
                  for f in OUTCOME if by_key[(m, k)].get(f) != r.get(f)]
    loss_off = [f"{m}/{k}" for (m, k), r in ref_by_key.items() if (m, k) in by_key
                and not _close(by_key[(m, k)].get("ttt_loss"), r.get("ttt_loss"))]
    summary = {
        "reference_records": len(reference),
        "reference_seconds": round(ref_seconds, 1),
        "kills": kills,
        "lines_after_each_kill": counts,
        "final_rc": final.returncode,
        "records": len(records),
        "lost": len(set(ref_by_key) - set(by_key)),
        "duplicated": len(keys) - len(set(keys)),
        "torn_lines_left": torn,
        "outcome_mismatches": mismatched[:10],
        "ttt_loss_mismatches": loss_off[:10],
        "ttt_loss_max_rel_diff": _max_rel(ref_by_key, by_key),
    }
    print(json.dumps(summary, indent=1))
    ok = (final.returncode == 0 and summary["lost"] == 0 and summary["duplicated"] == 0 and torn == 0
          and not mismatched and not loss_off and sum(k["killed"] for k in kills) > 0)
    print("OK" if ok else "FAILED")
    return 0 if ok else 1


#: Relative tolerance of the TTT loss: a resumed episode may share its batches with other episodes, and
#: last-bit rounding differences grow over a long closed-loop episode (1.2e-4 measured on an 80-step one,
#: docs/scale.md); the outcomes are compared exactly.
LOSS_RTOL = 1e-3


def _close(a, b) -> bool:
    if a is None or b is None:
        return a is None and b is None
    return math.isclose(a, b, rel_tol=LOSS_RTOL, abs_tol=1e-9)


def _max_rel(ref: dict, got: dict) -> float:
    out = 0.0
    for k, r in ref.items():
        a, b = r.get("ttt_loss"), got.get(k, {}).get("ttt_loss")
        if a is not None and b is not None:
            out = max(out, abs(a - b) / max(abs(a), 1e-12))
    return out


if __name__ == "__main__":
    raise SystemExit(main())
