"""Semantic keypoint sampling (paper, "Semantic Keypoint Sampling"): farthest point sampling
over position + color + feature inside the object's mask.

Position-only farthest point sampling spreads keypoints over the object's extreme
points and misses small but critical parts that lie inside the bounding box, such as a
mug's rim or a drawer's handle. Adding color and semantic feature to the sampling space
makes such a part "far" from everything else, so it gets a keypoint.
"""

from __future__ import annotations

import numpy as np

from kdil_studio.errors import InputError
from kdil_studio.geometry.cloud import SemanticCloud

DEFAULT_WEIGHTS: tuple[float, float, float] = (1.0, 0.5, 1.0)
"""(position, color, feature) weights of :func:`joint_space`.

With the normalisation of :func:`joint_space` each block's distances span about [0, 1]
(color up to sqrt(3)): position and feature count equally, so a keypoint lands on every
semantically distinct part as well as on the object's extremes; color is halved because
it also changes with lighting and texture, which the paper's features are robust to.
"""

_BLOCK_ROWS = 65536
"""Rows per block when computing distances, bounding the temporary to (65536, F)."""


def farthest_point_sampling(
    x: np.ndarray,
    k: int,
    start: int | None = None,
    rng: np.random.Generator | None = None,
) -> np.ndarray:
    """Greedy farthest point sampling in Euclidean space.

    Each step picks the point whose distance to the nearest already-picked point is
    largest (the first such point on ties). Runs k steps of O(N F) vector work and keeps
    one (N,) float32 min-distance array (no N x N or N x k matrix).

    Args:
        x: (N, F) points, any float dtype (computed in float32).
        k: number of points to pick, 1 <= k <= N.
        start: index of the first pick; if None it is drawn from ``rng``, or 0 if
            ``rng`` is None too.
        rng: generator for the first pick when ``start`` is None.

    Returns:
        (k,) int64 distinct indices into ``x``, in picking order. Exact duplicates of a
        picked point are picked only once every distinct point has been picked.

    Raises:
        InputError: ``x`` is not (N, F) finite, ``k`` is outside [1, N], or ``start``
            is outside [0, N).
    """
    x = np.asarray(x, dtype=np.float32)
    if x.ndim != 2 or x.shape[0] == 0:
        raise InputError(f"points must have shape (N, F) with N >= 1, got {x.shape}")
    n = x.shape[0]
    if isinstance(k, bool) or not isinstance(k, (int, np.integer)) or not 1 <= k <= n:
        raise InputError(f"k must be an integer in [1, {n}] (the number of points), got {k!r}")
    if not np.isfinite(x).all():
        raise InputError("points must be finite; drop NaN/inf points before sampling")
    if start is None:
        start = 0 if rng is None else int(rng.integers(n))
    elif not 0 <= start < n:
        raise InputError(f"start must be in [0, {n}), got {start}")
    picked = np.empty(int(k), dtype=np.int64)
    min_dist = np.full(n, np.inf, dtype=np.float32)
    dist = np.empty(n, dtype=np.float32)
    index = int(start)
    for step in range(int(k)):
        picked[step] = index
        _squared_distances(x, x[index], out=dist)
        np.minimum(min_dist, dist, out=min_dist)
        min_dist[index] = -1.0  # never again, not even against its exact duplicates (0)
        index = int(np.argmax(min_dist))
    return picked


def _squared_distances(x: np.ndarray, p: np.ndarray, out: np.ndarray) -> None:
    """Write the (N,) squared distances from the rows of (N, F) ``x`` to (F,) ``p`` into ``out``."""
    for s in range(0, x.shape[0], _BLOCK_ROWS):
        d = x[s : s + _BLOCK_ROWS] - p
        np.einsum("ij,ij->i", d, d, out=out[s : s + _BLOCK_ROWS])


