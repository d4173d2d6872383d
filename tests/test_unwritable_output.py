"""An output directory this user cannot write: exit code 2 naming the path, nothing written or deleted.

Every command (eval, diagnose, reproduce, train, collect) runs as a subprocess
that permission bits apply to. Root ignores them through three capabilities
(``CAP_DAC_OVERRIDE``, ``CAP_DAC_READ_SEARCH``, ``CAP_FOWNER``), so as root the
subprocess drops those from its bounding set before ``exec`` (``prctl``): it is
root without the override, bound by permissions like any user (switching to
``nobody`` instead would lose access to an interpreter under ``/root``). As any
other user it runs as that user. A directory is unwritable by ``chmod 0o555``
(read-only) or by being owned by another user (uid 65534, mode 0o755).

How a skip is decided: first the subprocess tries to create a file in a 0o555
directory; everything skips only if that succeeds (the platform cannot make an
unwritable directory, e.g. ``prctl`` is refused). The other-user cases also
skip when this process cannot ``chown`` (it is not root).
"""

from __future__ import annotations

import ctypes
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
TESTS = ROOT / "tests"
FAKE = ["--suite", "eval.fakes:FakeSuite", "--checkpoint", "eval.fakes:tiny_backbone"]
#: Owner of the "another user's" directories.
OTHER_UID = 65534
_PR_CAPBSET_DROP, _DAC_CAPS = 24, (1, 2, 3)  # CAP_DAC_OVERRIDE, CAP_DAC_READ_SEARCH, CAP_FOWNER


def _unprivileged() -> None:
    """preexec_fn: as root, give up the capabilities that bypass permission bits (for the exec'd program)."""
    if os.geteuid() == 0:
        libc = ctypes.CDLL(None, use_errno=True)
        for cap in _DAC_CAPS:
            if libc.prctl(_PR_CAPBSET_DROP, cap, 0, 0, 0) != 0:
                raise OSError(ctypes.get_errno(), "prctl(PR_CAPBSET_DROP)")


def _mkdir(path: Path, *, mode: int = 0o755, theirs: bool = False) -> Path:
    """A directory of ours with ``mode``; ``theirs``: owned by another user (needs root to chown)."""
    path.mkdir(parents=True, exist_ok=True)
    if theirs:
        if os.geteuid() != 0:
            pytest.skip("cannot make a directory owned by another user without root")
        os.chown(path, OTHER_UID, OTHER_UID)
    path.chmod(mode)
    return path


@pytest.fixture
def base(tmp_path):
    """``tmp_path``, once it is known that the subprocess cannot write a 0o555 directory in it."""
    probe = _mkdir(tmp_path / "probe", mode=0o555)
    code = f"open({str(probe / 'x')!r}, 'w')"
    try:
        rc = subprocess.run([sys.executable, "-c", code], preexec_fn=_unprivileged, capture_output=True).returncode
    except OSError as err:
        pytest.skip(f"cannot start an unprivileged subprocess here ({err})")
    if rc == 0:
        pytest.skip("a 0o555 directory is writable by the subprocess (permissions are not enforced here)")
    yield tmp_path
    for p in [tmp_path, *tmp_path.rglob("*")]:  # let pytest delete what was made read-only
        if p.is_dir() and not p.is_symlink():
            p.chmod(0o755)


def _run(base: Path, command: str, *argv: str, cwd: Path | None = None) -> subprocess.CompletedProcess:
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(ROOT), str(TESTS)]),
           "PYTHONDONTWRITEBYTECODE": "1", "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}
    return subprocess.run([sys.executable, "-m", "t3vf_rl", command, *argv], cwd=cwd or base, env=env,
                          preexec_fn=_unprivileged, capture_output=True, text=True, timeout=600)


def _snapshot(path: Path) -> dict[str, tuple[int, int]]:
    return {str(p.relative_to(path)): (p.stat().st_size, p.stat().st_mtime_ns) for p in path.rglob("*")}


def _refused(proc: subprocess.CompletedProcess, *needles: str) -> str:
    lines = [x for x in proc.stderr.splitlines() if x.strip()]
    assert proc.returncode == 2, proc.stderr[-3000:]
    assert len(lines) == 1 and "Traceback" not in proc.stderr, proc.stderr[-3000:]
    for needle in needles:
        assert needle in lines[0], lines[0]
    return lines[0]


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    """A tiny collected dataset."""
    from t3vf_rl.train.collect import CollectConfig, collect

    out = tmp_path_factory.mktemp("data") / "demos"
    collect(CollectConfig(output=str(out), tasks=["lift_red"], episodes_per_task=1, num_envs=1, progress=False))
    return out


