"""The viewable scene of one dataset frame: the library's scene cloud (:mod:`kdil_studio.geometry.scene`)
keyed by its frame, PCA colours of its features, and picking the cloud point nearest to a click ray.

Nothing here knows about viser; nothing here builds a cloud another way than the library does.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from kdil_studio.errors import InputError
from kdil_studio.geometry.scene import SceneCloud

PICK_RADIUS = 0.006
"""Largest distance (metres) of a cloud point from the click ray for it to be picked."""


@dataclass(frozen=True)
class FrameKey:
    """Which frame a scene shows."""

    dataset: str
    """Dataset path relative to the session folder, e.g. ``"mug_seen.zarr"``."""
    episode: int
    """Episode index in the dataset."""
    frame: int
    """Frame index in the episode."""

    def label(self) -> str:
        """``mug_seen.zarr e3 f0``: how the studio lists a frame."""
        return f"{self.dataset} e{self.episode} f{self.frame}"

    def names(self, d: dict) -> bool:
        """Whether ``d`` (a draft's source or a keypoint's view) names this frame."""
        return (d.get("dataset"), d.get("episode"), d.get("frame")) == (self.dataset, self.episode, self.frame)

    def to_dict(self) -> dict:
        """``{"dataset", "episode", "frame"}``, as drafts record a frame."""
        return {"dataset": self.dataset, "episode": self.episode, "frame": self.frame}


@dataclass
class FrameScene:
    """The scene cloud of one frame, ready to draw and pick."""

    key: FrameKey
    scene: SceneCloud
    """The library's scene cloud (cloud, labels, roles, cameras)."""
    _pca: np.ndarray | None = field(default=None, repr=False)

    @property
    def cloud(self):
        return self.scene.cloud

    @property
    def labels(self) -> np.ndarray:
        return self.scene.labels

    @property
    def roles(self) -> list[str]:
        return list(self.scene.roles)

    @property
    def from_segmentation(self) -> bool:
        return self.scene.from_segmentation

    @property
    def timings_ms(self) -> dict[str, float]:
        return self.scene.timings_ms

    def pca_colors(self) -> np.ndarray:
        """(N, 3) uint8: the first 3 principal components of the features, each min-max scaled."""
        if self._pca is None:
            self._pca = pca_colors(self.cloud.features)
        return self._pca

    def object_mask(self, role: str) -> np.ndarray:
        """(N,) bool points of the object ``role``."""
        return self.scene.object_mask(role)


def pca_colors(features: np.ndarray | None) -> np.ndarray:
    """(N, 3) uint8 colors from the 3 leading principal components of (N, D) features."""
    if features is None or len(features) == 0:
        return np.zeros((0 if features is None else len(features), 3), dtype=np.uint8)
    x = features.astype(np.float32)
    rng = np.random.default_rng(0)
    sample = x[rng.choice(len(x), size=min(len(x), 20000), replace=False)]
    mean = sample.mean(axis=0)
    _, _, vt = np.linalg.svd(sample - mean, full_matrices=False)
    proj = (x - mean) @ vt[:3].T
    if proj.shape[1] < 3:
        proj = np.pad(proj, ((0, 0), (0, 3 - proj.shape[1])))
    lo, hi = np.percentile(proj, 1, axis=0), np.percentile(proj, 99, axis=0)
    scaled = np.clip((proj - lo) / np.maximum(hi - lo, 1e-6), 0, 1)
    return (scaled * 255 + 0.5).astype(np.uint8)


def pick(points: np.ndarray, origin: Sequence[float], direction: Sequence[float],
         radius: float = PICK_RADIUS) -> int | None:
    """Index of the cloud point a click ray hits, or None.

    Among the points within ``radius`` metres of the ray (in front of its origin), the one
    nearest to the origin along the ray (the visible surface); None when no point is that
    close.

    Args:
        points: (N, 3) float32 base-frame points, metres.
        origin: (3,) ray origin (the browser camera), metres.
        direction: (3,) ray direction, any nonzero length.
        radius: pick tolerance, metres.
    """
    o = np.asarray(origin, dtype=np.float32)
    d = np.asarray(direction, dtype=np.float32)
    norm = float(np.linalg.norm(d))
    if norm == 0 or len(points) == 0 or not (np.isfinite(o).all() and np.isfinite(d).all()):
        return None
    d = d / norm
    rel = points - o
    t = rel @ d
    perp2 = np.einsum("ij,ij->i", rel, rel) - t * t
    hit = (t > 0) & (perp2 <= radius * radius)
    if not hit.any():
        return None
    idx = np.flatnonzero(hit)
    # The front surface: the nearest hits along the ray, then the one closest to the ray
    # among those within a radius behind the very first.
    t_hit = t[idx]
    front = idx[t_hit <= t_hit.min() + 2 * radius]
    return int(front[np.argmin(perp2[front])])


def nearest_point(points: np.ndarray, position: Sequence[float]) -> int:
    """Index of the cloud point nearest to ``position`` (3,), metres (snapping)."""
    if len(points) == 0:
        raise InputError("the cloud is empty; nothing to snap to")
    diff = points - np.asarray(position, dtype=np.float32)
    return int(np.argmin(np.einsum("ij,ij->i", diff, diff)))
