"""Every shell command in README.md and docs/*.md runs as written after the README's set-up line.

Each ``bash``/``sh``/``shell``/``console`` block is split into commands (``&&``, ``;``,
``|``, line continuations, comments dropped). For each command:

* a ``t3vf-rl`` command (or ``python -m t3vf_rl``) goes through ``t3vf_rl.cli.main``
  up to its argument parser and no further: the parser must accept the subcommand
  and every flag and value (nothing runs: ``parse_args`` stops the command there);
* ``python -m t3vf_rl.x`` names a module file of the package, ``python path.py`` and
  ``scripts/...`` name files of the repository, and so does every argument that
  looks like a repository path (``scripts/``, ``benchmarks/``, ``docs/``, ``tests/``, ``t3vf_rl/``);
* ``t3vf-rl``, ``python``, ``pip``, ``pytest`` and ``ray`` are called through a
  virtualenv relative to the clone (``.venv/bin/...``, ``.venv-libero/bin/...``)
  unless the block activates one first: the README's set-up line never activates it.

Inline code spans that start with ``t3vf-rl `` get the parser check too, and no
file of the docs holds a path of the machine they were written on.
"""

from __future__ import annotations

import argparse
import pathlib
import re
import shlex

import pytest

from t3vf_rl.cli import main as cli

ROOT = pathlib.Path(__file__).resolve().parents[1]
DOCS = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
SHELL_FENCE = re.compile(r"^```(?:bash|sh|shell|console)\n(.*?)^```", re.S | re.M)
VENV_TOOLS = {"t3vf-rl", "python", "python3", "pip", "pip3", "pytest", "ray"}
REPO_PATH = re.compile(r"^(?:\.\./)*(?:scripts|benchmarks|docs|tests|t3vf_rl)/[\w./-]*\w$")
MACHINE_PATH = re.compile(r"(?<![\w.~])/(?:work|tmp|home|root|opt|mnt|data)/[\w.-]+")
PLACEHOLDER = "..."  # "t3vf-rl eval --split validation-perturbed ..." : more options of the reader's


class _Parsed(BaseException):
    """Raised by the patched ``parse_args`` once a command's options parsed: nothing of the command runs."""


def shell_commands() -> list[tuple[str, int, pathlib.Path, list[str], bool]]:
    """``(file, block number, working directory, argv, block activates a venv)`` of every command."""
    out = []
    for path in DOCS:
        for b, block in enumerate(SHELL_FENCE.findall(path.read_text())):
            text = block.replace("\\\n", " ")
            activated = bool(re.match(r"\s*(source|\.) \S*\.venv[\w-]*/bin/activate", text))
            cwd = ROOT
            for line in text.splitlines():
                lexer = shlex.shlex(line, posix=True, punctuation_chars=";&|")
                lexer.whitespace_split = True
                lexer.commenters = "#"
                command: list[str] = []
                for token in [*lexer, ";"]:
                    if token and set(token) <= set(";&|"):
                        if command:
                            if command[0] == "cd":
                                cwd = (cwd / command[1]).resolve()
                            out.append((path.name, b, cwd, command, activated))
                        command = []
                    elif token != PLACEHOLDER:
                        command.append(token)
    return out


COMMANDS = shell_commands()


def _program(argv: list[str]) -> tuple[str, list[str]]:
    """The program's path and its arguments, after leading ``VAR=value`` assignments."""
    while argv and re.match(r"^[A-Z_]+=", argv[0]):
        argv = argv[1:]
    return argv[0], argv[1:]


def _cli_args(program: str, args: list[str]) -> list[str] | None:
    """The ``t3vf-rl`` arguments of a command, or None when it is another program."""
    name = pathlib.PurePosixPath(program).name
    if name == "t3vf-rl":
        return args
    if name.startswith("python") and args[:2] == ["-m", "t3vf_rl"]:
        return args[2:]
    return None


