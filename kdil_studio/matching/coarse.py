"""Coarse template matching: feature-thresholded candidates, then RANSAC + Umeyama with scale.

Paper, "Coarse Template Matching": a cloud point may correspond to keypoint k only if
its feature distance is at most δ_f; among those correspondences RANSAC finds the
similarity transform ``p ≈ s R p̂_k + t`` that the most keypoints agree with, so a few
well-matched keypoints place the occluded and ambiguous ones.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from scipy.spatial import cKDTree

from kdil_studio.geometry.transforms import Sim3, umeyama_batched
from kdil_studio.matching.params import MatchParams
from kdil_studio.matching.top1 import feature_distance

Fit = tuple[torch.Tensor, torch.Tensor, torch.Tensor]
"""B similarity transforms: scale (B,), rotation (B, 3, 3), translation (B, 3)."""
_SETTLED = 1e-4
"""Metres: refits stop once no keypoint prediction moves more than this (and pairs hold)."""
_OUT_OF_REACH = 1e9
"""Pairing cost added for a candidate farther than ε (a feature distance is at most 2)."""


@dataclass(frozen=True)
class Candidates:
    """Per keypoint up to M candidate cloud points, best feature distance first."""

    index: torch.Tensor
    """(K, M) int64 cloud index; -1 in unused slots."""
    distance: torch.Tensor
    """(K, M) float32 feature distance; inf in unused slots."""
    positions: torch.Tensor
    """(K, M, 3) float32 positions, metres; 0 in unused slots."""
    counts: torch.Tensor
    """(K,) int64 number of used slots; the used slots come first."""


@dataclass(frozen=True)
class CoarseFit:
    """The outcome of RANSAC: a transform and which keypoints agree with it."""

    ok: bool
    """A valid transform was found (>= 3 keypoints with candidates and a valid hypothesis)."""
    transform: Sim3 | None
    """Template frame -> cloud frame, or None when not ok."""
    positions: np.ndarray | None
    """(K, 3) float32 transformed template positions (all keypoints), metres; None when not ok."""
    inliers: np.ndarray
    """(K,) bool: a candidate lies within ε of the keypoint's transformed position."""
    index: np.ndarray
    """(K,) int64 cloud index of each inlier's paired candidate (see :func:`ransac`); -1 otherwise."""
    feature_distance: np.ndarray
    """(K,) float32 feature distance at that candidate; NaN for non-inliers."""


def find_candidates(
    ranking: tuple[torch.Tensor, torch.Tensor], points: torch.Tensor, params: MatchParams
) -> Candidates:
    """Candidates per keypoint: feature distance <= δ_f, greedy NMS, the best M kept.

    Only the ranked pool is considered (``params.candidate_pool`` most similar points
    per keypoint, from :func:`kdil_studio.matching.top1.rank`). Greedy NMS in feature
    order: a candidate within ``params.nms_radius`` of an already kept one is dropped;
    one round per kept slot, batched over keypoints.

    Args:
        ranking: (K, P) similarity and (K, P) cloud index, most similar first.
        points: (N, 3) float32 cloud positions, metres, on the device of ``ranking``.
        params: thresholds (feature_threshold, nms_radius, max_candidates).

    Returns:
        The :class:`Candidates`, M = min(max_candidates, P).
    """
    top_sim, top_index = ranking
    k, pool = top_sim.shape
    n_slots = min(params.max_candidates, pool)
    top_distance = feature_distance(top_sim)
    alive = (top_distance <= params.feature_threshold).float()
    pos = points[top_index]
    local = pos - pos[:, :1]
    # 1.0 where two pool points are farther apart than the NMS radius: an in-place compare
    # into the float distances, 2x faster than a new bool tensor at (K, 256, 256)
    far = torch.cdist(local, local).gt_(params.nms_radius).view(k * pool, pool)
    rows = torch.arange(k, device=points.device)
    row_start = rows * pool
    firsts, kept = [], []
    for _ in range(n_slots):  # a fixed count of 4-op rounds: cheaper than a sync per round
        has, first = alive.max(dim=1)
        firsts.append(first)
        kept.append(has)
        alive.mul_(far.index_select(0, row_start + first))
    slots = torch.stack(firsts, dim=1)
    used = torch.stack(kept, dim=1).bool()
    return Candidates(
        index=torch.where(used, top_index.gather(1, slots), -1),
        distance=torch.where(used, top_distance.gather(1, slots), torch.inf),
        positions=torch.where(used[..., None], pos[rows[:, None], slots], 0.0),
        counts=used.sum(dim=1),
    )


