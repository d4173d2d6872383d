"""Every ``>>>`` example of every t3vf_rl module runs and prints what it says; one test per docstring.

Modules are found by walking the package's files, so no list is kept by hand,
and ``test_every_example_in_the_source_is_collected`` checks that doctest finds every example the
source holds. An example that needs an optional extra is skipped only where that extra is not
installed: a docstring whose run fails after it tried to import a top-level module of a missing
extra (seen by a recorder on ``sys.meta_path``), or a module whose import fails that way. Every
other failure, an import error included, fails.
"""

from __future__ import annotations

import ast
import doctest
import importlib
import importlib.abc
import importlib.util
import pathlib
import sys
from collections.abc import Iterator
from contextlib import contextmanager

import pytest

import t3vf_rl

ROOT = pathlib.Path(__file__).resolve().parents[1]  # the examples run here (they import from tests/)
PACKAGE = pathlib.Path(t3vf_rl.__file__).resolve().parent  # the package imported, walked by its files
# Top-level modules of the optional extras in pyproject.toml, by extra ("PIL" comes with imageio).
EXTRAS = {"transformers": "hf", "matplotlib": "plots", "imageio": "video", "imageio_ffmpeg": "video",
          "PIL": "video", "tensorboard": "logging", "ray": "ray", "libero": "libero", "robosuite": "libero"}
FLAGS = doctest.ELLIPSIS | doctest.NORMALIZE_WHITESPACE


class _ImportRecorder(importlib.abc.MetaPathFinder):
    """Notes every extra's top-level module that an import (or ``find_spec``) looks for; finds nothing."""

    def __init__(self) -> None:
        self.seen: set[str] = set()

    def find_spec(self, fullname, path=None, target=None):
        top = fullname.partition(".")[0]
        if top in EXTRAS:
            self.seen.add(top)
        return None


@contextmanager
def _recording() -> Iterator[_ImportRecorder]:
    recorder = _ImportRecorder()
    sys.meta_path.insert(0, recorder)
    try:
        yield recorder
    finally:
        sys.meta_path.remove(recorder)


def _is_missing(top: str) -> bool:
    try:
        return importlib.util.find_spec(top) is None
    except (ImportError, ValueError):
        return True


def _missing_extras(recorder: _ImportRecorder) -> list[str]:
    return sorted(f"{EXTRAS[top]} ({top} is not installed)" for top in recorder.seen if _is_missing(top))


def _module_names() -> dict[str, pathlib.Path]:
    """Every module of the package by its file: ``pkgutil.walk_packages`` would miss those of a
    namespace package (a folder without ``__init__.py``, such as ``t3vf_rl/train``)."""
    files = sorted(PACKAGE.rglob("*.py"))
    return {".".join(p.relative_to(PACKAGE.parent).with_suffix("").parts).removesuffix(".__init__"): p
            for p in files}


def _import(name: str):
    """The module, or ``pytest.skip`` when it needs a missing extra; any other import error is raised."""
    with _recording() as recorder:
        try:
            return importlib.import_module(name)
        except Exception:
            missing = _missing_extras(recorder)
            if missing:
                pytest.skip(f"{name} needs the optional extra {', '.join(missing)}")
            raise


def _source_examples(path: pathlib.Path) -> int:
    """``>>>`` examples in every docstring of the file (module, classes, functions, nested ones too)."""
    parser, count = doctest.DocTestParser(), 0
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, (ast.Module, ast.ClassDef, ast.FunctionDef, ast.AsyncFunctionDef)):
            doc = ast.get_docstring(node, clean=True)
            count += len(parser.get_examples(doc)) if doc else 0
    return count


def _params() -> list:
    """One ``(module, docstring)`` per docstring with examples; ``(module, None)`` for a failed import."""
    params = []
    for name in _module_names():
        if name.rpartition(".")[2] == "__main__":  # importing it runs the CLI; it must hold no example
            continue
        try:
            with _recording():
                module = importlib.import_module(name)
        except Exception:  # reported by the test, which imports it again (skip or fail)
            params.append(pytest.param(name, None, id=f"{name}:import"))
            continue
        for test in doctest.DocTestFinder().find(module):
            if test.examples:
                params.append(pytest.param(name, test.name, id=test.name))
    return params


PARAMS = _params()