def _parse_only(argv: list[str], monkeypatch, capsys) -> tuple[bool, str]:
    """Run ``t3vf-rl argv`` up to its argument parser: (accepted, stderr)."""
    original = argparse.ArgumentParser.parse_args

    def parse_and_stop(self, args=None, namespace=None):
        original(self, args, namespace)  # raises ConfigError (or exits) on what it does not accept
        raise _Parsed

    monkeypatch.setattr(argparse.ArgumentParser, "parse_args", parse_and_stop)
    try:
        rc = cli.main(list(argv))
    except _Parsed:
        return True, ""
    finally:
        monkeypatch.setattr(argparse.ArgumentParser, "parse_args", original)
    return rc == 0 and "--help" in argv, capsys.readouterr().err


def test_the_docs_have_shell_commands():
    names = {f for f, *_ in COMMANDS}
    assert {"README.md", "evaluation.md", "libero.md", "scale.md", "training.md", "modules.md"} <= names
    assert sum(_cli_args(*_program(c)) is not None for _, _, _, c, _ in COMMANDS) >= 25


@pytest.mark.parametrize("argv", [["eval", "--metods", "base"], ["evaluate"], ["train", "--stepz", "3"],
                                  ["collect", "--episodes-per-task", "many"], ["reproduce", "--episodes", "x"],
                                  ["diagnose", "--num-envs"], ["check-backbone", "m:f", "--bogus"],
                                  ["eval", "--workers", "W"]])
def test_the_parser_check_rejects_what_the_commands_reject(argv, monkeypatch, capsys):
    accepted, err = _parse_only(argv, monkeypatch, capsys)
    assert not accepted and err.strip()


def test_the_parser_check_runs_nothing(monkeypatch, capsys):
    import sys

    before = set(sys.modules)
    assert _parse_only(["eval", "--episodes", "1", "--methods", "base"], monkeypatch, capsys)[0]
    assert _parse_only(["train", "--dataset", "nowhere", "--output", "runs/x"], monkeypatch, capsys)[0]
    assert "t3vf_rl.eval.runner" not in set(sys.modules) - before  # stopped at the parser


@pytest.mark.parametrize("where, cwd, argv, activated",
                         [(f"{f} block {b}", cwd, c, a) for f, b, cwd, c, a in COMMANDS],
                         ids=[f"{f}:{b}:{' '.join(c)[:60]}" for f, b, _, c, _ in COMMANDS])
def test_shell_command_runs_as_written(where, cwd, argv, activated, monkeypatch, capsys):
    program, args = _program(argv)
    name = pathlib.PurePosixPath(program).name
    is_venv = re.match(r"^(\.\./)*\.venv[\w-]*/bin/", program) is not None
    creates_venv = name.startswith("python") and args[:2] == ["-m", "venv"]
    if name in VENV_TOOLS and not creates_venv:
        assert is_venv or activated, f"{where}: {program!r} is not the virtualenv's (use .venv/bin/{name})"
    cli_args = _cli_args(program, args)
    if cli_args is not None:
        accepted, err = _parse_only(cli_args, monkeypatch, capsys)
        assert accepted, f"{where}: t3vf-rl {' '.join(cli_args)}\n{err}"
    elif name.startswith("python") and args[:1] == ["-m"] and args[1].startswith("t3vf_rl."):
        module = ROOT / (args[1].replace(".", "/") + ".py")
        assert module.is_file(), f"{where}: no module {args[1]}"
    elif name.startswith("python") and args and args[0].endswith(".py"):
        assert (cwd / args[0]).is_file(), f"{where}: no file {args[0]}"
    elif "/" in program and not is_venv:
        assert (cwd / program).is_file(), f"{where}: no file {program}"
    for token in args:
        if REPO_PATH.match(token):
            assert (cwd / token).exists(), f"{where}: {token} does not exist"


def _inline_cli_spans() -> list[tuple[str, str]]:
    spans = []
    for path in DOCS:
        text = SHELL_FENCE.sub("", path.read_text())
        spans += [(path.name, s) for s in re.findall(r"`(t3vf-rl [^`]+)`", text)]
    return spans


@pytest.mark.parametrize("where, span", _inline_cli_spans())
def test_inline_command_options_parse(where, span, monkeypatch, capsys):
    argv = [t for t in shlex.split(span)[1:] if t != PLACEHOLDER]
    accepted, err = _parse_only(argv, monkeypatch, capsys)
    assert accepted, f"{where}: `{span}`\n{err}"