def ransac(
    template_positions: torch.Tensor, candidates: Candidates, params: MatchParams, generator: torch.Generator,
    dense: tuple[torch.Tensor, torch.Tensor] | None = None,
) -> CoarseFit:
    """Fit the template to the candidates: batched triplet RANSAC, then inlier refits.

    Hypotheses come from :func:`_hypotheses`. Score: the soft inlier count, summed over
    inliers of the biweight ``(1 - (gap/ε)²)²`` times the pair's feature similarity to
    the power ``params.similarity_power`` (MSAC-like: it counts inliers and prefers tight,
    well-matched ones over loose or poorly matched ones; see :func:`_pair` for how a
    keypoint is paired and :func:`_weights`). The best ``params.refine_top`` are refined
    by :func:`_refit`; the winner is the refit of most support. With ``params.verify`` and
    ``dense`` given, the ``params.verify_top`` most supported hypotheses are scored by
    :func:`verify`, the best ``refine_top`` of them refit, and the winner is the refit of
    best :func:`verify` score.

    Args:
        template_positions: (K, 3) float32 template keypoint positions, metres.
        candidates: from :func:`find_candidates`, same device.
        params: inlier_threshold, beta, scale_bounds, n_hypotheses, max_refits, min_triangle_ratio.
        generator: torch generator on that device (the only randomness).
        dense: (N, 3) cloud positions and (K, N) cosine similarity of every keypoint to
            every cloud point, for :func:`verify`; None scores by support only.

    Returns:
        The :class:`CoarseFit`; ``ok`` is False (never an exception) when fewer than 3
        keypoints have candidates or no hypothesis survives.
    """
    k = template_positions.shape[0]
    hypotheses = _hypotheses(template_positions, candidates, params, generator)
    if hypotheses is None:
        return CoarseFit(
            ok=False,
            transform=None,
            positions=None,
            inliers=np.zeros(k, dtype=bool),
            index=np.full(k, -1, dtype=np.int64),
            feature_distance=np.full(k, np.nan, dtype=np.float32),
        )
    eps = params.inlier_threshold
    reach = _Reach.of(candidates)
    predicted = _apply(*hypotheses, template_positions)
    inliers, gap, slot = _pair(predicted, reach, candidates, eps, params.beta)
    weights = _weights(gap, inliers, slot, candidates, params)
    verifying = params.verify and dense is not None
    top = torch.topk(weights.sum(dim=1), min(params.verify_top if verifying else params.refine_top, gap.shape[0])).indices
    if verifying:  # the refits start from the best verified of the most supported
        score = verify(predicted[top], *dense, params)
        top = top[torch.topk(score, min(params.refine_top, top.numel())).indices]
    fit, inliers, slot, support = _refit(
        tuple(x[top] for x in hypotheses), predicted[top], inliers[top], weights[top], slot[top], template_positions,
        candidates, reach, params,
    )
    if verifying:
        best = int(torch.argmax(verify(_apply(*fit, template_positions), *dense, params)))
    else:
        best = int(torch.argmax(support))
    fit, inliers, slot = tuple(x[best : best + 1] for x in fit), inliers[best], slot[best]

    transform = Sim3(float(fit[0][0]), fit[1][0].cpu().numpy(), fit[2][0].cpu().numpy())
    index = torch.where(inliers, candidates.index.gather(1, slot[:, None])[:, 0], -1)
    distance = torch.where(inliers, candidates.distance.gather(1, slot[:, None])[:, 0], torch.nan)
    return CoarseFit(
        ok=True,
        transform=transform,
        positions=transform.apply(template_positions.cpu().numpy()),
        inliers=inliers.cpu().numpy(),
        index=index.cpu().numpy(),
        feature_distance=distance.cpu().numpy().astype(np.float32),
    )


