"""Named object instances per task: one "seen" (training) instance, several "unseen".

The paper trains on a single object per task and evaluates generalisation on others;
``list_instances(task)`` gives that split. Fresh random instances (for feature training)
come from :func:`random_instance`.
"""

from __future__ import annotations

import numpy as np

from kdil_studio.errors import NotFoundError
from kdil_studio.sim.objects.base import ObjectInstance
from kdil_studio.sim.objects.drawer import DRAWER_PRESETS, make_drawer, random_drawer_params
from kdil_studio.sim.objects.mug import MUG_PRESETS, make_coaster, make_mug, random_mug_params
from kdil_studio.sim.objects.tool import TOOL_PRESETS, make_holder, make_tool, random_tool_params

TASKS = ("mug", "tool", "drawer")

_SPLITS: dict[str, dict[str, list[str]]] = {
    "mug": {"seen": ["mug_classic"], "unseen": [n for n in MUG_PRESETS if n != "mug_classic"]},
    "tool": {"seen": ["tool_spatula_black"], "unseen": [n for n in TOOL_PRESETS if n != "tool_spatula_black"]},
    "drawer": {"seen": ["drawer_oak_bar"], "unseen": [n for n in DRAWER_PRESETS if n != "drawer_oak_bar"]},
}

_MAKERS = {"mug": (MUG_PRESETS, make_mug), "tool": (TOOL_PRESETS, make_tool), "drawer": (DRAWER_PRESETS, make_drawer)}
_RANDOM = {"mug": (random_mug_params, make_mug), "tool": (random_tool_params, make_tool),
           "drawer": (random_drawer_params, make_drawer)}


def list_instances(task: str) -> dict[str, list[str]]:
    """``{"seen": [name], "unseen": [names...]}`` for task "mug", "tool" or "drawer"."""
    if task not in _SPLITS:
        raise NotFoundError(f"unknown task {task!r}; choose one of {', '.join(TASKS)}")
    return {k: list(v) for k, v in _SPLITS[task].items()}


def get_instance(name: str) -> ObjectInstance:
    """The named instance (also "coaster" and "holder")."""
    if name == "coaster":
        return make_coaster()
    if name == "holder":
        return make_holder()
    for presets, make in _MAKERS.values():
        if name in presets:
            return make(name, presets[name])
    known = [n for presets, _ in _MAKERS.values() for n in presets]
    raise NotFoundError(f"unknown object instance {name!r}; known: {', '.join(known)}")


def random_instance(category: str, rng: np.random.Generator, name: str | None = None) -> ObjectInstance:
    """A freshly randomised instance of "mug", "tool" or "drawer" (shape and colors)."""
    if category not in _RANDOM:
        raise NotFoundError(f"unknown category {category!r}; choose one of {', '.join(TASKS)}")
    sample, make = _RANDOM[category]
    params = sample(rng)
    return make(name or f"{category}_random_{int(rng.integers(1 << 31))}", params)


def task_of(instance: ObjectInstance) -> str:
    """The task an instance's category belongs to."""
    return instance.category
