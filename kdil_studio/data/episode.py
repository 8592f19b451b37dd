"""One recorded episode in memory: what a simulator, a robot or an importer hands to the dataset writer."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from kdil_studio.errors import InputError
from kdil_studio.geometry.camera import Camera

CONTROL_HZ = 10
"""Control rate of recorded episodes and of the policy, steps per second (one frame per step)."""


@dataclass
class Episode:
    """A demonstration, a rollout or a set of recorded frames, T steps.

    ``frames`` holds per-step arrays whose first axis is T; every key is optional, but an
    episode has at least one (the dataset layout is in :mod:`kdil_studio.data.dataset`):

    - ``state``: (T, 10) float32 — end-effector position (3, m) + 6D rotation (6) +
      gripper width (1, m), robot base frame.
    - ``action``: (T, 10) float32 — the target state for the next step, same layout.
    - ``timestamp``: (T,) float64 seconds, strictly increasing (absent: 1 / CONTROL_HZ apart).
    - ``<camera>/rgb``: (T, H, W, 3) uint8; ``<camera>/depth``: (T, H, W) uint16 mm
      (0 = invalid); ``<camera>/segmentation``: (T, H, W) int16 object index
      (-1 = background/table/robot, else the index into ``objects``).
    - ``object_pose``: (T, n_objects, 4, 4) float32 ground-truth poses in the base frame.
    - ``keypoints_gt``: (T, n_keypoints, 3) float32 ground-truth semantic keypoints in
      the base frame (evaluation and the oracle baseline only, never a method input).

    The simulator fills every field; an import leaves unknown ones None.
    """

    cameras: list[Camera]
    """Cameras (intrinsics, ``T_base_cam``) in the order their frames are keyed."""
    frames: dict[str, np.ndarray]
    """Per-step arrays keyed as in the class docstring."""
    objects: list[str] = field(default_factory=list)
    """Object role names in a fixed order (mug task: coaster, mug): the task's roles; [] when unknown."""
    task: str | None = None
    """Task name ("mug", "tool", "drawer" in the simulator)."""
    instance: str | None = None
    """Name of the object instance manipulated (the main object of the task)."""
    seed: int | None = None
    """Seed of the initial-state randomisation."""
    keypoint_names: list[str] | None = None
    """Names of the columns of ``frames["keypoints_gt"]``."""
    success: bool | None = None
    """Whether the task succeeded (None: not recorded; counted as a success)."""
    params: dict | None = None
    """Instance parameters (JSON-serialisable) for provenance."""
    source: dict | None = None
    """Where an imported episode came from: ``{"format", "path", "id"}`` (JSON-serialisable)."""

    @property
    def length(self) -> int:
        """T, the first axis of the frame arrays (``state``'s when there is one)."""
        if not self.frames:
            raise InputError("episode has no frame keys")
        first = self.frames["state"] if "state" in self.frames else next(iter(self.frames.values()))
        shape = np.shape(first)
        return int(shape[0]) if shape else 0
