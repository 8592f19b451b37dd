"""Feature distances between template keypoints and cloud points, and top-1 matching.

Features are compared L2-normalised with the L2 distance, ``‖a - b‖ = sqrt(2 - 2 a·b)``
for unit vectors, in [0, 2]. Top-1 matching takes, per keypoint, the cloud point of
smallest feature distance (the P3-PO baseline, paper eq. 1).
"""

from __future__ import annotations

import numpy as np
import torch

_EPS = 1e-12
"""Norm floor: an all-zero feature has similarity 0 to everything (distance √2)."""


def similarity(template_features: torch.Tensor, cloud_features: torch.Tensor) -> torch.Tensor:
    """Cosine similarity of every keypoint to every cloud point.

    The cloud is normalised by one pass for its (N,) norms, folded into the (N, K)
    matmul, so no normalised (N, D) copy is made.

    Args:
        template_features: (K, D) float32 keypoint features (any norm).
        cloud_features: (N, D) float32 cloud features (any norm), same device.

    Returns:
        (K, N) float32 cosine similarity, in [-1, 1].
    """
    t = template_features / torch.linalg.vector_norm(template_features, dim=1, keepdim=True).clamp_min(_EPS)
    inverse_norm = 1.0 / torch.linalg.vector_norm(cloud_features, dim=1).clamp_min(_EPS)
    # (K, D) @ (D, N) straight into the (K, N) layout: no (N, K) result to transpose and copy
    return torch.mm(t, cloud_features.T).mul_(inverse_norm)


def feature_distance(sim: torch.Tensor) -> torch.Tensor:
    """L2 distance of unit features from their cosine similarity (any shape), in [0, 2]."""
    return torch.sqrt((2.0 - 2.0 * sim).clamp_min(0.0))


def top1(sim: torch.Tensor) -> tuple[np.ndarray, np.ndarray]:
    """Per keypoint the cloud point of smallest feature distance.

    Args:
        sim: (K, N) cosine similarity from :func:`similarity`, N >= 1.

    Returns:
        index (K,) int64 cloud index of the nearest feature (first one on ties) and
        distance (K,) float32 its feature distance.
    """
    index = sim.argmax(dim=1)
    best = sim.gather(1, index[:, None])[:, 0]
    return index.cpu().numpy().astype(np.int64), feature_distance(best).cpu().numpy().astype(np.float32)
