"""Re-matching templates on a later frame with a tracking prior: the closed loop's observation.

Open loop matches once, on the first frame ([paper] "Execution"), so an object nudged after
the start is grasped where it was. A tracker re-matches every role on a later frame, using
where its keypoints were last seen:

1. **tracked**: the role's template is matched (same method and seed as the first frame)
   in the object points within :attr:`TrackParams.radius` of the box around the previous
   keypoints — a moved object is found near where it was, and nothing farther away (the
   other objects, a look-alike) can draw the fit;
2. **full**: when that fit's score — the fraction of the template's keypoints that are
   coarse inliers (:attr:`MatchResult.inliers`; for ``top1``, the fraction within the
   feature threshold) — is below :attr:`TrackParams.min_score`, or the neighbourhood holds too
   few points, the full coarse fit over every object point is run instead, as on the first frame.
   The tracked fit is then not refined (``match``'s ``fine_from``): its fine stage, a template
   surface's ICP above all, would be thrown away.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from enum import Enum

import numpy as np

from kdil_studio.errors import InputError
from kdil_studio.geometry.scene import SceneCloud
from kdil_studio.matching.dataset import DatasetMatcher, FrameMatch
from kdil_studio.matching.params import MatchParams
from kdil_studio.matching.pipeline import MatchResult, inlier_share, match


@dataclass(frozen=True)
class TrackParams:
    """How far a tracked object may have moved, and when the tracker gives up on the prior."""

    radius: float = 0.15
    """Metres around the axis-aligned box of the previous keypoints that are searched. An
    object pushed 5-10 cm between two re-matches (``bench closed-loop``) stays inside it."""
    min_score: float = 0.5
    """Below this fit score (module docstring) the full coarse fit is run."""
    min_points: int = 30
    """A neighbourhood with fewer object points than this is not searched (the full fit is run)."""

    def __post_init__(self) -> None:
        if not self.radius > 0 or not 0 <= self.min_score <= 1 or self.min_points < 1:
            raise InputError("TrackParams: radius must be > 0, min_score in [0, 1], min_points >= 1")


class TrackMode(str, Enum):
    """How a role's keypoints were re-found."""

    TRACKED = "tracked"
    """Matched near the previous keypoints (the prior held)."""
    FULL = "full"
    """The full coarse fit over every object point (the prior's score dropped)."""


@dataclass(frozen=True)
class TrackResult:
    """Every role re-matched on one frame."""

    frame: FrameMatch
    """The matches, roles in the matcher's order."""
    modes: tuple[TrackMode, ...]
    """Per role: tracked or full."""
    scores: tuple[float, ...]
    """Per role: the tracked fit's score in [0, 1] (0 when the neighbourhood was too small)."""


def fit_score(result: MatchResult, feature_threshold: float) -> float:
    """Fraction of keypoints the fit explains: coarse inliers, or (``top1``) the keypoints whose
    feature distance is within ``feature_threshold``."""
    if result.method == "top1":
        return float(np.mean(result.feature_distance <= feature_threshold))
    return inlier_share(result.inliers) if result.ok else 0.0


def neighbourhood(points: np.ndarray, previous: np.ndarray, radius: float) -> np.ndarray:
    """(N,) bool: the (N, 3) ``points`` within ``radius`` metres of the box of the (K, 3) ``previous`` keypoints."""
    lo, hi = previous.min(axis=0), previous.max(axis=0)
    gap = np.maximum(np.maximum(lo - points, points - hi), 0.0)
    return np.einsum("ij,ij->i", gap, gap) <= radius * radius


def track_scene(matcher: DatasetMatcher, scene: SceneCloud, previous: Sequence[np.ndarray],
                params: TrackParams = TrackParams()) -> TrackResult:
    """Re-match every role of ``matcher`` in ``scene`` near its ``previous`` (K_role, 3) keypoints
    (roles order), falling back to the full fit per role (module docstring)."""
    if len(previous) != len(matcher.roles):
        raise InputError(f"tracking needs the previous keypoints of {len(matcher.roles)} roles, got {len(previous)}")
    cloud = scene.match_cloud()
    threshold = MatchParams().feature_threshold  # the matcher matches with the default parameters
    results, modes, scores = [], [], []
    for role, prev in zip(matcher.roles, previous):
        template = matcher.templates[role]
        prev = np.asarray(prev, dtype=np.float32).reshape(-1, 3)
        if prev.shape[0] != len(template.keypoints):
            raise InputError(f"the previous {role} keypoints are {prev.shape[0]}, its template has "
                             f"{len(template.keypoints)}")
        near = np.flatnonzero(neighbourhood(cloud.points, prev, params.radius))
        score, result = 0.0, None
        if len(near) >= params.min_points:
            result = match(template, cloud.select(near), method=matcher.method, seed=matcher.seed,
                           backend=matcher.backend, fine_from=params.min_score)
            score = fit_score(result, threshold)
        if result is not None and score >= params.min_score:
            modes.append(TrackMode.TRACKED)
        else:
            result = match(template, cloud, method=matcher.method, seed=matcher.seed, backend=matcher.backend)
            modes.append(TrackMode.FULL)
        results.append(result)
        scores.append(score)
    return TrackResult(FrameMatch("", -1, -1, matcher.roles, tuple(results)), tuple(modes), tuple(scores))
