"""What a session's task is: its object roles in order, which are yaw-symmetric, the robot
state layout, the simulator that can evaluate it, and which demonstrations are held out.

Stored in ``session.json`` (``"task"`` and ``"split"``, :mod:`kdil_studio.session.format`)
and copied into every run's ``run.json``. Matching, the policy and the studio read the
roles from here, never from the simulator; the simulator's three tasks are presets that
write a :class:`TaskSpec` (:mod:`kdil_studio.sim.presets`).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from kdil_studio.errors import FormatError, InputError
from kdil_studio.names import NAME_RE, check_name  # noqa: F401  (re-exported: the session's names)

STATE_LAYOUTS = {"tcp_pos_rot6d_gripper": 10}
"""Robot state / action layouts the policy reads, with their length: TCP position (3, m,
base frame) + 6D rotation (the first two columns of the rotation matrix) + gripper width (m)."""
DEFAULT_STATE_LAYOUT = "tcp_pos_rot6d_gripper"
MAX_ROLES = 8
"""Most object roles of a task."""
MAX_HELD_OUT = 100_000
"""Most entries in a held-out list."""


@dataclass(frozen=True)
class Role:
    """One object of the task; its template is ``templates/<name>.json``."""

    name: str
    yaw_symmetric: bool = False
    """The object looks the same under any rotation about the vertical (a plain disc or
    cylinder): its keypoints reach the policy in a canonical yaw (:mod:`kdil_studio.policy.symmetry`)."""


@dataclass(frozen=True)
class TaskSpec:
    """A session's task (module docstring)."""

    name: str
    roles: tuple[Role, ...]
    """In observation order: the policy sees the roles' keypoints concatenated in this order."""
    state_layout: str = DEFAULT_STATE_LAYOUT
    """One of :data:`STATE_LAYOUTS`."""
    simulator: str | None = None
    """The simulated task that can roll a policy of this task out (``mug``, ``tool``,
    ``drawer``), or None for a task known only from recordings (evaluated offline)."""

    def __post_init__(self) -> None:
        roles = tuple(self.roles)
        if not 1 <= len(roles) <= MAX_ROLES:
            raise InputError(f"a task needs 1 to {MAX_ROLES} object roles, got {len(roles)}")
        for r in roles:
            check_name(r.name, "role")
        names = [r.name for r in roles]
        if len(set(names)) != len(names):
            raise InputError(f"role names must differ, got {names}")
        object.__setattr__(self, "roles", roles)
        check_name(self.name, "task name")
        if self.state_layout not in STATE_LAYOUTS:
            raise InputError(f"state layout {self.state_layout!r} is not one of {', '.join(STATE_LAYOUTS)}")
        if self.simulator is not None:
            check_name(self.simulator, "simulator task")

    @property
    def role_names(self) -> list[str]:
        return [r.name for r in self.roles]

    @property
    def yaw_symmetric(self) -> list[str]:
        """Names of the yaw-symmetric roles, in roles order."""
        return [r.name for r in self.roles if r.yaw_symmetric]

    @property
    def state_dim(self) -> int:
        return STATE_LAYOUTS[self.state_layout]

    def to_dict(self) -> dict[str, Any]:
        return {"name": self.name, "roles": [{"name": r.name, "yaw_symmetric": r.yaw_symmetric} for r in self.roles],
                "state_layout": self.state_layout, "simulator": self.simulator}

    @staticmethod
    def from_dict(data: Any, where: str = "task") -> TaskSpec:
        """Inverse of :meth:`to_dict`; :class:`FormatError` names the bad field under ``where``."""
        if not isinstance(data, dict):
            raise FormatError(f"{where}: expected an object with name, roles, state_layout, simulator")
        extra = sorted(set(data) - {"name", "roles", "state_layout", "simulator"})
        if extra:
            raise FormatError(f"{where}.{extra[0]}: unknown field")
        roles = data.get("roles")
        if not isinstance(roles, list):
            raise FormatError(f"{where}.roles: expected a list of {{name, yaw_symmetric}}")
        parsed = []
        for i, r in enumerate(roles):
            if not isinstance(r, dict) or set(r) - {"name", "yaw_symmetric"} or not isinstance(
                    r.get("yaw_symmetric", False), bool):
                raise FormatError(f"{where}.roles[{i}]: expected {{name: text, yaw_symmetric: true|false}}")
            parsed.append(Role(r.get("name"), r.get("yaw_symmetric", False)))
        try:
            return TaskSpec(data.get("name"), tuple(parsed), data.get("state_layout", DEFAULT_STATE_LAYOUT),
                            data.get("simulator"))
        except InputError as exc:
            raise FormatError(f"{where}: {exc}") from None


@dataclass(frozen=True)
class EpisodeRef:
    """One episode of a session: its dataset (relative to the session folder) and index."""

    dataset: str
    episode: int

    def to_dict(self) -> dict[str, Any]:
        return {"dataset": self.dataset, "episode": self.episode}


@dataclass(frozen=True)
class Split:
    """Demonstrations kept out of training (for the offline evaluation), by reference or by
    the episode's recorded ``instance`` (a preset holds out the simulator's unseen objects)."""

    held_out_episodes: tuple[EpisodeRef, ...] = ()
    held_out_instances: tuple[str, ...] = field(default=())

    def holds_out(self, ref: EpisodeRef, meta: dict[str, Any]) -> bool:
        """Whether the episode ``ref`` with metadata ``meta`` is held out."""
        return ref in self.held_out_episodes or meta.get("instance") in self.held_out_instances

    def to_dict(self) -> dict[str, Any]:
        return {"held_out_episodes": [r.to_dict() for r in self.held_out_episodes],
                "held_out_instances": list(self.held_out_instances)}

    @staticmethod
    def from_dict(data: Any, where: str = "split") -> Split:
        if not isinstance(data, dict) or set(data) - {"held_out_episodes", "held_out_instances"}:
            raise FormatError(f"{where}: expected an object with held_out_episodes and held_out_instances")
        eps, inst = data.get("held_out_episodes", []), data.get("held_out_instances", [])
        if not isinstance(eps, list) or len(eps) > MAX_HELD_OUT:
            raise FormatError(f"{where}.held_out_episodes: expected a list of {{dataset, episode}}")
        refs = []
        for i, e in enumerate(eps):
            if not (isinstance(e, dict) and set(e) == {"dataset", "episode"} and isinstance(e["dataset"], str)
                    and e["dataset"] and isinstance(e["episode"], int) and not isinstance(e["episode"], bool)
                    and 0 <= e["episode"] <= 10**9 and len(e["dataset"]) <= 1024):
                raise FormatError(f"{where}.held_out_episodes[{i}]: expected {{dataset: text, episode: integer >= 0}}")
            refs.append(EpisodeRef(e["dataset"], e["episode"]))
        if not isinstance(inst, list) or len(inst) > MAX_HELD_OUT or not all(isinstance(x, str) and 0 < len(x) <= 64 for x in inst):
            raise FormatError(f"{where}.held_out_instances: expected a list of instance names")
        return Split(tuple(refs), tuple(inst))