# ---------------------------------------------------------------------------- a read-only parent
COMMANDS = {
    "eval": ["eval", *FAKE, "--episodes", "1", "--videos", "0", "--output-dir"],
    "diagnose": ["diagnose", *FAKE, "--split", "validation", "--episodes", "1", "--output-dir"],
    "reproduce": ["reproduce", "--suite", "eval.fakes:FakeSuite", "--episodes", "1", "--output-dir"],
    "collect": ["collect", "--tasks", "lift_red", "--episodes-per-task", "1", "--output"],
}


@pytest.mark.parametrize("name", sorted(COMMANDS))
def test_read_only_parent_is_refused_naming_the_path(base, name):
    ro = _mkdir(base / f"ro-{name}", mode=0o555)
    command, *argv = COMMANDS[name]
    line = _refused(_run(base, command, *argv, str(ro / "out")), str(ro / "out"), "not writable")
    assert line.split(": ")[2] in ("--output-dir", "--output"), line  # '<prog>: error: --output...: ...'
    assert list(ro.iterdir()) == []


def test_train_read_only_parent_is_refused(dataset, base):
    ro = _mkdir(base / "ro-train", mode=0o555)
    proc = _run(base, "train", "--dataset", str(dataset), "--preset", "tiny", "--steps", "2",
                "--output", str(ro / "bc"))
    _refused(proc, "--output:", str(ro / "bc"), "not writable")
    assert list(ro.iterdir()) == []


# ----------------------------------------------------- the default directory in another user's directory
@pytest.mark.parametrize("name, needle", [("eval", "runs/eval-"), ("diagnose", "runs/diagnose-")])
def test_default_output_dir_under_another_users_directory(base, name, needle):
    cwd = _mkdir(base / f"theirs-{name}", theirs=True)
    command, *argv = COMMANDS[name]
    _refused(_run(base, command, *argv[:-1], cwd=cwd), "--output-dir:", needle, "not writable")
    assert list(cwd.iterdir()) == []


# ------------------------------------------------------ an existing directory with a part we cannot change
def test_train_resume_into_a_run_with_another_users_checkpoint_dir(dataset, base):
    run = _mkdir(base / "bc-run")
    _mkdir(run / "checkpoints", theirs=True)  # the run would fail at its first checkpoint
    before = _snapshot(run)
    proc = _run(base, "train", "--dataset", str(dataset), "--preset", "tiny", "--steps", "2",
                "--checkpoint-every", "1", "--eval-episodes", "0", "--output", str(run))
    _refused(proc, "--output:", str(run / "checkpoints"), "not writable")
    assert _snapshot(run) == before  # no metrics.csv, no train_config.json


def test_eval_resume_with_a_read_only_record_file(base):
    run = _mkdir(base / "eval-run")
    (run / "episodes.jsonl").write_text("")
    (run / "episodes.jsonl").chmod(0o444)
    before = _snapshot(run)
    proc = _run(base, "eval", *FAKE, "--episodes", "1", "--videos", "0", "--output-dir", str(run))
    _refused(proc, "--output-dir:", str(run / "episodes.jsonl"), "not writable")
    assert _snapshot(run) == before  # no .lock, no config.json


def test_collect_overwrite_of_a_dataset_with_another_users_part_keeps_it_whole(dataset, base):
    parent = _mkdir(base / "datasets")
    old = parent / "demos"
    shutil.copytree(dataset, old)
    _mkdir(old / "steps", theirs=True)  # deleting the old dataset in place would stop half way
    before = _snapshot(parent)
    proc = _run(base, "collect", "--tasks", "lift_red", "--episodes-per-task", "1", "--num-envs", "1",
                "--overwrite", "--output", str(old))
    _refused(proc, "--output:", str(old / "steps"), "not writable")
    assert _snapshot(parent) == before  # the old dataset is intact, no temporary directory is left


def test_overwrite_moves_the_old_dataset_aside_before_deleting_it(tmp_path, monkeypatch):
    """The old dataset is renamed away, then deleted: a delete that fails never leaves half of it."""
    import t3vf_rl.train._writer as writer_mod  # where write_dataset lives
    from t3vf_rl.train.collect import CollectConfig, collect

    out = tmp_path / "demos"
    cfg = CollectConfig(output=str(out), tasks=["lift_red"], episodes_per_task=1, num_envs=1, progress=False)
    collect(cfg)
    removed: list[str] = []
    real = shutil.rmtree

    def rmtree(path, *args, **kwargs):
        removed.append(Path(path).name)
        return real(path, *args, **kwargs)

    monkeypatch.setattr(writer_mod.shutil, "rmtree", rmtree)
    cfg.overwrite = True
    meta = collect(cfg)
    assert (out / "meta.json").is_file() and meta["num_episodes"] == 1
    assert "demos" not in removed  # never deleted in place
    assert [p.name for p in tmp_path.iterdir()] == ["demos"]  # the moved-aside copy is gone
