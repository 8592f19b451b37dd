"""Feature distances between template keypoints and cloud points, and top-1 matching.

Features are compared L2-normalised with the L2 distance, ``‖a - b‖ = sqrt(2 - 2 a·b)``
for unit vectors, in [0, 2]. Top-1 matching takes, per keypoint, the cloud point of
smallest feature distance (the P3-PO baseline, paper eq. 1), read off :func:`rank`.
"""

from __future__ import annotations

import numpy as np
import torch

_EPS = 1e-12
"""Norm floor: an all-zero feature has similarity 0 to everything (distance √2)."""


def cosine_similarity(
    template_features: torch.Tensor, cloud_features: torch.Tensor, cloud_unit: bool = False
) -> torch.Tensor:
    """Cosine similarity of every keypoint to every cloud point.

    At most two passes over the (N, D) cloud features: one for their (N,) norms (skipped
    when ``cloud_unit``), one (N, D) @ (D, K) product written transposed into the (K, N)
    result. No normalised (N, D) copy is made. At N = 50k, D = 384 on 2 cores the norms
    take ~5.6 ms and the product ~10 ms.

    Args:
        template_features: (K, D) float32 keypoint features (any norm).
        cloud_features: (N, D) float32 cloud features, same device: any norm, or unit
            rows (or zero rows) when ``cloud_unit``.
        cloud_unit: the cloud rows are already unit length
            (:attr:`~kdil_studio.geometry.cloud.SemanticCloud.unit_features`).

    Returns:
        (K, N) float32 contiguous cosine similarity, in [-1, 1].
    """
    t = template_features / torch.linalg.vector_norm(template_features, dim=1, keepdim=True).clamp_min(_EPS)
    out = torch.empty((t.shape[0], cloud_features.shape[0]), dtype=t.dtype, device=t.device)
    if cloud_unit:
        return torch.mm(cloud_features, t.T, out=out.T).T
    inverse_norm = 1.0 / torch.linalg.vector_norm(cloud_features, dim=1).clamp_min(_EPS)
    return torch.mul(torch.mm(cloud_features, t.T).T, inverse_norm, out=out)


def feature_distance(sim: torch.Tensor) -> torch.Tensor:
    """L2 distance of unit features from their cosine similarity (any shape), in [0, 2]."""
    return torch.sqrt((2.0 - 2.0 * sim).clamp_min(0.0))


def rank(sim: torch.Tensor, depth: int) -> tuple[torch.Tensor, torch.Tensor]:
    """The ``depth`` most similar cloud points per keypoint, most similar first.

    One ``torch.topk`` serves both top-1 (its first column) and the coarse candidates
    (the whole pool), so the (K, N) similarity is scanned once.

    Args:
        sim: (K, N) cosine similarity from :func:`cosine_similarity`, N >= 1.
        depth: points kept per keypoint (at most N are).

    Returns:
        similarity (K, d) float32 and cloud index (K, d) int64, d = min(depth, N).
    """
    return torch.topk(sim, min(depth, sim.shape[1]), dim=1)


def top1(ranking: tuple[torch.Tensor, torch.Tensor]) -> tuple[np.ndarray, np.ndarray]:
    """Per keypoint the cloud point of smallest feature distance.

    Args:
        ranking: from :func:`rank` (any depth >= 1).

    Returns:
        index (K,) int64 cloud index of the nearest feature and distance (K,) float32
        its feature distance.
    """
    top_sim, top_index = ranking
    return top_index[:, 0].cpu().numpy(), feature_distance(top_sim[:, 0]).cpu().numpy().astype(np.float32)
