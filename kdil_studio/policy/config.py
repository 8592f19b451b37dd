"""Configuration of the keypoint diffusion policy: one dataclass, defaults with sources.

Sources cited below:

- [paper] Miao et al., Knowledge-Driven Imitation Learning, Implementation: "Policy"
  (20-step action trajectories, +-0.2 m / +-30 deg spatial augmentation, batch size 60,
  100 diffusion training steps, 20 DDIM inference steps) and "Execution" (open loop:
  keypoints from the first frame, live robot state).
- [DP] Chi et al., Diffusion Policy (RSS 2023 / IJRR 2024): conditional 1D U-Net with
  FiLM global conditioning, kernel 5, 8 groups, 256-d diffusion step embedding,
  squaredcos_cap_v2 betas, clip_sample, epsilon prediction, AdamW lr 1e-4 /
  weight decay 1e-6, cosine schedule with 500 warmup steps, EMA.
- [ours] choices of this repository where neither source says.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Literal

from kdil_studio.errors import InputError

ObsSource = Literal["fine", "coarse", "top1", "oracle"]
OBS_SOURCES: tuple[str, ...] = ("fine", "coarse", "top1", "oracle")

STATE_DIM = 10
"""Robot state / action: TCP position (3, m) + 6D rotation (6) + gripper width (1, m)."""


@dataclass
class PolicyConfig:
    """Everything that defines a policy and its training run (saved as ``config.json``)."""

    # ---- observation / action
    obs_source: ObsSource = "fine"
    """Where the keypoints come from: "fine" (ours), "coarse", "top1" (P3-PO-style
    baseline) or "oracle" (simulator ground truth; an upper bound only). [paper]"""
    n_keypoints: int = 0
    """K, the number of keypoints of all task templates concatenated (set from data)."""
    yaw_symmetric: tuple[tuple[int, ...], ...] = ()
    """Keypoint index groups (reference first) of the task's objects that look the same
    under any rotation about the vertical; the policy sees them in a canonical yaw
    (:mod:`kdil_studio.policy.symmetry`; set from the task and the data). [ours]"""
    horizon: int = 20
    """Length of the predicted action trajectory. [paper] "20-step action trajectories"."""
    n_action_steps: int = 8
    """Actions executed from each predicted chunk before re-planning. [DP] uses 8 with
    horizon 16; [ours] keeps 8 with horizon 20."""

    # ---- network [DP]
    down_dims: tuple[int, ...] = (256, 512)
    """Channels of the U-Net levels. [DP] code (the issue asks for (256, 512))."""
    kernel_size: int = 5
    n_groups: int = 8
    step_embed_dim: int = 256

    # ---- diffusion [paper] + [DP]
    num_train_timesteps: int = 100
    num_inference_steps: int = 20
    beta_schedule: str = "squaredcos_cap_v2"
    clip_sample: bool = True
    prediction_type: Literal["epsilon"] = "epsilon"

    # ---- optimisation [DP] unless noted
    lr: float = 1e-4
    weight_decay: float = 1e-6
    betas: tuple[float, float] = (0.95, 0.999)
    warmup_steps: int = 500
    batch_size: int = 60
    """[paper] "batch size of 60"."""
    use_ema: bool = False
    ema_decay: float = 0.999
    """[ours] a fixed-decay EMA (DP uses a warm-up power schedule up to 0.9999)."""
    grad_clip: float | None = None

    # ---- augmentation [paper]
    aug_translation: float = 0.2
    """Uniform translation in [-a, a] m on each of x, y, z. [paper] +-0.2 m."""
    aug_rotation_deg: float = 30.0
    """Uniform rotation in [-a, a] degrees about a vertical axis (the robot base z
    direction). [paper] says +-30 deg but not the axis; [ours] chooses base z (yaw), the
    axis along which tabletop layouts actually vary, so gravity-relative structure is kept."""
    aug_pivot: Literal["keypoints", "base"] = "keypoints"
    """Where the vertical rotation axis passes: the sample's keypoint centroid (default,
    keeps the scene in the workspace) or the base origin. [ours]"""
    augment: bool = True

    # ---- training bookkeeping [ours]
    checkpoint_every: int = 500
    log_every: int = 10

    def __post_init__(self) -> None:
        self.down_dims = tuple(int(d) for d in self.down_dims)
        self.yaw_symmetric = tuple(tuple(int(i) for i in g) for g in self.yaw_symmetric)
        self.betas = tuple(float(b) for b in self.betas)  # type: ignore[assignment]
        if self.obs_source not in OBS_SOURCES:
            raise InputError(f"obs_source must be one of {OBS_SOURCES}, got {self.obs_source!r}")
        if self.prediction_type != "epsilon":
            raise InputError("only prediction_type='epsilon' is supported")
        if not 1 <= self.n_action_steps <= self.horizon:
            raise InputError(f"n_action_steps must be in [1, horizon={self.horizon}], got {self.n_action_steps}")
        if len(self.down_dims) < 1:
            raise InputError("down_dims needs at least one level")
        for d in self.down_dims:
            if d % self.n_groups:
                raise InputError(f"every down_dims entry must be divisible by n_groups={self.n_groups}, got {d}")

    @property
    def obs_dim(self) -> int:
        """K*3 keypoint coordinates + 10 robot state + 1 progress."""
        return 3 * self.n_keypoints + STATE_DIM + 1

    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d["down_dims"] = list(self.down_dims)
        d["yaw_symmetric"] = [list(g) for g in self.yaw_symmetric]
        d["betas"] = list(self.betas)
        return d

    @staticmethod
    def from_dict(data: dict) -> PolicyConfig:
        names = {f.name for f in dataclasses.fields(PolicyConfig)}
        unknown = set(data) - names
        if unknown:
            raise InputError(f"unknown policy config fields: {sorted(unknown)}")
        return PolicyConfig(**data)

    def replace(self, **changes) -> PolicyConfig:
        return dataclasses.replace(self, **changes)


def tiny_config(**changes) -> PolicyConfig:
    """A small network for tests and smoke runs (down_dims (32, 64), 64-d step embedding)."""
    base = dict(down_dims=(32, 64), step_embed_dim=64, warmup_steps=10, batch_size=16,
                lr=1e-3, checkpoint_every=50)
    base.update(changes)
    return PolicyConfig(**base)