def verify(predicted: torch.Tensor, points: torch.Tensor, sim: torch.Tensor, params: MatchParams) -> torch.Tensor:
    """(B,) dense verification score of B transformed templates (B, K, 3), metres.

    Per keypoint, the best agreement over *every* cloud point (N, 3) within
    ``params.verify_radius`` of its prediction, not only over its candidates: the point's
    feature similarity ``s = 1 - d/2`` (d the feature distance from the (K, N) cosine
    similarity ``sim``) to the power ``params.similarity_power``, times the biweight of its
    gap. Summed over keypoints. A keypoint predicted in empty space scores 0, one on the
    wrong part scores what its features say there: a mug spun about its axis keeps most
    RANSAC inliers on the body (candidates within ε exist all round it) but loses its
    handle keypoints here.
    """
    b, k, _ = predicted.shape
    r = params.verify_radius
    flat = predicted.reshape(-1, 3).cpu().numpy().astype(np.float64)
    cloud = points.cpu().numpy()
    inside = np.flatnonzero(np.all((cloud >= flat.min(axis=0) - r) & (cloud <= flat.max(axis=0) + r), axis=1))
    best = np.zeros(b * k)
    if inside.size:
        # KD-tree pairs (prediction, point) within r: ~20 per prediction, not a (B, K, N) block; in numpy,
        # as these few small steps would each cost a thread hand-off in torch
        tree = cKDTree(cloud[inside].astype(np.float64), balanced_tree=False, compact_nodes=False)
        pairs = cKDTree(flat).sparse_distance_matrix(tree, r, output_type="ndarray")
        owner, index = pairs["i"].astype(np.int64), inside[pairs["j"]]
        biweight = (1.0 - (pairs["v"] / r) ** 2).clip(0.0) ** 2
        cosine = sim.cpu().numpy()[owner % k, index].astype(np.float64)
        similarity = (1.0 - 0.5 * np.sqrt((2.0 - 2.0 * cosine).clip(0.0))).clip(0.0) ** params.similarity_power
        np.maximum.at(best, owner, biweight * similarity)
    return torch.from_numpy(best.reshape(b, k).sum(axis=1).astype(np.float32)).to(predicted.device)


def _hypotheses(
    template_positions: torch.Tensor, candidates: Candidates, params: MatchParams, generator: torch.Generator
) -> Fit | None:
    """The surviving hypotheses of one batch of ``params.n_hypotheses``, or None if none survive.

    A hypothesis: a template triplet drawn uniformly from the non-degenerate ones
    (3 distinct keypoints that have candidates, 2·area/longest² >= ``min_triangle_ratio``,
    found once per call among all C(K, 3)), one random candidate per keypoint, fit by
    Umeyama with scale. Dropped before the SVD when the side lengths disagree with the
    candidates' (by more than 2ε after the mean side ratio, or that ratio outside
    ``scale_bounds``); after it, when the scale is out of bounds or a sampled pair is
    off by more than ε.
    """
    usable = torch.nonzero(candidates.counts > 0)[:, 0]
    if usable.numel() < 3:
        return None
    device = template_positions.device
    eps = params.inlier_threshold
    low, high = params.scale_bounds
    triplets = torch.combinations(usable, 3)
    corners = template_positions[triplets]
    sides = _sides(corners)
    longest = sides.max(dim=1).values
    area2 = torch.linalg.vector_norm(
        torch.linalg.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0]), dim=1
    )
    proper = torch.nonzero((area2 >= params.min_triangle_ratio * longest**2) & (longest > 0))[:, 0]
    if proper.numel() == 0:
        return None
    pick = proper[torch.randint(proper.numel(), (params.n_hypotheses,), generator=generator, device=device)]
    keys = triplets[pick]
    counts = candidates.counts[keys]
    slot = torch.minimum((torch.rand(keys.shape, generator=generator, device=device) * counts).long(), counts - 1)
    src = template_positions[keys]
    dst = candidates.positions[keys, slot]

    side_src, side_dst = sides[pick], _sides(dst)
    ratio = side_dst.sum(dim=1) / side_src.sum(dim=1).clamp_min(1e-12)
    good = (ratio >= low) & (ratio <= high)
    good &= (side_dst - ratio[:, None] * side_src).abs().max(dim=1).values <= 2 * eps
    if not bool(good.any()):
        return None
    src, dst = src[good], dst[good]
    scale, rotation, translation = umeyama_batched(src, dst, None, with_scale=True)
    fitted = _apply(scale, rotation, translation, src)
    good = torch.isfinite(scale) & (scale >= low) & (scale <= high)
    good &= torch.linalg.vector_norm(fitted - dst, dim=2).max(dim=1).values <= eps
    if not bool(good.any()):
        return None
    return scale[good], rotation[good], translation[good]


