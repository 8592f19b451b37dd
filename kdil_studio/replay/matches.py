"""The first frame's template matches for a recording: top-1, coarse and fine on one cloud.

The cloud is built by the policy's own :class:`~kdil_studio.matching.dataset.DatasetMatcher`
(the one scene-cloud builder, the run's cloud config, the object points), once per frame;
the three methods then match every task template in it with the matcher's seed, so the
recorded keypoints of the policy's own source are the ones it observed.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from scipy.sparse.csgraph import minimum_spanning_tree

from kdil_studio.geometry.camera import Camera
from kdil_studio.matching.dataset import DatasetMatcher
from kdil_studio.matching.pipeline import METHODS, KeypointStatus, MatchResult, match
from kdil_studio.template.model import KnowledgeTemplate


@dataclass(frozen=True)
class FrameMatches:
    """Every task template matched in one frame with each method."""

    templates: list[KnowledgeTemplate]
    """The task templates, in roles order."""
    results: dict[str, list[MatchResult]]
    """Method ("top1", "coarse", "fine") -> one result per template, in roles order."""

    def positions(self, method: str) -> np.ndarray:
        """(K, 3) float32 keypoints of ``method``, templates concatenated, base frame, metres."""
        return np.concatenate([r.positions for r in self.results[method]]).astype(np.float32)

    def labels(self, method: str) -> list[str]:
        """K labels ``<template>/<keypoint>``, with `` (inferred)`` / `` (fallback)`` when not matched."""
        out = []
        for t, r in zip(self.templates, self.results[method]):
            out += [f"{t.name}/{n}" + ("" if s is KeypointStatus.MATCHED else f" ({s.value})")
                    for n, s in zip(t.names, r.status)]
        return out

    def links(self) -> list[np.ndarray]:
        """(E, 2) int64 index pairs into :meth:`positions`, one array per template (offset)."""
        out, offset = [], 0
        for t in self.templates:
            out.append(template_links(t.positions) + offset)
            offset += len(t.keypoints)
        return out


def template_links(positions: np.ndarray) -> np.ndarray:
    """(K - 1, 2) int64 edges of the minimum spanning tree over a template's own (K, 3)
    keypoint positions (template frame): the links drawn between matched keypoints, the
    same for every method, so a wrong match shows as a stretched link."""
    p = np.asarray(positions, dtype=np.float64)
    dist = np.linalg.norm(p[:, None] - p[None], axis=-1) + 1e-9  # coincident keypoints stay linked
    np.fill_diagonal(dist, 0.0)
    tree = minimum_spanning_tree(dist).tocoo()
    return np.stack([tree.row, tree.col], axis=1).astype(np.int64)


class FrameMatcher:
    """Matches the task templates on frames with every method (see module docstring).

    Args:
        matcher: its templates (roles order), feature cache, cloud config and seed are used.
    """

    def __init__(self, matcher: DatasetMatcher) -> None:
        self.matcher = matcher

    def __call__(self, frame: dict[str, np.ndarray], cameras: Sequence[Camera]) -> FrameMatches:
        """Matches of one frame (``<cam>/rgb``, ``<cam>/depth``, optional ``<cam>/segmentation``
        indexing the matcher's roles)."""
        m = self.matcher
        cloud = m.scene(frame, cameras, m.roles).match_cloud()
        templates = [m.templates[r] for r in m.roles]
        return FrameMatches(templates, {method: [match(t, cloud, method=method, seed=m.seed, backend=m.backend)
                                                 for t in templates] for method in METHODS})
