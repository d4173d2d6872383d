"""The package version, in one place: ``pyproject.toml`` reads it (setuptools ``dynamic``), ``t3vf_rl`` re-exports it.

Semantic versioning; before 1.0 a minor bump (0.1 -> 0.2) may change a public
contract (the backbone contract of :mod:`t3vf_rl.modules.contract` included).
Every change is listed in ``CHANGELOG.md``; contract changes also say how to
upgrade (``docs/modules.md``, "Upgrading a backbone").
"""

__version__ = "0.2.0"
