"""``benchmarks/gpu_check.py``: its CPU dry run executes every stage (CI runs it here), and its checks can fail."""

import importlib.util
import json
import warnings
from pathlib import Path

import pytest
import torch
from benchmark_loader import load_benchmark

ROOT = Path(__file__).resolve().parents[1]


gc = load_benchmark("gpu_check")


@pytest.fixture(scope="module")
def dry_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("gpu_check") / "dry.json"
    threads = torch.get_num_threads()
    try:
        rc = gc.main(["--dry-run", "--out", str(out)])
    finally:
        torch.set_num_threads(threads)
    return rc, json.loads(out.read_text())


def test_dry_run_every_stage_ok_or_skipped(dry_run):
    rc, report = dry_run
    rows = report["rows"]
    assert rc == 0, [r for r in rows if r["status"] != "ok"]
    assert report["dry_run"] and report["plan"]["device"] == "cpu"
    assert {r["stage"] for r in rows} == set(gc.STAGES)
    assert all(r["status"] in ("ok", "skipped") for r in rows), rows
    shipped = set(gc.shipped_checkpoints())
    assert len(shipped) >= 3
    for stage in ("actions", "eval"):
        assert {r["subject"] for r in rows if r["stage"] == stage} == shipped


def test_dry_run_stages_did_their_work(dry_run):
    _, report = dry_run
    by = {(r["stage"], r["subject"]): r for r in report["rows"]}
    for name in gc.shipped_checkpoints():
        actions = by[("actions", name)]
        assert actions["status"] == "ok"
        assert actions["figures"]["max_abs_diff"] == {"action": 0.0, "action_samples": 0.0}  # CPU vs CPU
        ev = by[("eval", name)]
        assert ev["status"] == "ok" and ev["figures"]["episodes"] == 2 and not ev["figures"]["differ"]
        assert set(ev["figures"]["successes"]["cpu"]) == {"base", "t3vf"}
    timing = by[("timings", "batch 8")]
    assert timing["status"] == "ok"
    assert timing["figures"]["forward_ms"] > 0 and timing["figures"]["update_ms"] > 0
    syncs = next(r for r in report["rows"] if r["stage"] == "syncs")
    assert syncs["status"] == "skipped" and syncs["figures"]["steps"] >= 4  # the steps ran; nothing to count
    ray = next(r for r in report["rows"] if r["stage"] == "ray")
    if importlib.util.find_spec("ray") is None:
        assert ray["status"] == "skipped" and "ray not installed" in ray["note"]
    else:
        assert ray["status"] == "ok"


def test_compare_successes_fails_on_a_differing_episode():
    ref = {("base", "a"): True, ("t3vf", "a"): False}
    assert gc.compare_successes("eval", "x", ref, dict(ref), "cuda").status == "ok"
    row = gc.compare_successes("eval", "x", ref, {**ref, ("t3vf", "a"): True}, "cuda")
    assert row.status == "fail" and row.figures["differ"] == ["t3vf a"]
    assert gc.compare_successes("eval", "x", ref, {("base", "a"): True}, "cuda").status == "fail"  # one missing


def test_a_raising_stage_is_a_failed_row_and_exit_code_1():
    def broken():
        raise RuntimeError("Expected all tensors to be on the same device")

    row = gc._guarded("timings", "batch 8", broken)
    assert row.status == "fail" and "RuntimeError: Expected all tensors" in row.note
    ok = gc.Row("actions", "x", "ok")
    assert gc.exit_code([ok, gc.Row("ray", "x", "skipped")]) == 0
    assert gc.exit_code([ok, row]) == 1


def test_sync_log_attributes_each_sync_warning_to_its_caller():
    log = gc.SyncLog()

    def syncing_op():
        warnings.warn("called a synchronizing CUDA operation", stacklevel=1)

    with log.record():
        syncing_op()
        warnings.warn("an unrelated warning", stacklevel=1)
        syncing_op()
    assert len(log.sites) == 2
    assert log.sites[0].startswith("test_gpu_check.py:") and "synchronizing" in log.sites[0]


@pytest.mark.skipif(torch.cuda.is_available(), reason="needs a machine without CUDA")
def test_cuda_without_cuda_is_a_user_error(capsys):
    assert gc.main(["--device", "cuda"]) == 2
    assert "CUDA is not available" in capsys.readouterr().err


def test_sync_stage_counts_per_phase_and_fails_above_the_budget(monkeypatch):
    # the CUDA branch on the CPU: SyncLog.watch without the debug mode, and an observe that "syncs" once
    monkeypatch.setattr(gc.SyncLog, "watch", gc.SyncLog.record)
    from t3vf_rl.ttt.trainer import TTTTrainer

    observe = TTTTrainer.observe

    def syncing_observe(self, *args, **kwargs):
        warnings.warn("called a synchronizing CUDA operation", stacklevel=1)
        return observe(self, *args, **kwargs)

    monkeypatch.setattr(TTTTrainer, "observe", syncing_observe)
    plan = gc.Plan(device="cpu", sync_steps=4)
    row = gc.check_syncs(plan, count=True)
    assert row.status == "fail"
    assert row.figures["per_phase"] == {"forward": 0, "observe": 4, "update": 0}
    assert row.figures["steps"] == 4 and row.figures["updates"] == 1  # B = 4: one update in 4 steps
    assert row.figures["sites"][0]["count"] == 4 and row.figures["sites"][0]["site"].startswith("[observe]")
    # attributed to the innermost frame of the library or the script, with the innermost frame beside it
    assert "first: [observe] gpu_check.py:" in row.note and "trainer.observe" in row.note
    assert "(in test_gpu_check.py:" in row.note
    assert gc.check_syncs(gc.Plan(device="cpu", sync_steps=4, sync_budget=1), count=True).status == "ok"
