"""Keypoints of objects that look the same under any rotation about the vertical.

A round, plain object (the mug task's coaster disc, the tool task's holder cylinder)
has no visible yaw: its template's edge keypoints match anywhere on the rim, so their
positions vary from episode to episode with the matching, not with the scene (fine
matching on 10 mug-task scenes: the coaster's edges off by up to 12 cm, its centre by
under 2 cm). The policy gets such a group in a canonical yaw instead: rotated about the
vertical axis (robot base z) through the group's centroid until its reference keypoint
lies in the +x direction from the centroid. What remains is what can be seen — the
centroid, the rim's radius and height, and the keypoints' cyclic order (kept by coarse
and fine matching, which move the template rigidly; top1 matches each keypoint on its
own) — for every source (oracle, top1, coarse, fine) alike.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch

from kdil_studio.errors import InputError

REFERENCE_FRACTION = 0.5
"""The reference keypoint is the group's first whose horizontal distance from the
centroid is at least this fraction of the group's largest (so never a centre point)."""


def symmetric_groups(keypoint_roles: Sequence[str], roles: Sequence[str], keypoints: np.ndarray
                     ) -> tuple[tuple[int, ...], ...]:
    """Index groups of the keypoints of ``roles``, reference first, from one set of positions.

    Args:
        keypoint_roles: the role of each of the K keypoints, in observation order.
        roles: the yaw-symmetric roles (:attr:`kdil_studio.sim.tasks.Task.yaw_symmetric`).
        keypoints: (K, 3) positions in that order, metres (the templates' own, or a training
            episode's first frame), which pick each group's reference keypoint.

    Returns:
        One tuple per role: the role's keypoint indices, its reference keypoint first,
        the others in observation order.
    """
    kp = np.asarray(keypoints, dtype=np.float64)
    if kp.shape != (len(keypoint_roles), 3):
        raise InputError(f"keypoints must be ({len(keypoint_roles)}, 3), got {kp.shape}")
    groups = []
    for role in roles:
        idx = [i for i, r in enumerate(keypoint_roles) if r == role]
        if len(idx) < 2:
            raise InputError(f"the yaw-symmetric role {role!r} needs >= 2 keypoints, has {len(idx)}")
        radius = np.linalg.norm(kp[idx, :2] - kp[idx, :2].mean(axis=0), axis=1)
        if radius.max() <= 0:
            raise InputError(f"the keypoints of {role!r} all lie on one vertical line; no yaw to fix")
        ref = idx[int(np.flatnonzero(radius >= REFERENCE_FRACTION * radius.max())[0])]
        groups.append((ref, *[i for i in idx if i != ref]))
    return tuple(groups)


def canonical_yaw(keypoints: torch.Tensor, groups: Sequence[Sequence[int]]) -> torch.Tensor:
    """Keypoints (B, K, 3) with every group turned to its canonical yaw (module docstring).

    Each group (indices, reference first) is rotated about the vertical through its
    centroid so that the reference's horizontal offset from the centroid points along +x;
    the centroid, heights and distances are kept, the other keypoints are unchanged.
    """
    if not groups:
        return keypoints
    out = keypoints.clone()
    for group in groups:
        idx = torch.as_tensor(list(group), dtype=torch.long, device=keypoints.device)
        pts = keypoints[:, idx]
        centre = pts.mean(dim=1, keepdim=True)
        d = pts - centre
        angle = torch.atan2(d[:, 0, 1], d[:, 0, 0])[:, None]
        c, s = torch.cos(angle), torch.sin(angle)
        x = c * d[..., 0] + s * d[..., 1]
        y = -s * d[..., 0] + c * d[..., 1]
        out[:, idx] = centre + torch.stack([x, y, d[..., 2]], dim=-1)
    return out