@pytest.mark.parametrize("path", [*DOCS, *sorted((ROOT / "scripts").iterdir())], ids=lambda p: p.name)
def test_no_machine_paths(path):
    found = MACHINE_PATH.findall(path.read_text())
    assert not found, f"{path.name}: paths of one machine {found}; use paths relative to the clone"


def _inline_python_spans() -> list[tuple[str, list[str]]]:
    spans = []
    for path in DOCS:
        text = SHELL_FENCE.sub("", path.read_text())
        for span in re.findall(r"`((?:\.venv[\w-]*/bin/)?python3? [^`]+)`", text):
            spans.append((path.name, span.replace("[", "").replace("]", "").split()[1:]))
    return spans


@pytest.mark.parametrize("where, args", _inline_python_spans())
def test_inline_python_commands_name_existing_files(where, args):
    if args[:1] == ["-m"] and len(args) > 1 and args[1].startswith("t3vf_rl."):
        assert (ROOT / (args[1].replace(".", "/") + ".py")).is_file(), f"{where}: no module {args[1]}"
    elif args and args[0].endswith(".py"):
        assert (ROOT / args[0]).is_file(), f"{where}: no file {args[0]}"


def _script_calls(tmp_path, name: str) -> list[list[str]]:
    """The ``t3vf-rl`` calls of ``scripts/reproduce_checkpoint.sh name``, recorded by a fake ``$T3VF_RL``."""
    import os
    import subprocess

    log, fake = tmp_path / "calls", tmp_path / "fake-t3vf-rl"
    fake.write_text(f"#!/usr/bin/env bash\nprintf '%s\\037' \"$@\" >> {log}\necho >> {log}\n")
    fake.chmod(0o755)
    env = {**os.environ, "T3VF_RL": str(fake), "WORK": str(tmp_path / "work")}
    done = subprocess.run(["bash", str(ROOT / "scripts" / "reproduce_checkpoint.sh"), name], cwd=ROOT, env=env,
                          capture_output=True, text=True, timeout=60)
    assert done.returncode == 0, done.stderr
    return [line.rstrip("\x1f").split("\x1f") for line in log.read_text().splitlines()]


def test_reproduce_script_runs_the_venvs_t3vf_rl_with_accepted_options(tmp_path, monkeypatch, capsys):
    """scripts/reproduce_checkpoint.sh calls ``$T3VF_RL`` (default the clone's .venv), never a bare ``t3vf-rl``."""
    script = ROOT / "scripts" / "reproduce_checkpoint.sh"
    assert not re.findall(r"^\s*t3vf-rl\s", script.read_text(), re.M)
    calls = _script_calls(tmp_path, "tabletop-meta")
    # tabletop-meta without INIT: the tabletop-perturbed demos and BC run first, then the ttt-meta fine-tune
    assert [c[0] for c in calls] == ["collect", "train", "train"] and "ttt-meta" in calls[2]
    for argv in calls:
        accepted, err = _parse_only(argv, monkeypatch, capsys)
        assert accepted, f"reproduce_checkpoint.sh: t3vf-rl {' '.join(argv)}\n{err}"


def test_reproduce_script_tabletop_dynamics_calls_parse(tmp_path, monkeypatch, capsys):
    """The two rounds of ``tabletop-dynamics``, then the schedule written into the final model's metadata."""
    calls = _script_calls(tmp_path, "tabletop-dynamics")
    assert [c[0] for c in calls] == ["collect", "collect", "train", "collect", "train", "set-ttt"]
    assert calls[-1][1].endswith("tabletop-dynamics/run/model") and "--familiarity" in calls[-1]
    for argv in calls:
        if argv[0] == "set-ttt":  # its positional checkpoint is checked after parsing: parse only
            argv = [*argv[:1], str(ROOT / "t3vf_rl" / "checkpoints" / "tabletop-dynamics"), *argv[2:]]
        accepted, err = _parse_only(argv, monkeypatch, capsys)
        assert accepted, f"reproduce_checkpoint.sh: t3vf-rl {' '.join(argv)}\n{err}"
