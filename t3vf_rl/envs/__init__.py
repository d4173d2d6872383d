"""MuJoCo tabletop manipulation suite with language goals, scripted experts and
LIBERO-Plus-style perturbations (7 dimensions x 5 levels, train/eval pools), and
a dynamics family (bias, rotation, latency of the commanded motion) with its own sets.

Importing this package registers the gymnasium ids ``t3vf_rl/<GymName>-v0``.
See ``docs/envs.md``.
"""

# First: render sets MUJOCO_GL (EGL by default) before anything imports mujoco or dm_control.
import t3vf_rl.envs.render  # noqa: F401, I001

from t3vf_rl.envs.batched_env import BatchedTabletopEnv  # noqa: E402
from t3vf_rl.envs.benchmark_sets import EPISODE_SET_NAMES, get_episode_set, select_episodes  # noqa: E402
from t3vf_rl.envs.dynamics import DYNAMICS_DIMENSIONS, DynamicsShift  # noqa: E402
from t3vf_rl.envs.experts import (  # noqa: E402
    ScriptedExpert,
    expert_action,
    expert_actions,
    expert_command,
    find_sims,
)
from t3vf_rl.envs.gym_env import TabletopGymEnv, register_envs  # noqa: E402
from t3vf_rl.envs.perturbations import (  # noqa: E402
    ALL_DIMENSIONS,
    DIMENSIONS,
    LEVELS,
    POOLS,
    EpisodeConfig,
    EpisodeSpec,
    sample_episode,
)
from t3vf_rl.envs.queue import EpisodeQueue, QueueView
from t3vf_rl.envs.tabletop import TabletopSim
from t3vf_rl.envs.tasks import TASKS, SceneState, TaskDef, get_task
from t3vf_rl.envs.torchrl_env import TabletopEnv

register_envs()

__all__ = [
    "ALL_DIMENSIONS",
    "BatchedTabletopEnv",
    "DIMENSIONS",
    "DYNAMICS_DIMENSIONS",
    "LEVELS",
    "POOLS",
    "TASKS",
    "EPISODE_SET_NAMES",
    "DynamicsShift",
    "EpisodeConfig",
    "EpisodeQueue",
    "EpisodeSpec",
    "SceneState",
    "QueueView",
    "ScriptedExpert",
    "TabletopEnv",
    "TabletopGymEnv",
    "TabletopSim",
    "TaskDef",
    "expert_action",
    "expert_actions",
    "expert_command",
    "find_sims",
    "get_episode_set",
    "get_task",
    "register_envs",
    "sample_episode",
    "select_episodes",
]
