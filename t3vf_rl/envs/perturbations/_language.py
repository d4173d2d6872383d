"""The language dimension: rule-based paraphrases of a tabletop instruction (:func:`paraphrase`)."""

from __future__ import annotations

import numpy as np

from t3vf_rl.envs.tasks import TaskDef

_VOCAB: dict[str, dict[str, tuple[str, ...]]] = {
    "train": {
        "put": ("place", "move"),
        "stack": ("pile",),
        "push": ("shove", "nudge"),
        "pick up": ("lift", "grab"),
        "block": ("cube", "brick"),
        "plate": ("dish",),
        "yellow zone": ("yellow area", "golden patch"),
        "red": ("scarlet",),
        "green": ("lime",),
        "blue": ("navy",),
    },
    "eval": {
        "put": ("set", "transfer"),
        "stack": ("stack",),
        "push": ("slide", "drive"),
        "pick up": ("raise", "hoist"),
        "block": ("box", "square piece"),
        "plate": ("saucer",),
        "yellow zone": ("yellow square", "amber region"),
        "red": ("crimson",),
        "green": ("emerald",),
        "blue": ("azure",),
    },
}
# Level >= 4 describes the goal state indirectly ("... should end up ..."), wrapped in a
# verbose request; the wrappers differ between pools.
_VERBOSE: dict[str, tuple[str, ...]] = {
    "train": (
        "please make sure that {core}, thanks",
        "your job: {core}",
        "i would like it if {core}",
    ),
    "eval": (
        "could you see to it that {core}?",
        "the goal here is that {core}",
        "when you are done, {core}",
    ),
}
_DISTRACT: dict[str, tuple[str, ...]] = {
    "train": ("the table is a bit messy.", "no need to hurry.", "the lights are on."),
    "eval": (
        "there are other things on the table; ignore them.",
        "take your time.",
        "the room is quiet today.",
    ),
}


def _phrase_parts(task: TaskDef) -> tuple[str, str, str | None]:
    verb = {
        "place_plate": "put",
        "place_zone": "put",
        "stack": "stack",
        "push": "push",
        "lift": "pick up",
    }[task.kind]
    target = {
        "place_plate": "plate",
        "place_zone": "yellow zone",
        "push": "yellow zone",
        "stack": f"{task.target} block",
        "lift": None,
    }[task.kind]
    return verb, f"{task.obj} block", target


def paraphrase(task: TaskDef, level: int, pool: str, rng: np.random.Generator) -> str:
    """A rewording of ``task``'s instruction that keeps its goal (level 1-5).

    Examples:
        >>> import numpy as np
        >>> from t3vf_rl.envs import TASKS
        >>> paraphrase(TASKS["lift_red"], 2, "eval", np.random.default_rng(0))
        'hoist the red square piece'
    """
    vocab = _VOCAB[pool]

    def syn(word: str) -> str:
        options = vocab[word]
        return options[int(rng.integers(len(options)))]

    verb, obj, target = _phrase_parts(task)
    colour = obj.split()[0]
    verb_w = syn(verb)
    noun = syn("block") if level >= 2 else "block"
    col = syn(colour) if level >= 3 else colour
    obj_w = f"{col} {noun}"
    tgt_w = target
    if target is not None and level >= 3:
        if target.endswith("block"):
            tcol = target.split()[0]
            tgt_w = f"{syn(tcol)} {noun}"
        else:
            tgt_w = syn(target)
    elif target is not None and target.endswith("block") and level >= 2:
        tgt_w = f"{target.split()[0]} {noun}"
    prep = {
        "place_plate": "on",
        "place_zone": "in",
        "stack": "on top of",
        "push": "into",
        "lift": "",
    }[task.kind]
    if task.kind == "lift":
        core = f"{verb_w} the {obj_w}"
        if level >= 3:
            core = f"the {obj_w}: {verb_w} it off the table"
    else:
        core = f"{verb_w} the {obj_w} {prep} the {tgt_w}"
        if level >= 3:  # reorder: target first
            core = f"{prep} the {tgt_w}, {verb_w} the {obj_w}"
    if level >= 4:
        if task.kind == "lift":
            goal = f"the {obj_w} ends up held above the table"
        else:
            end = "on top of" if task.kind == "stack" else prep if prep != "into" else "inside"
            goal = f"the {obj_w} ends up {end} the {tgt_w}"
        if task.kind == "push":
            goal += f" (just {verb_w} it there)"
        tmpl = _VERBOSE[pool][int(rng.integers(len(_VERBOSE[pool])))]
        core = tmpl.format(core=goal)
    if level >= 5:
        clause = _DISTRACT[pool][int(rng.integers(len(_DISTRACT[pool])))]
        core = f"{clause} {core}"
    return core