def joint_space(
    cloud: SemanticCloud, weights: tuple[float, float, float] = DEFAULT_WEIGHTS
) -> np.ndarray:
    """Embed each point as [position | color | feature] for farthest point sampling.

    Blocks, each multiplied by its weight:
      - position: centred on the mean and divided by the bounding-box diagonal, so
        distances within the object lie in [0, 1] (a single point or a zero-size cloud
        is only centred);
      - color: RGB / 255 in [0, 1];
      - feature: L2-normalised, then halved, so distances between unit features lie in
        [0, 1]; zero features stay zero. Absent when ``cloud.features`` is None.

    Args:
        cloud: the object's points, N >= 1.
        weights: (w_pos, w_color, w_feat), finite and >= 0; default :data:`DEFAULT_WEIGHTS`.

    Returns:
        (N, 6 + D) float32, or (N, 6) for a cloud without features.

    Raises:
        InputError: the cloud is empty or a weight is negative or not finite.
    """
    w = np.asarray(weights, dtype=np.float64)
    if w.shape != (3,) or not np.isfinite(w).all() or (w < 0).any():
        raise InputError(f"weights must be three finite numbers >= 0 (position, color, feature), got {weights!r}")
    if len(cloud) == 0:
        raise InputError("the cloud is empty; nothing to sample from")
    points = cloud.points.astype(np.float32)
    lower, upper = points.min(axis=0), points.max(axis=0)
    extent = float(np.linalg.norm(upper - lower))
    centre = points.mean(axis=0, dtype=np.float64).astype(np.float32)
    position = (points - centre) / np.float32(extent if extent > 0 else 1.0)
    blocks = [position * np.float32(w[0]), cloud.colors.astype(np.float32) * np.float32(w[1] / 255.0)]
    if cloud.features is not None:
        features = cloud.features.astype(np.float32)
        norms = np.linalg.norm(features, axis=1, keepdims=True)
        scale = np.divide(np.float32(0.5 * w[2]), norms, out=np.zeros_like(norms), where=norms > 0)
        blocks.append(features * scale)
    return np.concatenate(blocks, axis=1).astype(np.float32, copy=False)


def sample_keypoints(
    cloud: SemanticCloud,
    k: int,
    mask: np.ndarray | None = None,
    weights: tuple[float, float, float] = DEFAULT_WEIGHTS,
    seed: int = 0,
) -> np.ndarray:
    """Pick k keypoints on the object by farthest point sampling in :func:`joint_space`.

    The joint space is normalised over the masked points only (the object's extent).
    The first pick is drawn uniformly from the masked points with ``seed``; the result
    is a deterministic function of (cloud, k, mask, weights, seed).

    Args:
        cloud: the scene or object cloud, N points.
        k: number of keypoints (the paper uses 3-20).
        mask: (N,) bool, True on the object's points; None means every point.
        weights: (w_pos, w_color, w_feat), see :data:`DEFAULT_WEIGHTS`.
        seed: seed of the first pick.

    Returns:
        (k,) int64 distinct indices into the full ``cloud``, in picking order.

    Raises:
        InputError: ``mask`` is not (N,) bool, selects no point, or fewer than k points.
    """
    n = len(cloud)
    if mask is None:
        index = np.arange(n, dtype=np.int64)
    else:
        mask = np.asarray(mask)
        if mask.shape != (n,) or mask.dtype != np.bool_:
            raise InputError(f"mask must be ({n},) bool, got {mask.shape} {mask.dtype}")
        index = np.flatnonzero(mask).astype(np.int64)
    if index.size == 0:
        raise InputError("the mask selects no points; segment the object first")
    if isinstance(k, (int, np.integer)) and not isinstance(k, bool) and k > index.size:
        raise InputError(f"cannot pick {k} keypoints from {index.size} object points; lower k")
    x = joint_space(cloud.select(index), weights)
    picked = farthest_point_sampling(x, k, rng=np.random.default_rng(seed))
    return index[picked]