def _refit(
    fit: Fit,
    predicted: torch.Tensor,
    inliers: torch.Tensor,
    weights: torch.Tensor,
    slot: torch.Tensor,
    template_positions: torch.Tensor,
    candidates: Candidates,
    reach: _Reach,
    params: MatchParams,
) -> tuple[Fit, torch.Tensor, torch.Tensor, torch.Tensor]:
    """Refit B transforms at once on their inliers until each settles (local optimisation).

    Each round fits Umeyama to every transform's inlier pairs weighted by their
    :func:`_weights` (a wrong pair near ε, or a poorly matched one, barely pulls), then
    re-pairs. A transform stops when its inlier set and pairs hold and no prediction
    moves more than 0.1 mm; a round that lowers its soft inlier count or leaves
    ``scale_bounds`` is discarded and stops it. At most ``params.max_refits`` rounds.

    Args:
        fit: B starting transforms.
        predicted: (B, K, 3) the template transformed by them, metres.
        inliers, slot: (B, K) their pairs, as from :func:`_pair`.
        weights: (B, K) the pairs' :func:`_weights`.
        template_positions, candidates, params: as in :func:`ransac`.
        reach: the candidates' :class:`_Reach`.

    Returns:
        The B final transforms, inliers (B, K) bool, slots (B, K) int64 and soft inlier
        counts (B,).
    """
    eps = params.inlier_threshold
    low, high = params.scale_bounds
    src = template_positions.expand(weights.shape[0], -1, -1)
    rows = torch.arange(template_positions.shape[0], device=template_positions.device)
    support = weights.sum(dim=1)
    active = torch.ones_like(support, dtype=torch.bool)
    for _ in range(params.max_refits):
        refit = umeyama_batched(src, candidates.positions[rows, slot], weights, with_scale=True)
        new_predicted = _apply(*refit, template_positions)
        new_inliers, new_gap, new_slot = _pair(new_predicted, reach, candidates, eps, params.beta)
        new_weights = _weights(new_gap, new_inliers, new_slot, candidates, params)
        new_support = new_weights.sum(dim=1)
        scale = refit[0]
        better = active & torch.isfinite(scale) & (scale >= low) & (scale <= high) & (new_support >= support)
        moved = torch.linalg.vector_norm(new_predicted - predicted, dim=2)
        settled = (new_inliers == inliers).all(dim=1) & ((new_slot == slot) | ~inliers).all(dim=1)
        settled &= moved.max(dim=1).values < _SETTLED
        fit = tuple(torch.where(better.view(-1, *[1] * (a.dim() - 1)), a, b) for a, b in zip(refit, fit))
        predicted = torch.where(better[:, None, None], new_predicted, predicted)
        inliers = torch.where(better[:, None], new_inliers, inliers)
        weights = torch.where(better[:, None], new_weights, weights)
        slot = torch.where(better[:, None], new_slot, slot)
        support = torch.where(better, new_support, support)
        active = better & ~settled
        if not bool(active.any()):
            break
    return fit, inliers, slot, support


