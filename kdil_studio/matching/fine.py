"""Fine template matching: refine each coarse prediction within its neighbourhood.

Paper, "Fine Template Matching": per keypoint k with coarse prediction q_k, pick the
cloud point minimising ``dis(f_i, f̂_k) + β ‖p_i - q_k‖`` among the points within δ_p of
q_k. Like a coarse candidate, a point qualifies only within feature distance δ_f of the
keypoint, so an occluded keypoint is not pulled onto an unrelated visible surface. The
radius query first keeps the points inside the predictions' bounding box grown by δ_p
(one (N, 3) comparison), then takes a (K, n) distance matrix to those n points; on a
table scene n is about a fifth of N, and this is cheaper than building a KD-tree per call.

A template whose keypoints declare parts (:attr:`kdil_studio.template.model.Keypoint.part`)
is refined part by part (:func:`refine_parts`): instances of a category differ in proportion
(a wide mug with an ordinary handle), which no single similarity fits.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from kdil_studio.geometry.transforms import Sim3
from kdil_studio.matching.params import MatchParams
from kdil_studio.matching.top1 import feature_distance


@dataclass(frozen=True)
class FineFit:
    """Refined keypoints; keypoints with no qualifying point keep their coarse prediction."""

    positions: np.ndarray
    """(K, 3) float32 refined positions, metres (the coarse prediction where nothing was found)."""
    index: np.ndarray
    """(K,) int64 cloud index of the chosen point; -1 where no point qualifies."""
    feature_distance: np.ndarray
    """(K,) float32 feature distance at the chosen point; NaN where none was found."""


def refine(predictions: torch.Tensor, points: torch.Tensor, sim: torch.Tensor, params: MatchParams) -> FineFit:
    """Per keypoint, the point within ``params.fine_radius`` (and δ_f in feature) of minimal
    feature + β·distance cost.

    Args:
        predictions: (K, 3) float32 coarse predictions, metres.
        points: (N, 3) float32 cloud positions, metres, same device.
        sim: (K, N) float32 cosine similarity keypoint-to-point (see
            :func:`kdil_studio.matching.top1.cosine_similarity`).
        params: fine_radius (δ_p, metres), feature_threshold (δ_f) and beta (per metre).

    Returns:
        The :class:`FineFit`.
    """
    k = predictions.shape[0]
    reach = params.fine_radius
    low = predictions.min(dim=0).values - reach
    high = predictions.max(dim=0).values + reach
    nearby = torch.nonzero(((points >= low) & (points <= high)).all(dim=1))[:, 0]
    if nearby.numel() == 0:
        return FineFit(
            positions=predictions.cpu().numpy().astype(np.float32),
            index=np.full(k, -1, dtype=np.int64),
            feature_distance=np.full(k, np.nan, dtype=np.float32),
        )
    local = points.index_select(0, nearby)
    distance = feature_distance(sim.index_select(1, nearby))
    centre = predictions.mean(dim=0)
    gap = torch.cdist(predictions - centre, local - centre)
    near = (gap <= reach) & (distance <= params.feature_threshold)
    cost = torch.where(near, distance + params.beta * gap, torch.inf)
    best_cost, best = cost.min(dim=1)
    found = torch.isfinite(best_cost)
    positions = torch.where(found[:, None], local[best], predictions)
    chosen_distance = torch.where(found, distance.gather(1, best[:, None])[:, 0], torch.nan)
    return FineFit(
        positions=positions.cpu().numpy().astype(np.float32),
        index=torch.where(found, nearby[best], -1).cpu().numpy().astype(np.int64),
        feature_distance=chosen_distance.cpu().numpy().astype(np.float32),
    )


def refine_parts(
    template_positions: torch.Tensor, transform: Sim3, parts: list[torch.Tensor], points: torch.Tensor,
    sim: torch.Tensor, params: MatchParams,
) -> FineFit:
    """:func:`refine`, alternated with a refit of each part's scale and translation.

    Each round, a part with at least two refined (found) keypoints gets the least-squares
    scale ``s_p`` and translation ``t_p`` of ``s_p R p̂_k + t_p``, the coarse rotation R kept;
    ``s_p`` stays within ``params.scale_bounds`` of the coarse scale and the part's centroid
    within δ_p of where the coarse transform put it, so a refined keypoint lies at most 2 δ_p
    from its coarse prediction. Its keypoints are then refined again around their new
    predictions; a part with fewer found keeps its last prediction, keypoints in no part the
    coarse one. Stops after ``params.part_rounds`` rounds or once no prediction moves 0.1 mm.

    Args:
        template_positions: (K, 3) float32 template keypoints, template frame, metres.
        transform: the coarse transform template -> cloud.
        parts: per part, (n,) int64 keypoint indices (disjoint).
        points, sim, params: as for :func:`refine`.

    Returns:
        The :class:`FineFit` of the last round (its unfound keypoints at their part's prediction).
    """
    rotated = template_positions @ torch.from_numpy(np.asarray(transform.rotation, dtype=np.float32)).T
    coarse = transform.scale * rotated + torch.from_numpy(np.asarray(transform.translation, dtype=np.float32))
    low, high = (transform.scale * b for b in params.scale_bounds)
    predictions = coarse
    fit = refine(predictions, points, sim, params)
    for _ in range(params.part_rounds):
        moved = predictions.clone()
        found_all = torch.from_numpy(fit.index) >= 0
        refined = torch.from_numpy(fit.positions)
        for part in parts:
            found = part[found_all[part]]
            if found.numel() < 2:
                continue
            x, y = rotated[found], refined[found]
            x_mean, y_mean = x.mean(dim=0), y.mean(dim=0)
            spread = ((x - x_mean) ** 2).sum()
            scale = ((x - x_mean) * (y - y_mean)).sum() / spread if spread > 0 else torch.tensor(transform.scale)
            scale = float(scale.clamp(low, high))
            shift = y_mean - scale * x_mean
            centroid = scale * rotated[part].mean(dim=0) + shift
            offset = centroid - coarse[part].mean(dim=0)
            reach = float(offset.norm())
            if reach > params.fine_radius:
                shift = shift - offset * (1 - params.fine_radius / reach)
            moved[part] = scale * rotated[part] + shift
        if (moved - predictions).norm(dim=1).max() < 1e-4:
            break
        predictions = moved
        fit = refine(predictions, points, sim, params)
    return fit
