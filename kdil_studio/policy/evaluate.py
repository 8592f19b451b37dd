"""Offline evaluation on held-out demonstrations: how far the policy's actions are from what the
demonstrator did, for a task with no simulator to roll it out in.

At every re-plan point of a held-out episode (t = 0, n, 2n ... with n = ``n_action_steps``)
the policy predicts a chunk from the episode's own first-frame keypoints, the recorded
state at t and the progress t / T, exactly as it would execute; its first n actions — the
ones it would execute — are compared with the recorded actions t .. t + n - 1 (padded past
the end like in training). Reported: the mean TCP position error (mm), rotation error
(degrees) and gripper width error (mm) over those actions, and the first-chunk error of
the held-out episodes (:func:`kdil_studio.policy.fitcheck.first_chunk_error`: the t = 0
chunk, where only the keypoints say where to go). Written by training into
``metrics.jsonl`` at every checkpoint and into ``checkpoints/eval.json``.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np
import torch

from kdil_studio.policy.dataset import PolicyEpisode, WindowSampler
from kdil_studio.policy.fitcheck import first_chunk_error, rotation_angle_deg

if TYPE_CHECKING:
    from kdil_studio.policy.diffusion import KeypointDiffusionPolicy

EVAL_KEYS = ("heldout_pos_mm", "heldout_rot_deg", "heldout_grip_mm", "heldout_t0_pos_mm", "heldout_t0_rot_deg")
"""The keys :func:`heldout_error` returns."""
MAX_WINDOWS = 64
"""Re-plan windows evaluated at most (spread evenly over the held-out episodes' windows)."""


def replan_windows(sampler: WindowSampler, every: int, limit: int = MAX_WINDOWS) -> np.ndarray:
    """Indices of the windows at t = 0, every, 2 every ... of each episode; at most ``limit``,
    spread evenly (first and last kept)."""
    idx = np.flatnonzero(sampler.steps % every == 0)
    if len(idx) > limit:
        idx = idx[np.round(np.linspace(0, len(idx) - 1, limit)).astype(np.int64)]
    return idx


def heldout_error(policy: KeypointDiffusionPolicy, episodes: list[PolicyEpisode], seed: int = 0) -> dict[str, float]:
    """The offline evaluation of ``policy`` on ``episodes`` (module docstring): :data:`EVAL_KEYS`.

    Args:
        policy: the policy (its device is used; no training RNG is touched).
        episodes: held-out demonstrations (first-frame keypoints, states, actions).
        seed: seeds the denoising noise.
    """
    cfg = policy.config
    sampler = WindowSampler(episodes, cfg.horizon)
    w = sampler.gather(replan_windows(sampler, cfg.n_action_steps))
    device = next(policy.parameters()).device
    kp, state, progress = (torch.from_numpy(w[k]).to(device) for k in ("keypoints", "state", "progress"))
    gen = torch.Generator(device=device).manual_seed(int(seed))
    pred = policy.predict_action_batch(kp, state, progress, generator=gen).cpu().numpy()[:, :cfg.n_action_steps]
    target = w["actions"][:, :cfg.n_action_steps]
    pos = np.linalg.norm(pred[..., :3] - target[..., :3], axis=-1) * 1000.0
    rot = rotation_angle_deg(pred[..., 3:9], target[..., 3:9])
    grip = np.abs(pred[..., 9] - target[..., 9]) * 1000.0
    t0 = first_chunk_error(policy, sampler, max_episodes=len(episodes), seed=seed)
    return dict(zip(EVAL_KEYS, (float(pos.mean()), float(rot.mean()), float(grip.mean()),
                                t0["t0_pos_mm"], t0["t0_rot_deg"])))


def describe_heldout(row: dict[str, float]) -> str:
    """One line for people: ``held-out actions: 14 mm, 6°, gripper 3 mm; first chunk 30 mm, 9°``."""
    return (f"held-out actions: {row['heldout_pos_mm']:.0f} mm, {row['heldout_rot_deg']:.0f}°, gripper "
            f"{row['heldout_grip_mm']:.0f} mm; first chunk {row['heldout_t0_pos_mm']:.0f} mm, "
            f"{row['heldout_t0_rot_deg']:.0f}°")