def _weights(
    gap: torch.Tensor, inliers: torch.Tensor, slot: torch.Tensor, candidates: Candidates, params: MatchParams
) -> torch.Tensor:
    """(B, K) weight of each inlier pair, 0 for outliers; summed over K it is a transform's
    soft inlier count.

    The weight is Tukey's biweight ``(1 - (gap/ε)²)²`` of the pair's gap (metres, from
    :func:`_pair`) times ``s^p``: s = 1 - d/2 is the paired candidate's feature similarity
    (d its feature distance; the studio's heatmap value) and p =
    ``params.similarity_power``. Without the similarity a transform that lines up many
    poorly matched candidates can outscore the true one (see :class:`MatchParams`).
    """
    biweight = (1.0 - (gap / params.inlier_threshold) ** 2).clamp_min(0.0) ** 2
    # slot (B, K) -> the pairs' feature distances (B, K); outliers' slots are arbitrary and masked below
    distance = candidates.distance.gather(1, slot.T).T
    similarity = (1.0 - 0.5 * distance).clamp_min(0.0)
    return torch.where(inliers, biweight * similarity**params.similarity_power, 0.0)


def _apply(scale: torch.Tensor, rotation: torch.Tensor, translation: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
    """(B, K, 3) = ``s R x + t`` for B transforms ((B,), (B, 3, 3), (B, 3)); x is (K, 3) or (B, K, 3)."""
    return scale[:, None, None] * x @ rotation.transpose(1, 2) + translation[:, None]


def _sides(triangles: torch.Tensor) -> torch.Tensor:
    """(B, 3) side lengths |v1-v0|, |v2-v1|, |v0-v2| of (B, 3, 3) triangles."""
    return torch.linalg.vector_norm(triangles - triangles.roll(-1, dims=1), dim=2)


@dataclass(frozen=True)
class _Reach:
    """The candidates laid out for :func:`_pair`, computed once per :func:`ransac` call."""

    centre: torch.Tensor
    """(K, 3) each keypoint's first candidate, metres."""
    local: torch.Tensor
    """(K, M, 3) candidates relative to it, metres."""
    squared: torch.Tensor
    """(K, M) their squared norms, m²; inf in unused slots (so they are never in reach)."""

    @staticmethod
    def of(candidates: Candidates) -> _Reach:
        centre = candidates.positions[:, 0]
        local = candidates.positions - centre[:, None]
        used = torch.arange(local.shape[1], device=local.device) < candidates.counts[:, None]
        return _Reach(centre, local, torch.where(used, (local * local).sum(dim=2), torch.inf))


def _pair(
    predicted: torch.Tensor, reach: _Reach, candidates: Candidates, eps: float, beta: float
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Pair each keypoint with a candidate under each of B transforms.

    The pair is the candidate within ``eps`` of the transformed keypoint of least
    ``feature distance + beta * gap`` (the fine-matching cost), so a refit is pulled
    towards the best features rather than towards the current estimate. A keypoint with
    no candidate in reach is not paired: callers read gap and slot only for inliers.

    Args:
        predicted: (B, K, 3) template positions transformed by each of B transforms, metres.
        reach: the candidates' :class:`_Reach`.
        candidates: the (K, M) candidates.
        eps: inlier threshold, metres.
        beta: weight of the gap, per metre.

    Returns:
        inlier (B, K) bool, gap (B, K) distance to the paired candidate (metres) and slot
        (B, K) int64 its slot; gap and slot are meaningless where inlier is False.
    """
    # |p - c|² = |p|² + |c|² - 2 p·c about each keypoint's first candidate: a (B, K, M)
    # product instead of a (B, K, M, 3) difference; centred, the coordinates are object
    # sized, so float32 cancellation stays below 0.1 mm
    p = predicted - reach.centre
    squared = (p * p).sum(dim=2)[..., None] + reach.squared
    squared -= 2.0 * torch.bmm(p.transpose(0, 1), reach.local.transpose(1, 2)).transpose(0, 1)
    gap = squared.clamp_min_(0.0).sqrt_()
    # out of reach adds _OUT_OF_REACH to the cost, so in-reach costs (<= 2 + beta * eps) win;
    # a float-valued compare and adds are 2x faster here than torch.where on a bool mask
    cost = torch.add(candidates.distance[None], gap, alpha=beta)
    cost.add_(torch.gt(gap, eps, out=torch.empty_like(gap)), alpha=_OUT_OF_REACH)
    best_cost, slot = cost.min(dim=2)
    return best_cost < _OUT_OF_REACH, gap.gather(2, slot[..., None])[..., 0], slot
