"""How well a policy reproduces the first action chunk of its own demonstrations.

At t = 0 every episode starts from the same home pose and progress 0, so only the
keypoints tell the policy where to reach and how to turn the gripper. Later windows
can lean on the robot state (the gripper already points the right way from t ~ 25 on
in the mug demonstrations), and they dominate the training loss; a policy can reach a
low loss while it still ignores the keypoints. The error of the t = 0 chunk on the
training demonstrations, without augmentation, measures exactly that reading of the
keypoints. It does not predict success on its own: later re-plans, with the state,
correct part of a first-chunk error (see the README's "Reading a run").
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np
import torch

from kdil_studio.geometry.transforms import rotation_from_6d

if TYPE_CHECKING:  # pragma: no cover  (the log readers below need no diffusers import)
    from kdil_studio.policy.dataset import WindowSampler
    from kdil_studio.policy.diffusion import KeypointDiffusionPolicy

FIT_KEYS = ("t0_pos_mm", "t0_rot_deg", "t0_rot_deg_max")
"""The keys :func:`first_chunk_error` returns (and ``metrics.jsonl`` holds at checkpoints)."""


def rotation_angle_deg(a6: np.ndarray, b6: np.ndarray) -> np.ndarray:
    """Angle (degrees) between the rotations of 6D vectors ``a6`` and ``b6`` (..., 6) -> (...)."""
    ra, rb = rotation_from_6d(np.asarray(a6, np.float64)), rotation_from_6d(np.asarray(b6, np.float64))
    cos = (np.einsum("...ij,...ij->...", ra, rb) - 1.0) / 2.0
    return np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))


def first_chunk_error(policy: KeypointDiffusionPolicy, sampler: WindowSampler, max_episodes: int = 16,
                      seed: int = 0) -> dict[str, float]:
    """Error of the policy's t = 0 chunk against the demonstrations' actions 0..H-1.

    Args:
        policy: the policy (its device is used; the call does not touch any training RNG).
        sampler: the demonstrations' windows (horizon = the policy's); the t = 0 windows
            of the first ``max_episodes`` episodes are used, actions padded as in training.
        seed: seeds the denoising noise.

    Returns:
        ``{"t0_pos_mm", "t0_rot_deg"}``: the median over episodes of the mean over the H
        steps of the position error (mm) and of the rotation angle error (degrees), and
        ``"t0_rot_deg_max"``, the largest per-episode mean rotation error.
    """
    first = sampler.gather(sampler.episode_starts()[:max_episodes])
    device = next(policy.parameters()).device
    kp, state, progress = (torch.from_numpy(first[k]).to(device) for k in ("keypoints", "state", "progress"))
    gen = torch.Generator(device=device).manual_seed(int(seed))
    pred = policy.predict_action_batch(kp, state, progress, generator=gen).cpu().numpy()
    target = first["actions"]
    pos = np.linalg.norm(pred[..., :3] - target[..., :3], axis=-1).mean(axis=1) * 1000.0
    rot = rotation_angle_deg(pred[..., 3:9], target[..., 3:9]).mean(axis=1)
    return dict(zip(FIT_KEYS, (float(np.median(pos)), float(np.median(rot)), float(rot.max()))))


def latest_fit(rows: list[dict]) -> dict[str, float] | None:
    """The last :data:`FIT_KEYS` values among ``metrics.jsonl`` rows, or None when none has them."""
    return next(({k: r[k] for k in FIT_KEYS} for r in reversed(rows) if all(k in r for k in FIT_KEYS)), None)


def describe_fit(fit: dict[str, float]) -> str:
    """One line for people: ``first chunk on the demos: 12 mm, 4° (worst 9°)``."""
    return (f"first chunk on the demos: {fit['t0_pos_mm']:.0f} mm, {fit['t0_rot_deg']:.0f}° "
            f"(worst {fit['t0_rot_deg_max']:.0f}°)")