@pytest.mark.parametrize(("module_name", "test_name"), PARAMS)
def test_docstring_examples(module_name: str, test_name: str | None, monkeypatch) -> None:
    monkeypatch.chdir(ROOT)  # examples import tests/mocks.py and tests/eval/fakes.py from "tests"
    module = _import(module_name)
    assert test_name is not None, f"{module_name} failed to import at collection, imported when retried"
    (test,) = [t for t in doctest.DocTestFinder().find(module) if t.name == test_name]
    failed, report = _run(test)
    if failed:
        pytest.fail(report, pytrace=False)


def _run(test: doctest.DocTest) -> tuple[bool, str]:
    """Runs one docstring: ``(failed, report)``; ``pytest.skip`` when it failed for want of an extra."""
    out: list[str] = []
    runner = doctest.DocTestRunner(optionflags=FLAGS)
    with _recording() as recorder:
        result = runner.run(test, out=out.append)
    if result.failed:
        missing = _missing_extras(recorder)
        if missing:
            pytest.skip(f"{test.name} needs the optional extra {', '.join(missing)}")
    return bool(result.failed), "".join(out)


def test_every_example_in_the_source_is_collected() -> None:
    """doctest finds each ``>>>`` the source holds (none in ``__main__``, a nested function or a
    re-exported object is left out)."""
    wrong = {}
    for name, path in _module_names().items():
        in_source = _source_examples(path)
        if name.rpartition(".")[2] == "__main__":
            collected = 0
        else:
            try:
                with _recording():
                    module = importlib.import_module(name)
            except Exception:
                continue  # test_docstring_examples reports it
            collected = sum(len(t.examples) for t in doctest.DocTestFinder().find(module))
        if collected != in_source:
            wrong[name] = (in_source, collected)
    assert not wrong, f"examples in the source vs collected: {wrong}"
    assert sum(p.values[1] is not None for p in PARAMS) > 100  # the walk found the docstrings


# ------------------------------------------------------------------ the skip rule itself
def _doctest(text: str) -> doctest.DocTest:
    return doctest.DocTestParser().get_doctest(text, {}, "example", "example.py", 0)


@pytest.fixture
def hidden_extra(monkeypatch):
    """``imageio`` made uninstalled for the test: imports of it raise, ``find_spec`` finds nothing."""

    class Hide(importlib.abc.MetaPathFinder):
        def find_spec(self, fullname, path=None, target=None):
            if fullname.partition(".")[0] == "imageio":
                raise ModuleNotFoundError(f"No module named {fullname!r}", name=fullname)
            return None

    for name in [m for m in sys.modules if m.partition(".")[0] == "imageio"]:
        monkeypatch.delitem(sys.modules, name)
    monkeypatch.setattr(sys, "meta_path", [Hide(), *sys.meta_path])
    assert _is_missing("imageio")


def test_a_docstring_needing_a_missing_extra_is_skipped(hidden_extra) -> None:
    with pytest.raises(pytest.skip.Exception, match=r"optional extra video \(imageio is not installed\)"):
        _run(_doctest(">>> import imageio.v2\n>>> 1 + 1\n2\n"))


def _run_unskipped(text: str) -> tuple[bool, str]:
    try:
        return _run(_doctest(text))
    except pytest.skip.Exception as skip:  # a skip here would hide the failure this checks for
        pytest.fail(f"skipped: {skip}")


def test_a_docstring_that_fails_for_another_reason_fails(hidden_extra, monkeypatch, tmp_path) -> None:
    failed, report = _run_unskipped(">>> 1 + 1\n3\n")
    assert failed and "Expected:\n    3\nGot:\n    2" in report
    # a wrong example that imports an extra which is installed is no skip either
    (tmp_path / "installed_extra_x.py").write_text("")
    monkeypatch.syspath_prepend(str(tmp_path))
    monkeypatch.setitem(EXTRAS, "installed_extra_x", "x")
    failed, report = _run_unskipped(">>> import installed_extra_x\n>>> 1 + 1\n3\n")
    assert failed and "Got:\n    2" in report


def test_a_module_that_fails_to_import_fails_unless_an_extra_is_missing(hidden_extra, monkeypatch,
                                                                        tmp_path) -> None:
    (tmp_path / "needs_video_x.py").write_text("import imageio\n")
    (tmp_path / "broken_x.py").write_text("import no_such_module_anywhere\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    with pytest.raises(pytest.skip.Exception, match="needs_video_x needs the optional extra video"):
        _import("needs_video_x")
    with pytest.raises(ModuleNotFoundError, match="no_such_module_anywhere"):
        _import("broken_x")
