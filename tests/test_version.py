"""One version, in t3vf_rl/_version.py: pyproject.toml reads it, the changelog's latest release names it."""

import pathlib
import re

from setuptools.config.pyprojecttoml import read_configuration

import t3vf_rl

ROOT = pathlib.Path(__file__).resolve().parents[1]


def test_pyproject_reads_the_package_version():
    raw = read_configuration(ROOT / "pyproject.toml", expand=False)  # the file as written
    assert "version" not in raw["project"] and "version" in raw["project"]["dynamic"]
    assert raw["tool"]["setuptools"]["dynamic"]["version"] == {"attr": "t3vf_rl._version.__version__"}
    built = read_configuration(ROOT / "pyproject.toml", expand=True)  # what pip's build backend computes
    assert built["project"]["version"] == t3vf_rl.__version__ == "0.2.0"


def test_changelog_names_the_version_and_the_contract_change():
    text = (ROOT / "CHANGELOG.md").read_text()
    assert "## [Unreleased]" in text
    releases = re.findall(r"^## \[(\d+\.\d+\.\d+)\] - (\d{4}-\d{2}-\d{2})$", text, re.M)
    assert releases and releases[0][0] == t3vf_rl.__version__  # the newest release comes first
    latest = text.split(f"## [{t3vf_rl.__version__}]", 1)[1].split("\n## [", 1)[0]
    for member in ("chunk_size", "action_dim", "set_num_samples"):
        assert member in latest
    assert "docs/modules.md#upgrading-a-backbone" in latest
