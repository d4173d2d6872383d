"""``--backend ray``: sharded evaluation, identical records, a killed worker restarted, validation.

The Ray tests skip when the optional extra ``ray`` is not installed (``pip install -e ".[ray]"``).
"""

import importlib.util
import os
import signal
import sys
from pathlib import Path

import pytest

from eval.fakes import FakeSuite, tiny_backbone
from t3vf_rl.cli.eval import config_from_args
from t3vf_rl.eval.config import ConfigError, EvalConfig
from t3vf_rl.eval.ray_backend import shard_episodes
from t3vf_rl.eval.runner import RecordStore, evaluate

HAVE_RAY = importlib.util.find_spec("ray") is not None
needs_ray = pytest.mark.skipif(not HAVE_RAY, reason='needs the optional extra ray (pip install -e ".[ray]")')
TESTS = Path(__file__).resolve().parents[1]
FAKE = {"suite": "eval.fakes:FakeSuite", "checkpoint": "eval.fakes:tiny_backbone", "videos": 0,
        "batch_size": 2}


def _results(store):
    """What an episode's outcome is (not its wall time, nor which env slot ran it)."""
    return {k: (r["success"], r["steps"], r["updates"], r["accept_rate"]) for k, r in store.records.items()}


def _same(store, reference_store):
    """Identical outcomes; the TTT loss agrees to float rounding (batched kernels see other batch partners)."""
    assert _results(store) == _results(reference_store)
    for k, r in reference_store.records.items():
        got, want = store.records[k]["ttt_loss"], r["ttt_loss"]
        assert got == want if want is None else got == pytest.approx(want, rel=1e-5), k


def test_shard_assignment_is_deterministic_round_robin():
    eps = FakeSuite().episodes("eval")[:7]
    shards = shard_episodes(eps, 3)
    assert [[e.index for e in s] for s in shards] == [[0, 3, 6], [1, 4], [2, 5]]
    assert shard_episodes(eps, 3) == shards


@pytest.mark.parametrize("argv, message", [
    (["--backend", "ray", "--reset-policy", "never"], "--reset-policy never carries q across episodes"),
    (["--backend", "ray", "--reset-policy", "anchor"], "--reset-policy anchor carries q across episodes"),
    (["--workers", "2"], "--workers: got 2 with --backend local"),
    (["--address", "auto"], "--address: got 'auto' with --backend local"),
    (["--backend", "rey"], "did you mean 'ray'"),
    (["--backend", "ray", "--workers", "-1"], "--workers: got -1"),
    (["--backend", "ray", "--gpus-per-worker", "-0.5"], "--gpus-per-worker"),
])
def test_ray_options_are_validated(argv, message):
    with pytest.raises(ConfigError, match=message):
        config_from_args(argv)


@pytest.fixture(scope="module")
def ray_cluster():
    if not HAVE_RAY:
        pytest.skip('needs the optional extra ray (pip install -e ".[ray]")')
    import ray

    path = os.pathsep.join([str(TESTS), *[p for p in sys.path if p and os.path.isdir(p)]])
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False,
             runtime_env={"env_vars": {"PYTHONPATH": path}})
    yield ray
    ray.shutdown()


def _local_reference(tmp_path, eps, **kw):
    cfg = EvalConfig(num_envs=2, **FAKE, **kw).validate()
    store = RecordStore(tmp_path / "local.jsonl")
    evaluate(cfg, eps, suite=FakeSuite(), backbone=tiny_backbone(), store=store)
    return store


@needs_ray
def test_ray_records_match_the_in_process_run(tmp_path, ray_cluster):
    from t3vf_rl.eval.ray_backend import RayEvaluator

    eps = FakeSuite().episodes("eval")[:10]
    methods = ("base", "ttt", "t3vf")
    cfg = EvalConfig(backend="ray", workers=2, num_envs=2, methods=methods, **FAKE).validate()
    store = RecordStore(tmp_path / "ray.jsonl")
    with RayEvaluator(cfg) as ev:
        seconds = ev.evaluate(eps, store=store)
        assert len(set(ev.pids())) == 2
    assert len(store) == 30 and set(seconds) == set(methods)
    _same(store, _local_reference(tmp_path, eps, methods=methods))
    # resuming a finished run on Ray submits nothing
    with RayEvaluator(cfg) as ev:
        assert ev.evaluate(eps, store=RecordStore(store.path)) == {}


@needs_ray
def test_killed_worker_is_restarted_and_its_episodes_rerun(tmp_path, ray_cluster):
    from t3vf_rl.eval.ray_backend import RayEvaluator

    eps = FakeSuite().episodes("eval")  # 36 episodes x 2 methods: seconds of work per worker
    cfg = EvalConfig(backend="ray", workers=2, num_envs=2, **FAKE).validate()
    store = RecordStore(tmp_path / "ray.jsonl")
    with RayEvaluator(cfg) as ev:
        ev.start()
        pids = ev.pids()
        killed = []

        def kill_worker_1(record):
            if not killed and len(store) >= 3:
                os.kill(pids[1], signal.SIGKILL)  # mid-run: worker 1 still has most of its shard
                killed.append(len(store))

        ev.evaluate(eps, store=store, on_record=kill_worker_1)
        assert killed and ev.restarts >= 1
        new_pids = ev.pids()
        assert new_pids[0] == pids[0] and new_pids[1] != pids[1]  # Ray restarted the dead actor
    lines = store.path.read_text().splitlines()
    assert len(lines) == len(RecordStore(store.path)) == 72  # every episode exactly once
    _same(store, _local_reference(tmp_path, eps))


