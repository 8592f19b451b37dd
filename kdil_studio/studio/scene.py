"""The viewable scene of one frame: lift + fuse + voxel the cameras, object labels,
PCA colors of features, and picking the cloud point nearest to a click ray.

Everything here calls the library (:func:`~kdil_studio.geometry.cloud.lift`,
:func:`~kdil_studio.geometry.cloud.fuse`, :func:`~kdil_studio.geometry.cloud.voxel_downsample`,
the feature extractors); nothing here knows about viser.
"""

from __future__ import annotations

import threading
import time
from collections import OrderedDict
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from kdil_studio.errors import InputError
from kdil_studio.geometry.camera import Camera
from kdil_studio.geometry.cloud import Box, SemanticCloud, View, lift_views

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


@dataclass
class FrameScene:
    """The fused semantic cloud of one frame, ready to draw and pick."""

    key: FrameKey
    cloud: SemanticCloud
    """Voxel-downsampled cloud, (N, 3) float32 base frame, with (N, D) features."""
    labels: np.ndarray
    """(N,) int16 object index per point into :attr:`roles`; -1 = no object (table, background)."""
    roles: list[str]
    """Object role names, the dataset episode's ``objects``."""
    cameras: list[Camera]
    """The cameras fused, in camera-index order (the cloud's ``camera_index`` indexes the dataset's cameras)."""
    camera_indices: list[int]
    """Dataset index of each camera in :attr:`cameras`."""
    from_segmentation: bool
    """True when :attr:`labels` come from the dataset's segmentation, False from clustering."""
    timings_ms: dict[str, float] = field(default_factory=dict)
    """Wall time of the build stages (read, features, cloud, labels), milliseconds."""
    _pca: np.ndarray | None = None

    def pca_colors(self) -> np.ndarray:
        """(N, 3) uint8: the first 3 principal components of the features, each min-max scaled."""
        if self._pca is None:
            self._pca = pca_colors(self.cloud.features)
        return self._pca

    def object_mask(self, role: str) -> np.ndarray:
        """(N,) bool points of the object ``role``."""
        if role not in self.roles:
            raise InputError(f"object {role!r} is not in this frame; objects: {', '.join(self.roles)}")
        return self.labels == self.roles.index(role)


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
    if norm == 0 or len(points) == 0:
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


def cluster_labels(cloud: SemanticCloud, plane_distance: float = 0.006, eps: float = 0.012,
                   min_points: int = 20) -> np.ndarray:
    """(N,) int16 object labels without a segmentation: remove the table plane (RANSAC,
    open3d), cluster the rest (DBSCAN); clusters ordered by size, largest first; -1 = none."""
    import open3d as o3d

    labels = np.full(len(cloud), -1, dtype=np.int16)
    if len(cloud) < 10:
        return labels
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(cloud.points.astype(np.float64)))
    _, inliers = pcd.segment_plane(distance_threshold=plane_distance, ransac_n=3, num_iterations=200)
    rest = np.setdiff1d(np.arange(len(cloud)), np.asarray(inliers, dtype=np.int64))
    if len(rest) == 0:
        return labels
    sub = pcd.select_by_index(rest.tolist())
    found = np.asarray(sub.cluster_dbscan(eps=eps, min_points=min_points))
    ids, counts = np.unique(found[found >= 0], return_counts=True)
    for rank, cluster in enumerate(ids[np.argsort(-counts)]):
        labels[rest[found == cluster]] = rank
    return labels


class FeatureCache:
    """Per-(dataset, episode, frame, camera) feature maps of one extractor, in memory (LRU)."""

    def __init__(self, extractor, capacity: int = 48) -> None:
        self.extractor = extractor
        self.capacity = capacity
        self._maps: OrderedDict[tuple, np.ndarray] = OrderedDict()
        self._lock = threading.Lock()

    def get(self, key: tuple, rgb: np.ndarray) -> np.ndarray:
        """(h, w, D) float32 feature map of ``rgb`` (H, W, 3) uint8, computed once per key."""
        with self._lock:
            if key in self._maps:
                self._maps.move_to_end(key)
                return self._maps[key]
        fmap = self.extractor.extract(rgb).features
        with self._lock:
            self._maps[key] = fmap
            while len(self._maps) > self.capacity:
                self._maps.popitem(last=False)
        return fmap


def build_scene(dataset, key: FrameKey, camera_names: Sequence[str], workspace: Box, voxel_size: float,
                features: FeatureCache) -> FrameScene:
    """Lift, fuse and voxel-downsample the chosen cameras of one frame, label the objects.

    Args:
        dataset: an open :class:`~kdil_studio.data.dataset.EpisodeDataset`.
        key: the frame.
        camera_names: cameras to fuse (empty = all of the dataset's).
        workspace: crop box, base frame.
        voxel_size: voxel edge, metres.
        features: the session's feature cache (its extractor makes the features).
    """
    timings: dict[str, float] = {}
    clock = time.perf_counter()

    def lap(name: str) -> None:
        nonlocal clock
        now = time.perf_counter()
        timings[name] = timings.get(name, 0.0) + 1000 * (now - clock)
        clock = now

    if not 0 <= key.episode < len(dataset):
        raise InputError(f"episode {key.episode} does not exist ({key.dataset} has {len(dataset)} episodes)")
    episode = dataset.episode(key.episode)
    if not 0 <= key.frame < episode.length:
        raise InputError(f"frame {key.frame} does not exist (episode {key.episode} has {episode.length} frames)")
    frame = episode.frame(key.frame)
    roles = list(episode.meta.get("objects", []))
    all_cams = dataset.cameras
    wanted = list(camera_names) or [c.name for c in all_cams]
    chosen = [(i, c) for i, c in enumerate(all_cams) if c.name in wanted]
    if not chosen:
        raise InputError(f"no camera selected; cameras: {', '.join(c.name for c in all_cams)}")
    lap("read")
    views, segs = [], {}
    for i, cam in chosen:
        rgb = frame[f"{cam.name}/rgb"]
        fmap = features.get((key.dataset, key.episode, key.frame, cam.name), rgb)
        views.append(View(rgb, frame[f"{cam.name}/depth"], cam, i, features=fmap))
        if f"{cam.name}/segmentation" in frame:
            segs[i] = frame[f"{cam.name}/segmentation"]
    lap("features")
    cloud = lift_views(views, workspace, voxel_size)
    lap("cloud")
    from_seg = len(segs) == len(chosen) and bool(roles)
    if from_seg:
        labels = np.full(len(cloud), -1, dtype=np.int16)
        for i, seg in segs.items():
            sel = cloud.camera_index == i
            px = cloud.pixels[sel]
            labels[sel] = seg[px[:, 1], px[:, 0]]
    else:
        labels = cluster_labels(cloud)
        n = int(labels.max()) + 1 if len(labels) else 0
        if not roles or n != len(roles):
            roles = roles if len(roles) == n else [f"cluster{j}" for j in range(n)]
    lap("labels")
    return FrameScene(key=key, cloud=cloud, labels=labels, roles=roles, cameras=[c for _, c in chosen],
                      camera_indices=[i for i, _ in chosen], from_segmentation=from_seg, timings_ms=timings)
