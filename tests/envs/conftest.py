"""Shared fixtures: one simulator per module (creating a renderer costs ~0.1-0.3 s)."""

import pytest

from t3vf_rl.envs import TabletopSim


@pytest.fixture(scope="module")
def sim():
    s = TabletopSim()
    yield s
    s.close()