@needs_ray
def test_cli_eval_on_ray(tmp_path, ray_cluster, capsys, monkeypatch):
    from t3vf_rl.cli import eval as cli_eval

    monkeypatch.chdir(TESTS)
    out = tmp_path / "run"
    argv = ["--suite", "eval.fakes:FakeSuite", "--checkpoint", "eval.fakes:tiny_backbone", "--episodes", "1",
            "--num-envs", "2", "--backend", "ray", "--workers", "2", "--videos", "1", "--no-plots",
            "--output-dir", str(out)]
    assert cli_eval.main(argv) == 0
    assert "(6 run now)" in capsys.readouterr().out
    assert len(RecordStore(out / "episodes.jsonl")) == 6
    if importlib.util.find_spec("imageio") is not None:  # the video extra
        assert len(list((out / "videos").rglob("*.*"))) == 2  # frames streamed back, written by the driver


@pytest.mark.skipif(HAVE_RAY, reason="checks the message shown when ray is not installed")
def test_missing_ray_names_the_extra():
    with pytest.raises(ConfigError, match=r'needs the optional extra ray \(pip install -e "\.\[ray\]"\)'):
        config_from_args(["--backend", "ray"])


# ------------------------------------------------------------------ user errors cross Ray unchanged
def test_user_errors_survive_the_trip_to_the_driver():
    """What a worker raises is pickled to the driver: NonFiniteError (keyword-only fields) must round-trip."""
    import pickle

    from t3vf_rl.eval.guard import NonFiniteError
    from t3vf_rl.eval.ray_backend import portable_user_error, user_error_of

    err = NonFiniteError("env 1 (episode id 3): non-finite action", env=1, episode_id=3, key=("action",))
    back = pickle.loads(pickle.dumps(err))
    assert type(back) is NonFiniteError and str(back) == str(err)
    assert (back.env, back.episode_id, back.key) == (1, 3, ("action",))
    assert portable_user_error(err) is err

    class Unpicklable(ConfigError):
        def __init__(self, message, *, extra):
            super().__init__(message)

    odd = portable_user_error(Unpicklable("--x: bad", extra=1))  # still one line, exit code 2
    assert type(odd) is ConfigError and str(odd) == "--x: bad"

    class Wrapped(Exception):  # what Ray raises: the task's exception at .cause
        cause = err

    assert user_error_of(Wrapped()) is err
    Wrapped.cause = FileNotFoundError(2, "No such file or directory", "/no/such/checkpoint")
    assert user_error_of(Wrapped()) is Wrapped.cause  # an OSError on a path: rc 2 locally too
    Wrapped.cause = KeyError("a bug")
    assert user_error_of(Wrapped()) is None  # a bug keeps Ray's traceback


def _cli(main, argv, capsys):
    rc = main(argv)
    err = capsys.readouterr().err
    lines = [x for x in err.splitlines() if x.strip()]
    assert rc == 2 and len(lines) == 1 and "Traceback" not in err, err
    return lines[0]


@needs_ray
@pytest.mark.parametrize("command, local_checkpoint, ray_checkpoint, suite, extra, expected", [
    # NonFiniteError from the rollout (the guard): the case
    ("eval", "eval.fakes:tiny_backbone", None, "eval.fakes_nonfinite:NaNStateSuite", [],
     "non-finite observation ('observation', 'state')"),
    # ConfigError raised where the rollout starts (inside the worker under Ray)
    ("eval", "eval.fakes_errors:fixed_k_backbone", None, "eval.fakes:FakeSuite", ["--num-samples", "3"],
     "--num-samples: _FixedK cannot draw K=3 (K is fixed at 5)"),
    # CheckpointError while a worker loads the checkpoint (the driver loaded it fine)
    ("eval", "eval.fakes_errors:checkpoint_error_backbone", "eval.fakes_errors:actor_checkpoint_error_backbone",
     "eval.fakes:FakeSuite", [], "fake checkpoint: weights for a 9-D state"),
    ("diagnose", "eval.fakes_errors:checkpoint_error_backbone", "eval.fakes_errors:actor_checkpoint_error_backbone",
     "eval.fakes:FakeSuite", ["--split", "validation"], "fake checkpoint: weights for a 9-D state"),
])
def test_user_error_in_a_worker_is_the_local_one_line_rc_2(tmp_path, ray_cluster, capsys, monkeypatch, command,
                                                          local_checkpoint, ray_checkpoint, suite, extra, expected):
    """One worker (so the episode -> env assignment, named in a NonFiniteError, is the local one)."""
    import importlib

    main = importlib.import_module(f"t3vf_rl.cli.{command}").main
    monkeypatch.chdir(TESTS)
    base = ["--suite", suite, "--episodes", "2", "--num-envs", "2", "--batch-size", "2", "--no-plots", *extra]
    if command == "eval":
        base += ["--videos", "0"]
    local = _cli(main, [*base, "--checkpoint", local_checkpoint, "--output-dir", str(tmp_path / "local")], capsys)
    assert f"t3vf-rl {command}: error: " in local and expected in local, local
    remote = _cli(main, [*base, "--checkpoint", ray_checkpoint or local_checkpoint, "--backend", "ray",
                         "--workers", "1", "--output-dir", str(tmp_path / "ray")], capsys)
    assert remote == local
