"""Task registry: a few constants plus a geometric success predicate per task.

Every task shares one scene (three blocks in a front row, a plate back-left and
a yellow zone back-right, as in LIBERO-Goal): only the instruction tells the
policy what to do. A task is a :class:`TaskDef`; :data:`TASKS` maps its name to
it. Names are snake_case; the gymnasium id is ``"t3vf_rl/" + gym_name + "-v0"``
with ``gym_name`` the CamelCase form (``put_red_on_plate`` ->
``t3vf_rl/PutRedOnPlate-v0``).
"""

from __future__ import annotations

import difflib
from dataclasses import dataclass, field

import numpy as np

from t3vf_rl.envs.scene import BLOCK_HALF, PLATE_RADIUS, PLATE_TOP, ZONE_HALF

__all__ = [
    "SceneState",
    "TaskDef",
    "TASKS",
    "NOMINAL_LAYOUT",
    "GRIPPER_START",
    "get_task",
]

#: Nominal xy of every item (metres); episodes jitter these by +-JITTER.
NOMINAL_LAYOUT: dict[str, tuple[float, float]] = {
    "red": (-0.12, -0.05),
    "green": (0.0, -0.05),
    "blue": (0.12, -0.05),
    "plate": (-0.10, 0.10),
    "zone": (0.12, 0.10),
}
#: Half-width of the uniform initial-position jitter of clean episodes.
JITTER: float = 0.02
#: Clean initial gripper position (hand frame origin) and opening in [0, 1].
GRIPPER_START: tuple[float, float, float] = (0.0, 0.1, 0.1)


@dataclass
class SceneState:
    """True simulator state the predicates and experts read (world frame, metres).

    Attributes:
        blocks: block name -> centre position ``[3]``.
        plate: plate centre xy ``[2]``.
        zone: zone centre xy ``[2]``.
        grip: hand position ``[3]`` (the fingers' centre).
        finger: mean finger slide position in metres (0 closed, ``FINGER_MAX`` open).
    """

    blocks: dict[str, np.ndarray]
    plate: np.ndarray
    zone: np.ndarray
    grip: np.ndarray
    finger: float


def _on_plate(s: SceneState, obj: str) -> bool:
    p = s.blocks[obj]
    return bool(
        np.linalg.norm(p[:2] - s.plate) < PLATE_RADIUS - 0.015
        and abs(p[2] - (PLATE_TOP + BLOCK_HALF)) < 0.012
    )


def _in_zone(s: SceneState, obj: str) -> bool:
    p = s.blocks[obj]
    return bool(np.abs(p[:2] - s.zone).max() < ZONE_HALF - 0.01 and p[2] < BLOCK_HALF + 0.012)


def _stacked(s: SceneState, obj: str, base: str) -> bool:
    p, b = s.blocks[obj], s.blocks[base]
    dz = p[2] - b[2]
    return bool(np.linalg.norm(p[:2] - b[:2]) < 0.022 and 1.6 * BLOCK_HALF < dz < 2.5 * BLOCK_HALF)


def _lifted(s: SceneState, obj: str) -> bool:
    return bool(s.blocks[obj][2] > 0.10)


_TEMPLATES: dict[str, str] = {
    "place_plate": "put the {obj} block on the plate",
    "place_zone": "put the {obj} block in the yellow zone",
    "stack": "stack the {obj} block on the {target} block",
    "push": "push the {obj} block to the yellow zone",
    "lift": "pick up the {obj} block",
}


@dataclass(frozen=True)
class TaskDef:
    """One language-conditioned task.

    Attributes:
        name: registry name (snake_case).
        kind: ``"place_plate"``, ``"place_zone"``, ``"stack"``, ``"push"`` or ``"lift"``.
        obj: the block to move.
        target: ``"plate"``, ``"zone"``, a block name, or ``None`` (lift).
        horizon: episode length limit in control steps (10 Hz).

    Examples:
        >>> from t3vf_rl.envs import TASKS
        >>> TASKS["stack_green_on_red"].instruction
        'stack the green block on the red block'
    """

    name: str
    kind: str
    obj: str
    target: str | None
    horizon: int
    gym_name: str = field(default="")

    @property
    def instruction(self) -> str:
        """The canonical (clean) instruction."""
        return _TEMPLATES[self.kind].format(obj=self.obj, target=self.target)

    @property
    def gym_id(self) -> str:
        """The registered gymnasium id."""
        return f"t3vf_rl/{self.gym_name}-v0"

    def success(self, state: SceneState) -> bool:
        """The geometric success predicate."""
        if self.kind == "place_plate":
            return _on_plate(state, self.obj)
        if self.kind in ("place_zone", "push"):
            return _in_zone(state, self.obj)
        if self.kind == "stack":
            return _stacked(state, self.obj, self.target)
        return _lifted(state, self.obj)


def _camel(name: str) -> str:
    return "".join(w.capitalize() for w in name.split("_"))


def _make(name: str, kind: str, obj: str, target: str | None, horizon: int) -> TaskDef:
    return TaskDef(name, kind, obj, target, horizon, gym_name=_camel(name))


#: name -> :class:`TaskDef`. Horizons leave ~2x the expert's episode length.
TASKS: dict[str, TaskDef] = {
    t.name: t
    for t in (
        _make("put_red_on_plate", "place_plate", "red", "plate", 80),
        _make("put_blue_on_plate", "place_plate", "blue", "plate", 80),
        _make("put_green_in_zone", "place_zone", "green", "zone", 80),
        _make("stack_green_on_red", "stack", "green", "red", 80),
        _make("stack_blue_on_green", "stack", "blue", "green", 80),
        _make("push_blue_to_zone", "push", "blue", "zone", 60),
        _make("push_green_to_zone", "push", "green", "zone", 60),
        _make("lift_red", "lift", "red", None, 40),
    )
}


def get_task(name: str) -> TaskDef:
    """Look a task up by name, with a did-you-mean hint on a miss.

    Examples:
        >>> get_task("lift_red").horizon
        40
    """
    if isinstance(name, TaskDef):
        return name
    try:
        return TASKS[name]
    except (KeyError, TypeError):
        close = difflib.get_close_matches(str(name), TASKS, n=3)
        hint = f" Did you mean {close}?" if close else ""
        raise ValueError(f"Unknown task {name!r}.{hint} Expected one of {sorted(TASKS)}.") from None
