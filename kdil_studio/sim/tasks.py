"""The three tasks: which objects, how they are laid out, and success read from physics.

Each task names its objects in a fixed order (mug: coaster, mug; tool: holder, tool;
drawer: drawer), samples an initial layout from a seed, watches every control step for
the grasp the task demands (``update``), and judges the end state (``success``,
``failure``). All judgements read the MuJoCo state (poses, joint positions, contacts).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

from kdil_studio.errors import NotFoundError
from kdil_studio.sim.objects.base import ObjectInstance
from kdil_studio.sim.objects.mug import make_coaster
from kdil_studio.sim.objects.tool import make_holder

if TYPE_CHECKING:  # pragma: no cover
    from kdil_studio.sim.world import SimEnv

UPRIGHT_DEG = 15.0
"""Mug success: its axis within 15 degrees of vertical (issue spec)."""
TIPPED_DEG = 45.0
"""Mug failure: tilted more than this while not held (irreversible)."""
DRAWER_OPEN_M = 0.03
"""Drawer success: opened by more than 3 cm (paper, Evaluation Protocols)."""
TOOL_CENTRE_TOL_M = 0.035
"""Tool grasp counts as "near its centre" within this distance along the tool."""
TOOL_HANDLE_DOWN_MIN_COS = 0.5
"""Tool in holder: handle-to-head axis at most 60 degrees from vertical (leaning on the rim)."""

# spawn region (lead's convention): x in [0.35, 0.70], y in [-0.25, 0.25]
X_RANGE = (0.35, 0.70)
Y_RANGE = (-0.25, 0.25)


@dataclass
class Layout:
    """Initial placement: role -> (position (3,), yaw rad) on the table."""

    placements: dict[str, tuple[np.ndarray, float]] = field(default_factory=dict)


def _sample_xy(rng, margin: float) -> np.ndarray:
    return np.array([rng.uniform(X_RANGE[0] + margin, X_RANGE[1] - margin),
                     rng.uniform(Y_RANGE[0] + margin, Y_RANGE[1] - margin)])


class Task:
    """Base class of a task definition (stateless apart from the per-episode grasp log)."""

    name: str = ""
    roles: tuple[str, ...] = ()
    main_role: str = ""
    yaw_symmetric: tuple[str, ...] = ()
    """Roles that look the same under any rotation about the vertical (a plain disc or
    cylinder): their keypoints reach the policy in a canonical yaw (:mod:`kdil_studio.policy.symmetry`)."""

    def __init__(self) -> None:
        self.grasp_ok = False

    def objects(self, instance: ObjectInstance) -> list[ObjectInstance]:
        raise NotImplementedError

    def sample_layout(self, rng: np.random.Generator, objects: list[ObjectInstance]) -> Layout:
        raise NotImplementedError

    def reset_log(self) -> None:
        self.grasp_ok = False

    def update(self, env: "SimEnv") -> None:
        """Called after every control step: records the grasp the task asks for."""

    def success(self, env: "SimEnv") -> bool:
        raise NotImplementedError

    def failure(self, env: "SimEnv") -> str | None:
        return None


def _tilt_cos(env: "SimEnv", role: str) -> float:
    return float(env.body_pose(role)[2, 2])


class MugTask(Task):
    """Grasp the mug by its handle, stand it upright (15 deg) on the coaster, release."""

    name = "mug"
    roles = ("coaster", "mug")
    main_role = "mug"
    yaw_symmetric = ("coaster",)

    def objects(self, instance):
        if instance.category != "mug":
            raise NotFoundError(f"the mug task needs a mug instance, got {instance.name!r} ({instance.category})")
        return [make_coaster(), instance]

    def sample_layout(self, rng, objects):
        coaster, mug = objects
        mug_xy = _sample_xy(rng, 0.07)
        for _ in range(1000):
            c_xy = _sample_xy(rng, 0.07)
            if np.linalg.norm(c_xy - mug_xy) > 0.17:
                break
        return Layout({
            "coaster": (np.array([*c_xy, 0.0]), float(rng.uniform(-np.pi, np.pi))),
            "mug": (np.array([*mug_xy, 0.0005]), float(rng.uniform(-np.pi, np.pi))),
        })

    def update(self, env):
        if self.grasp_ok:
            return
        left, right = env.finger_contacts("mug")
        if not left or not right or env.touching("mug", "table") or env.touching("mug", "coaster"):
            return
        handle = env.part_geoms("mug", "handle")
        self.grasp_ok = bool(left & handle) and bool(right & handle)

    def placed_upright(self, env) -> bool:
        """Upright within 15 deg, touching the coaster, not touching the gripper."""
        upright = _tilt_cos(env, "mug") >= np.cos(np.radians(UPRIGHT_DEG))
        left, right = env.finger_contacts("mug")
        released = not left and not right and not env.touching("mug", "gripper")
        return bool(upright and env.touching("mug", "coaster") and released)

    def success(self, env):
        return self.grasp_ok and self.placed_upright(env)

    def failure(self, env):
        z = env.body_pose("mug")[2, 3]
        if z < -0.05:
            return "mug fell off the table"
        left, right = env.finger_contacts("mug")
        if not left and not right and _tilt_cos(env, "mug") < np.cos(np.radians(TIPPED_DEG)):
            return "mug tipped over"
        return None


class ToolTask(Task):
    """Grasp the tool near its centre and insert it into the holder handle first."""

    name = "tool"
    roles = ("holder", "tool")
    main_role = "tool"
    yaw_symmetric = ("holder",)

    def objects(self, instance):
        if instance.category != "tool":
            raise NotFoundError(f"the tool task needs a tool instance, got {instance.name!r} ({instance.category})")
        return [make_holder(), instance]

    def sample_layout(self, rng, objects):
        holder, tool = objects
        half = (tool.params["handle_length"] + tool.params["head_length"]) / 2
        tool_xy = _sample_xy(rng, 0.06)
        yaw = float(rng.uniform(-np.pi, np.pi))
        u = np.array([np.cos(yaw), np.sin(yaw)])
        for _ in range(1000):
            h_xy = _sample_xy(rng, 0.05)
            d = h_xy - tool_xy
            along = np.clip(d @ u, -half, half)
            if np.linalg.norm(d - along * u) > 0.11 and np.linalg.norm(d) > 0.15:
                break
        return Layout({
            "holder": (np.array([*h_xy, 0.0]), float(rng.uniform(-np.pi, np.pi))),
            "tool": (np.array([*tool_xy, 0.0005]), yaw),
        })

    def update(self, env):
        if self.grasp_ok:
            return
        left, right = env.finger_contacts("tool")
        if not left or not right or env.touching("tool", "table") or env.touching("tool", "holder"):
            return
        # grasp point: midpoint of the two finger pads, in the tool frame
        tcp = env.tcp_pose()[:3, 3]
        pose = env.body_pose("tool")
        x_local = (pose[:3, :3].T @ (tcp - pose[:3, 3]))[0]
        self.grasp_ok = abs(float(x_local)) <= TOOL_CENTRE_TOL_M

    def inserted_handle_down(self, env) -> bool:
        """Handle end inside the holder, head above its rim, axis within 60 deg of up, released."""
        kp = env.keypoints_dict()
        holder = env.body_pose("holder")
        h = env.objects[0].params
        end_h = holder[:3, :3].T @ (kp["tool/handle_end"] - holder[:3, 3])
        tip_h = holder[:3, :3].T @ (kp["tool/head_tip"] - holder[:3, 3])
        inside = np.linalg.norm(end_h[:2]) < h["radius"] and end_h[2] < h["height"]
        axis = kp["tool/head_tip"] - kp["tool/handle_end"]
        up = axis[2] / np.linalg.norm(axis) >= TOOL_HANDLE_DOWN_MIN_COS
        left, right = env.finger_contacts("tool")
        released = not left and not right
        return bool(inside and tip_h[2] > h["height"] and up and released)

    def success(self, env):
        return self.grasp_ok and self.inserted_handle_down(env)

    def failure(self, env):
        if env.body_pose("tool")[2, 3] < -0.05:
            return "tool fell off the table"
        return None


class DrawerTask(Task):
    """Open the drawer by more than 3 cm."""

    name = "drawer"
    roles = ("drawer",)
    main_role = "drawer"

    def objects(self, instance):
        if instance.category != "drawer":
            raise NotFoundError(f"the drawer task needs a drawer instance, got {instance.name!r} ({instance.category})")
        return [instance]

    def sample_layout(self, rng, objects):
        xy = np.array([rng.uniform(0.42, 0.52), rng.uniform(0.0, 0.12)])
        # the drawer front (+x of the object) faces between the front camera (+x) and the
        # side camera (-y), +-20 deg, so both cameras see the handle the policy must find
        yaw = float(-np.pi / 4 + rng.uniform(-0.35, 0.35))
        return Layout({"drawer": (np.array([*xy, 0.0]), yaw)})

    def success(self, env):
        return env.drawer_opening() > DRAWER_OPEN_M


TASK_CLASSES = {"mug": MugTask, "tool": ToolTask, "drawer": DrawerTask}


def make_task(name: str) -> Task:
    if name not in TASK_CLASSES:
        raise NotFoundError(f"unknown task {name!r}; choose one of {', '.join(TASK_CLASSES)}")
    return TASK_CLASSES[name]()
