"""Spatial augmentation: one random rigid transform per sample, applied consistently.

[paper] Implementation, "Policy": "we apply spatial augmentations with +-0.2 m
translations and +-30 deg rotations on both keypoint coordinates and end-effector
poses". The paper does not name the rotation axis; we rotate about a vertical axis
(the robot base z axis direction), through the centroid of the sample's keypoints by
default (``pivot="keypoints"``) so the scene stays near the workspace, or through the
base origin (``pivot="base"``). The same transform moves the keypoints, the robot
state's pose and every action's pose of the sample; gripper widths are untouched.

Poses use the state/action layout: position (3) + 6D rotation (6, the first two
columns of the rotation matrix) + gripper width (1). A rigid map x -> R x + t sends a
pose (p, [c1, c2], w) to (R p + t, [R c1, R c2], w).
"""

from __future__ import annotations

import numpy as np

from kdil_studio.errors import InputError


def sample_rigid(rng: np.random.Generator, batch: int, translation: float | tuple[float, float, float] = 0.2,
                 rotation_deg: float = 30.0, pivots: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Draw ``batch`` rigid transforms: yaw in [-rotation_deg, rotation_deg] about a vertical
    axis through ``pivots`` (B, 3) (default: the base origin), then a translation uniform in
    [-a, a] per axis.

    Returns:
        R (B, 3, 3) float32 and t (B, 3) float32 with x' = R x + t.
    """
    trans = np.broadcast_to(np.asarray(translation, dtype=np.float64), (3,))
    ang = np.deg2rad(rotation_deg) * rng.uniform(-1.0, 1.0, size=batch)
    dt = rng.uniform(-1.0, 1.0, size=(batch, 3)) * trans
    c, s = np.cos(ang), np.sin(ang)
    R = np.zeros((batch, 3, 3))
    R[:, 0, 0], R[:, 0, 1], R[:, 1, 0], R[:, 1, 1], R[:, 2, 2] = c, -s, s, c, 1.0
    if pivots is None:
        t = dt
    else:
        p = np.asarray(pivots, dtype=np.float64).reshape(batch, 3)
        t = p - np.einsum("bij,bj->bi", R, p) + dt
    return R.astype(np.float32), t.astype(np.float32)


def transform_points(R: np.ndarray, t: np.ndarray, points: np.ndarray) -> np.ndarray:
    """(B, 3, 3), (B, 3), points (B, N, 3) -> (B, N, 3) float32."""
    return (np.einsum("bij,bnj->bni", R, points) + t[:, None, :]).astype(np.float32)


def transform_poses(R: np.ndarray, t: np.ndarray, poses: np.ndarray) -> np.ndarray:
    """Apply x -> R x + t to poses (B, N, 10) (position, 6D rotation, width) -> (B, N, 10)."""
    if poses.shape[-1] != 10:
        raise InputError(f"poses must have 10 columns (pos 3 + rot6d 6 + width 1), got {poses.shape}")
    out = np.empty(poses.shape, dtype=np.float32)
    out[..., 0:3] = transform_points(R, t, poses[..., 0:3])
    out[..., 3:6] = np.einsum("bij,bnj->bni", R, poses[..., 3:6])
    out[..., 6:9] = np.einsum("bij,bnj->bni", R, poses[..., 6:9])
    out[..., 9] = poses[..., 9]
    return out


def augment_batch(rng: np.random.Generator, keypoints: np.ndarray, state: np.ndarray, actions: np.ndarray,
                  translation: float = 0.2, rotation_deg: float = 30.0,
                  pivot: str = "keypoints") -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One random rigid transform per sample applied to keypoints, state and actions.

    Args:
        rng: the randomness (one draw per call, reproducible).
        keypoints: (B, K, 3) base-frame keypoints.
        state: (B, 10) robot states.
        actions: (B, H, 10) action chunks.
        pivot: "keypoints" (vertical axis through each sample's keypoint centroid) or "base".

    Returns:
        keypoints (B, K, 3), state (B, 10), actions (B, H, 10), all float32.
    """
    B = keypoints.shape[0]
    if pivot == "keypoints":
        pivots = keypoints.mean(axis=1)
    elif pivot == "base":
        pivots = None
    else:
        raise InputError(f"pivot must be 'keypoints' or 'base', got {pivot!r}")
    R, t = sample_rigid(rng, B, translation, rotation_deg, pivots)
    return (transform_points(R, t, keypoints),
            transform_poses(R, t, state[:, None, :])[:, 0],
            transform_poses(R, t, actions))
