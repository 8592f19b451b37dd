"""Template matching end to end: :func:`match` a template to a cloud, get a :class:`MatchResult`.

Methods: ``"top1"`` (nearest feature per keypoint, the P3-PO baseline), ``"coarse"``
(RANSAC + Umeyama with scale over feature-thresholded candidates) and ``"fine"``
(coarse, then neighbourhood refinement; the paper's method; for a template that records its
object's surface and has no parts, the surface's alignment, :mod:`kdil_studio.matching.surface`).
When coarse matching
finds no transform, "coarse" and "fine" fall back to top-1 for every keypoint.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from enum import Enum
from typing import Any

import numpy as np
import torch

from kdil_studio.errors import BackendMismatchError, InputError
from kdil_studio.geometry.cloud import SemanticCloud
from kdil_studio.geometry.transforms import Sim3
from kdil_studio.matching.coarse import find_candidates, ransac
from kdil_studio.matching.fine import refine, refine_parts
from kdil_studio.matching.params import MatchParams
from kdil_studio.matching.surface import refine_surface
from kdil_studio.matching.top1 import cosine_similarity, rank, top1
from kdil_studio.template.model import FeatureBackend, KnowledgeTemplate

METHODS = ("top1", "coarse", "fine")
"""Valid values of ``match(method=...)``."""
VERSION = 5
"""Bumped by a change that moves what :func:`match` returns for the same inputs, so that
caches of matched keypoints (the policy's) are recomputed. 2: coarse inliers weighted by
their feature similarity (``MatchParams.similarity_power``). 3: the coarse transform is
chosen by dense verification (``MatchParams.verify``). 4: a template with parts is refined
part by part (``MatchParams.part_rounds``). 5: a template with a surface is refined by aligning
it (``MatchParams.surface``)."""
TIMING_KEYS = ("normalise", "top1", "candidates", "ransac", "fine", "total")
"""Keys of :attr:`MatchResult.timings_ms`; stages a method does not run report 0.
"normalise" is the (K, N) similarity, "top1" the ranking of it that top-1 and the
coarse candidates share, "candidates" their thresholding and NMS."""


class KeypointStatus(str, Enum):
    """How a keypoint's position was obtained."""

    MATCHED = "matched"
    """A cloud point was chosen for it (top-1, a coarse inlier, or a fine match)."""
    INFERRED = "inferred"
    """Placed by the coarse transform alone (occluded or ambiguous; no point chosen)."""
    FALLBACK = "fallback"
    """Coarse matching failed; the top-1 point is reported instead."""


@dataclass(frozen=True)
class MatchResult:
    """Keypoints of one template matched in one cloud (K keypoints, template order)."""

    method: str
    """"top1", "coarse" or "fine": the method that was asked for; "coarse" where ``match``'s
    ``fine_from`` stopped a "fine" match after its coarse fit."""
    positions: np.ndarray
    """(K, 3) float32 matched keypoint positions in the cloud frame, metres."""
    status: tuple[KeypointStatus, ...]
    """Length K: how each position was obtained."""
    point_index: np.ndarray
    """(K,) int64 cloud index of the chosen point; -1 where none (inferred)."""
    feature_distance: np.ndarray
    """(K,) float32 feature distance (unit features, [0, 2]) at the chosen point; NaN when inferred."""
    transform: Sim3 | None
    """Coarse transform template -> cloud; None for top1 and on fallback."""
    inliers: np.ndarray
    """(K,) bool coarse inliers (a candidate within ε of the transformed keypoint)."""
    candidate_counts: np.ndarray
    """(K,) int32 coarse candidates per keypoint after thresholding and NMS (0 for top1)."""
    top1_positions: np.ndarray
    """(K, 3) float32 top-1 positions, metres (always computed, for comparison)."""
    coarse_positions: np.ndarray | None
    """(K, 3) float32 coarse predictions, metres; None for top1 and on fallback."""
    ok: bool
    """A coarse transform was found (always False for top1)."""
    timings_ms: dict[str, float]
    """Wall time per stage in milliseconds, keys :data:`TIMING_KEYS`."""
    fine_transform: Sim3 | None = None
    """The transform fine matching placed the keypoints by (template -> cloud): the template's
    surface aligned (:mod:`kdil_studio.matching.surface`); None when fine moved keypoints one by one
    or did not run."""

    def displacement(self) -> np.ndarray:
        """(K,) float32 metres moved by fine matching from the coarse prediction (NaN without one)."""
        if self.coarse_positions is None:
            return np.full(len(self.status), np.nan, dtype=np.float32)
        return np.linalg.norm(self.positions - self.coarse_positions, axis=1).astype(np.float32)

    def to_dict(self) -> dict[str, Any]:
        """A JSON-serialisable dict (strict JSON: NaN becomes None), for sessions."""
        return {
            "method": self.method,
            "positions": self.positions.tolist(),
            "status": [s.value for s in self.status],
            "point_index": self.point_index.tolist(),
            "feature_distance": [None if math.isnan(d) else d for d in self.feature_distance.tolist()],
            "transform": None if self.transform is None else self.transform.to_dict(),
            "inliers": self.inliers.tolist(),
            "candidate_counts": self.candidate_counts.tolist(),
            "top1_positions": self.top1_positions.tolist(),
            "coarse_positions": None if self.coarse_positions is None else self.coarse_positions.tolist(),
            "ok": self.ok,
            "timings_ms": dict(self.timings_ms),
            "fine_transform": None if self.fine_transform is None else self.fine_transform.to_dict(),
        }

    @staticmethod
    def from_dict(d: dict[str, Any]) -> MatchResult:
        """Inverse of :meth:`to_dict` (None back to NaN); float32 values round-trip exactly."""
        def f32(v: Any) -> np.ndarray:
            return np.asarray(v, dtype=np.float32).reshape(-1, 3)

        return MatchResult(
            method=d["method"], positions=f32(d["positions"]),
            status=tuple(KeypointStatus(s) for s in d["status"]),
            point_index=np.asarray(d["point_index"], dtype=np.int64),
            feature_distance=np.asarray([np.nan if x is None else x for x in d["feature_distance"]], np.float32),
            transform=None if d["transform"] is None else Sim3.from_dict(d["transform"]),
            inliers=np.asarray(d["inliers"], dtype=bool),
            candidate_counts=np.asarray(d["candidate_counts"], dtype=np.int32),
            top1_positions=f32(d["top1_positions"]),
            coarse_positions=None if d["coarse_positions"] is None else f32(d["coarse_positions"]),
            ok=bool(d["ok"]), timings_ms={k: float(v) for k, v in d["timings_ms"].items()},
            fine_transform=None if d.get("fine_transform") is None else Sim3.from_dict(d["fine_transform"]))


@torch.inference_mode()  # no autograd bookkeeping: RANSAC's hundreds of small ops run ~10 % faster
def match(
    template: KnowledgeTemplate,
    cloud: SemanticCloud,
    method: str = "fine",
    params: MatchParams = MatchParams(),
    seed: int = 0,
    backend: FeatureBackend | None = None,
    fine_from: float = 0.0,
) -> MatchResult:
    """Match ``template`` in ``cloud`` (paper, "Knowledge Template Matching").

    Args:
        template: the K keypoints to find.
        cloud: N >= 1 points with (N, D) features from the template's backend.
        method: "top1", "coarse" or "fine".
        params: matching thresholds and budgets.
        seed: seed of the RANSAC sampling; the same inputs and seed give the same result.
        backend: the backend that made ``cloud``'s features, checked against the
            template's when given.
        fine_from: "fine" refines only a coarse fit whose inliers are at least this share of
            the keypoints, and otherwise returns the coarse result (method "coarse"): a caller
            that will discard a weak fit (the tracker, :mod:`kdil_studio.matching.track`) does
            not pay for refining it. 0 always refines.

    Returns:
        The :class:`MatchResult`. "coarse" reports the transformed template (matched for
        inliers, inferred otherwise); "fine" refines every keypoint within δ_p (inferred
        where no point is that close), part by part for a template with parts
        (:func:`kdil_studio.matching.fine.refine_parts`), or for a template with a surface
        and no parts places the keypoints by the surface's alignment
        (:func:`kdil_studio.matching.surface.refine_surface`; matched where a cloud point lies
        within ``params.verify_radius``). Without a transform both report top-1, flagged
        fallback, with ``ok`` False.

    Raises:
        InputError: unknown method, ``fine_from`` outside [0, 1], empty cloud or a cloud without features.
        BackendMismatchError: ``backend`` is not the template's, or the feature
            dimensions differ.
    """
    if method not in METHODS:
        raise InputError(f"unknown matching method {method!r}; use one of {', '.join(METHODS)}")
    if not 0.0 <= fine_from <= 1.0:
        raise InputError(f"fine_from is a share of the keypoints, in [0, 1]; got {fine_from!r}")
    if cloud.features is None:
        raise InputError("the cloud has no features; lift it with the template's feature backend first")
    if len(cloud) == 0:
        raise InputError("the cloud is empty; nothing to match")
    if backend is not None and backend != template.backend:
        raise BackendMismatchError(
            f"template {template.name} was made with backend {_describe(template.backend)} but the cloud's "
            f"features come from {_describe(backend)}; re-lift the cloud or use a template of that backend"
        )
    if cloud.features.shape[1] != template.features.shape[1]:
        raise BackendMismatchError(
            f"cloud features have dimension {cloud.features.shape[1]} but template {template.name} "
            f"(backend {_describe(template.backend)}) has {template.features.shape[1]}; "
            "lift the cloud with the template's backend"
        )

    timings = dict.fromkeys(TIMING_KEYS, 0.0)
    start = clock = time.perf_counter()

    def lap(key: str) -> None:
        nonlocal clock
        now = time.perf_counter()
        timings[key] = 1000.0 * (now - clock)
        clock = now

    points = torch.from_numpy(np.ascontiguousarray(cloud.points, dtype=np.float32))
    sim = cosine_similarity(
        torch.from_numpy(np.ascontiguousarray(template.features, dtype=np.float32)),
        torch.from_numpy(np.ascontiguousarray(cloud.features, dtype=np.float32)),
        cloud_unit=cloud.unit_features,
    )
    lap("normalise")
    ranking = rank(sim, 1 if method == "top1" else params.candidate_pool)
    top1_index, top1_distance = top1(ranking)
    top1_positions = cloud.points[top1_index].astype(np.float32)
    lap("top1")
    k = top1_index.shape[0]
    counts = np.zeros(k, dtype=np.int32)
    no_fit = dict(transform=None, inliers=np.zeros(k, dtype=bool), top1_positions=top1_positions)

    def finish(done: str = method, **fields: Any) -> MatchResult:
        timings["total"] = 1000.0 * (time.perf_counter() - start)
        return MatchResult(method=done, candidate_counts=counts, timings_ms=timings, **fields)

    if method == "top1":
        return finish(
            positions=top1_positions,
            status=(KeypointStatus.MATCHED,) * k,
            point_index=top1_index,
            feature_distance=top1_distance,
            coarse_positions=None,
            ok=False,
            **no_fit,
        )

    candidates = find_candidates(ranking, points, params)
    counts = candidates.counts.cpu().numpy().astype(np.int32)
    lap("candidates")
    generator = torch.Generator(device=points.device).manual_seed(seed)
    template_positions = torch.from_numpy(np.ascontiguousarray(template.positions, dtype=np.float32))
    fit = ransac(template_positions, candidates, params, generator, dense=(points, sim))
    lap("ransac")
    if not fit.ok:
        return finish(
            positions=top1_positions,
            status=(KeypointStatus.FALLBACK,) * k,
            point_index=top1_index,
            feature_distance=top1_distance,
            coarse_positions=None,
            ok=False,
            **no_fit,
        )

    coarse_fields = dict(transform=fit.transform, inliers=fit.inliers, top1_positions=top1_positions)
    if method == "coarse" or inlier_share(fit.inliers) < fine_from:
        return finish(
            "coarse",
            positions=fit.positions,
            status=tuple(KeypointStatus.MATCHED if i else KeypointStatus.INFERRED for i in fit.inliers),
            point_index=fit.index,
            feature_distance=fit.feature_distance,
            coarse_positions=fit.positions,
            ok=True,
            **coarse_fields,
        )

    parts = [torch.from_numpy(idx) for idx in template.parts.values()]
    fine_transform = None
    if template.surface is not None and not parts and params.surface:
        refined = refine_surface(template.surface, fit.transform, template.positions, points, sim, params)
        fine_transform = refined.transform
    elif parts and params.part_rounds > 0:
        refined = refine_parts(template_positions, fit.transform, parts, points, sim, params)
    else:
        refined = refine(torch.from_numpy(fit.positions), points, sim, params)
    lap("fine")
    return finish(
        positions=refined.positions,
        status=tuple(KeypointStatus.MATCHED if i >= 0 else KeypointStatus.INFERRED for i in refined.index),
        point_index=refined.index,
        feature_distance=refined.feature_distance,
        coarse_positions=fit.positions,
        ok=True,
        fine_transform=fine_transform,
        **coarse_fields,
    )


def inlier_share(inliers: np.ndarray) -> float:
    """The share of the (K,) bool coarse ``inliers`` that are True: how much of the template a fit explains."""
    return float(np.mean(inliers))


def _describe(backend: FeatureBackend) -> str:
    """``name (dim D, weights H)`` for messages."""
    return f"{backend.name} (dim {backend.dim}, weights {backend.weights_hash or '-'})"
