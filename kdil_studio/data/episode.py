"""One recorded episode in memory: what a simulator or robot hands to the dataset writer."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from kdil_studio.geometry.camera import Camera

CONTROL_HZ = 10
"""Control rate of recorded episodes and of the policy, steps per second (one frame per step)."""


@dataclass
class Episode:
    """A demonstration or rollout of T control steps (10 Hz).

    ``frames`` holds per-step arrays whose first axis is T:

    - ``state``: (T, 10) float32 — end-effector position (3, m) + 6D rotation (6) +
      gripper width (1, m), robot base frame.
    - ``action``: (T, 10) float32 — the target state for the next step, same layout.
    - ``<camera>/rgb``: (T, H, W, 3) uint8; ``<camera>/depth``: (T, H, W) uint16 mm
      (0 = invalid); ``<camera>/segmentation``: (T, H, W) int16 object index
      (-1 = background/table/robot, else the index into ``objects``).
    - ``object_pose``: (T, n_objects, 4, 4) float32 ground-truth poses in the base frame.
    - ``keypoints_gt``: (T, n_keypoints, 3) float32 ground-truth semantic keypoints in
      the base frame (evaluation and the oracle baseline only, never a method input).
    """

    task: str
    """"mug", "tool" or "drawer"."""
    instance: str
    """Name of the object instance manipulated (the main object of the task)."""
    seed: int
    """Seed of the initial-state randomisation."""
    cameras: list[Camera]
    """Cameras in the order their frames are keyed."""
    objects: list[str]
    """Task object names in a fixed order (mug task: coaster, mug)."""
    keypoint_names: list[str]
    """Names of the columns of ``frames["keypoints_gt"]``."""
    frames: dict[str, np.ndarray]
    """Per-step arrays keyed as in the class docstring."""
    success: bool
    """Whether the task succeeded (read from the physics state)."""
    params: dict = field(default_factory=dict)
    """Instance parameters (JSON-serialisable) for provenance."""

    @property
    def length(self) -> int:
        return int(self.frames["state"].shape[0])
