"""The object surface a template records (:attr:`kdil_studio.template.model.KnowledgeTemplate.surface`).

The surface is the template frame's object points around its keypoints: the points of the
object's mask (the studio's object, the segmentation's or a cluster's; the table is never in
it) inside the keypoints' bounding box grown by ``margin``. The box keeps a mask of several
objects to the one the keypoints are on. A dense cloud is thinned on a voxel grid until at most
``max_points`` are left.
"""

from __future__ import annotations

import numpy as np

from kdil_studio.errors import InputError
from kdil_studio.template.model import MAX_SURFACE

MARGIN_M = 0.01
"""Metres the keypoints' box grows by (keypoints sampled on an object lie up to a point's spacing inside its extent)."""
MAX_POINTS = 2048
"""Default cap of :func:`object_surface`: a mug seen from two cameras at 4 mm is ~1.5k points."""
FIRST_VOXEL_M = 0.004
"""The first voxel size tried when a surface has too many points; it grows by 25 % a step."""


def object_surface(points: np.ndarray, mask: np.ndarray, keypoints: np.ndarray, margin: float = MARGIN_M,
                   max_points: int = MAX_POINTS) -> np.ndarray | None:
    """(S, 3) float32 surface points, metres, S <= ``max_points``, or None when fewer than 3.

    Args:
        points: (N, 3) cloud positions, metres.
        mask: (N,) bool, the object's points.
        keypoints: (K, 3) keypoint positions, metres.
        margin: metres the keypoints' bounding box grows by.
        max_points: most points kept, in [3, :data:`MAX_SURFACE`]; above it, the points are
            averaged per voxel of a growing size.

    Raises:
        InputError: the shapes disagree or ``max_points`` is out of range.
    """
    points = np.asarray(points, dtype=np.float32)
    mask = np.asarray(mask, dtype=bool)
    keypoints = np.asarray(keypoints, dtype=np.float32)
    if points.ndim != 2 or points.shape[1] != 3 or mask.shape != (len(points),) or keypoints.ndim != 2 \
            or keypoints.shape[1] != 3 or not len(keypoints):
        raise InputError(f"expected (N, 3) points, (N,) mask and (K, 3) keypoints, got {points.shape}, {mask.shape}, "
                         f"{keypoints.shape}")
    if not 3 <= max_points <= MAX_SURFACE:
        raise InputError(f"max_points must be in [3, {MAX_SURFACE}], got {max_points}")
    low, high = keypoints.min(axis=0) - margin, keypoints.max(axis=0) + margin
    surface = points[mask & np.all((points >= low) & (points <= high), axis=1)]
    voxel = FIRST_VOXEL_M
    while len(surface) > max_points:
        cells, owner = np.unique(np.floor((surface - low) / voxel).astype(np.int64), axis=0, return_inverse=True)
        thinned = np.zeros((len(cells), 3), dtype=np.float64)
        np.add.at(thinned, owner.reshape(-1), surface)
        counts = np.bincount(owner.reshape(-1), minlength=len(cells))
        surface = (thinned / counts[:, None]).astype(np.float32)
        voxel *= 1.25
    return surface if len(surface) >= 3 else None
