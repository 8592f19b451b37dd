"""The simulated tasks as session presets: what ``session new --preset``, ``sim generate --session``,
``kdil-studio demo`` and ``train --task`` on an undeclared session write into ``session.json``.

A preset is the task's :class:`~kdil_studio.session.task.TaskSpec` (its roles in the task's
order and their yaw symmetry, the simulator that can roll it out), the rig's
:data:`CLOUD` and a split that holds out the task's unseen instances (so a session trains
on the seen instance, as the paper's protocol does). Nothing below this floor asks the
simulator what a task is.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from kdil_studio.errors import InputError
from kdil_studio.geometry.cloud import Box
from kdil_studio.geometry.scene import CloudConfig
import kdil_studio.session.format as fmt
from kdil_studio.session.session import Session
from kdil_studio.session.store import open_or_create
from kdil_studio.session.task import Role, Split, TaskSpec
from kdil_studio.session.templates import DIR_NAME, draft_from_template, template_path

CLOUD = CloudConfig(Box(np.array([0.25, -0.36, -0.01], np.float32), np.array([0.95, 0.36, 0.28], np.float32)),
                    voxel=0.004, cameras=(), table="auto")
"""The simulated rig's cloud, metres: the spawn region (x 0.35-0.70, y ±0.25) grown by the
objects' reach (mug handle, tool half length, the drawer's cabinet up to 0.32 m deep behind
its front and 0.20 m tall); z stops below the gripper's fingertips at its home pose
(z ≥ 0.294). 4 mm voxels: 2.5 pixel footprints at 1 m, ~30-40k points with the table. The
same box and voxel as the matching benchmark's scenes (:mod:`kdil_studio.bench.scenes`)."""


def preset_names() -> list[str]:
    from kdil_studio.sim.objects.registry import TASKS

    return list(TASKS)


def preset_task(name: str) -> TaskSpec:
    """The :class:`TaskSpec` of simulated task ``name`` (mug, tool or drawer)."""
    from kdil_studio.sim.tasks import make_task

    if name not in preset_names():
        raise InputError(f"unknown preset {name!r}; presets: {', '.join(preset_names())}")
    task = make_task(name)
    return TaskSpec(name, tuple(Role(r, r in task.yaw_symmetric) for r in task.roles), simulator=name)


def preset_split(name: str) -> Split:
    """Holds out the unseen instances of task ``name``."""
    from kdil_studio.sim.objects.registry import list_instances

    return Split(held_out_instances=tuple(list_instances(name)["unseen"]))


def create_preset_session(session: str, preset: str, root: Path = Path("sessions"),
                          backend: dict[str, Any] | None = None) -> Session:
    """Open ``root/<session>``, or create it with the preset's task, cloud and split; a session
    that declares another task is refused, one that declares none gets the preset (:func:`apply_preset`)."""
    task = preset_task(preset)
    open_or_create(session, root, backend=backend, task=task, cloud=CLOUD, split=preset_split(preset))
    sess = Session.open(session, root)
    if sess.task is None:
        apply_preset(sess, preset)
    elif sess.task.name != task.name:
        raise InputError(f"session {session} declares task {sess.task.name!r}, not {preset!r}; pick another session")
    return Session.open(session, root)


def apply_preset(sess: Session, preset: str) -> list[str]:
    """Declare the preset's task in a session that declares none (one migrated from version 1),
    the way version 1 trained it: the preset's split, the rig's cloud when the session kept the
    version-1 default, and the shipped templates for roles without a template file
    (:func:`seed_templates`). Returns what it did, one line each."""
    if sess.task is not None:
        raise InputError(f"session {sess.name} already declares task {sess.task.name!r}")
    task = preset_task(preset)

    def change(d: dict) -> None:
        d["task"] = task.to_dict()
        d["split"] = preset_split(preset).to_dict()
        if d["cloud"] == fmt.DEFAULT_CLOUD:
            d["cloud"] = CLOUD.to_dict()

    sess.store.update(change)
    said = [f"session {sess.name} now declares the {preset} task (roles {', '.join(task.role_names)})"]
    return said + [f"{DIR_NAME}/{role}.json: the shipped {role} template (what version 1 trained on)"
                   for role in seed_templates(sess)]


def seed_templates(sess: Session) -> list[str]:
    """Give every role of the session's task without a template file the shipped template of its
    name (the file's bytes, and the draft when the draft is empty); returns those roles."""
    from kdil_studio.template.packaged import load_shipped, shipped_path

    seeded, drafts = [], {}
    for role in sess.require_task().role_names:
        path = template_path(sess.templates_dir, role)
        if path.exists():
            continue
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(f".{path.name}.tmp")
        tmp.write_bytes(shipped_path(role).read_bytes())
        tmp.replace(path)
        seeded.append(role)
        draft = sess.data["templates"].get(role)
        if draft is None or not draft["keypoints"]:
            drafts[role] = draft_from_template(load_shipped(role), f"shipped:{role}.json")
    if drafts:
        sess.store.update(lambda d: d["templates"].update(drafts))
    return seeded
