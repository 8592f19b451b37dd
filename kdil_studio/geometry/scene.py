"""The one scene-cloud builder: RGB-D frames of several cameras + a :class:`CloudConfig` → a :class:`SceneCloud`.

Everyone who turns frames into the cloud that templates are drawn on and matched in calls
:func:`scene_cloud` (the studio, the policy's observer, dataset matching, replays), so an
annotated frame and a matched frame are cropped, voxelised and cleaned the same way.

Steps: the configured cameras' frames are lifted (pixel-centre convention, see
:class:`~kdil_studio.geometry.camera.Camera`), fused, cropped to the workspace box and
voxel-downsampled with the mean feature of every voxel (:func:`~kdil_studio.geometry.cloud.lift_views`);
each point gets an object label, from the frames' segmentation when every camera has one,
else from removing the dominant plane (the table) and clustering the rest
(:func:`cluster_labels`). :meth:`SceneCloud.match_cloud` is the cloud templates are matched
in: the object points, with the table and background left out as :attr:`CloudConfig.table` says.
"""

from __future__ import annotations

import hashlib
import json
import threading
import time
from collections import OrderedDict
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field, replace
from typing import Any, Protocol

import numpy as np

from kdil_studio.errors import FormatError, InputError
from kdil_studio.geometry.camera import Camera
from kdil_studio.geometry.cloud import (
    Box,
    SemanticCloud,
    View,
    VoxelGeometry,
    Window,
    lift_geometry,
    lift_views,
    voxel_features,
)
from kdil_studio.geometry.normals import depth_normals

TABLE_MODES = ("auto", "segmentation", "plane", "keep")
"""How :meth:`SceneCloud.match_cloud` leaves out the table: ``auto`` by the segmentation when the
frame has one, else by the plane fit; ``segmentation`` / ``plane`` always that way (refused
when the frame has no segmentation); ``keep`` matches in the whole cloud."""
MAX_VOXEL_M = 0.1
"""Largest voxel edge accepted, metres (a coarser cloud has no object left to match)."""
MAX_PIXEL_STRIDE = 8
"""Largest :attr:`CloudConfig.pixel_stride` accepted."""
MAX_FEATURE_CROP = 1024
"""Largest :attr:`CloudConfig.feature_crop` margin accepted, pixels."""
CROP_ALIGN = 32
"""Feature windows start and end on multiples of this many pixels (kdil-dense's input multiple,
so a window's map lies on the whole image's feature grid)."""


@dataclass(frozen=True)
class CloudConfig:
    """How frames become a scene cloud; stored in ``session.json`` and ``run.json`` (``to_dict``)."""

    workspace: Box
    """Crop box in the robot base frame, metres."""
    voxel: float
    """Voxel edge, metres (0 < voxel <= :data:`MAX_VOXEL_M`)."""
    cameras: tuple[str, ...] = ()
    """Names of the cameras fused, in no particular order; empty: every camera of the frame."""
    table: str = "auto"
    """One of :data:`TABLE_MODES`."""
    pixel_stride: int = 1
    """Lift every n-th pixel of every n-th row (1: all, up to :data:`MAX_PIXEL_STRIDE`): n² times
    fewer pixels to lift and voxelise. Surfaces stay covered while n pixel footprints fit in a
    voxel edge (the simulated rig's 640 x 480 cameras: 1.6 mm pixels at 1 m, so n = 2 covers
    every 4 mm voxel there and n = 3 thins the cloud to about (4 / 4.8)² of its voxels)."""
    feature_crop: int | None = None
    """None: features of the whole image. A margin in pixels: matching clouds
    (``object_features``) extract features only on each camera's window around its object
    pixels grown by this margin (aligned to :data:`CROP_ALIGN`); the network sees less
    context there, so the features differ a little from the whole image's."""

    def __post_init__(self) -> None:
        lo = np.asarray(self.workspace.lower, np.float32).reshape(-1)
        hi = np.asarray(self.workspace.upper, np.float32).reshape(-1)
        if lo.shape != (3,) or hi.shape != (3,) or not (np.isfinite(lo).all() and np.isfinite(hi).all()):
            raise InputError("cloud workspace: lower and upper must be 3 finite numbers each (metres)")
        if np.any(lo >= hi):
            raise InputError("cloud workspace: every lower coordinate must be below its upper one")
        object.__setattr__(self, "workspace", Box(lo, hi))
        if isinstance(self.voxel, bool) or not isinstance(self.voxel, (int, float)) \
                or not 0 < self.voxel <= MAX_VOXEL_M:
            raise InputError(f"cloud voxel: expected a number in (0, {MAX_VOXEL_M}] metres, got {str(self.voxel)[:20]}")
        object.__setattr__(self, "voxel", float(self.voxel))
        if len(self.cameras) > 64 or not all(isinstance(c, str) and 0 < len(c) <= 64 for c in self.cameras):
            raise InputError("cloud cameras: expected a list of at most 64 camera names of 1-64 characters")
        object.__setattr__(self, "cameras", tuple(self.cameras))
        if self.table not in TABLE_MODES:
            raise InputError(f"cloud table: expected one of {', '.join(TABLE_MODES)}, got {self.table!r}")
        if not _is_int(self.pixel_stride) or not 1 <= self.pixel_stride <= MAX_PIXEL_STRIDE:
            raise InputError(f"cloud pixel_stride: expected an integer in [1, {MAX_PIXEL_STRIDE}], "
                             f"got {str(self.pixel_stride)[:20]}")
        if self.feature_crop is not None and (not _is_int(self.feature_crop)
                                              or not 0 <= self.feature_crop <= MAX_FEATURE_CROP):
            raise InputError(f"cloud feature_crop: expected null or a margin in [0, {MAX_FEATURE_CROP}] pixels, "
                             f"got {str(self.feature_crop)[:20]}")

    def to_dict(self) -> dict[str, Any]:
        """JSON-able form, coordinates rounded to the micrometre; :meth:`from_dict` reads it back to this config.

        ``pixel_stride`` and ``feature_crop`` appear only when not their defaults, so a config
        that uses neither has the form (and :meth:`key`, and match-cache keys) it had before
        they existed."""
        out = {"workspace": {"lower": [round(float(x), 6) for x in self.workspace.lower],
                             "upper": [round(float(x), 6) for x in self.workspace.upper]},
               "voxel": round(self.voxel, 6), "cameras": list(self.cameras), "table": self.table}
        if self.pixel_stride != 1:
            out["pixel_stride"] = self.pixel_stride
        if self.feature_crop is not None:
            out["feature_crop"] = self.feature_crop
        return out

    @staticmethod
    def from_dict(data: Any, where: str = "cloud") -> CloudConfig:
        """A config from :meth:`to_dict`'s form; :class:`FormatError` names the bad field under ``where``."""
        if not isinstance(data, dict):
            raise FormatError(f"{where}: expected an object with workspace, voxel, cameras, table")
        extra = sorted(set(data) - {"workspace", "voxel", "cameras", "table", "pixel_stride", "feature_crop"})
        if extra:
            raise FormatError(f"{where}.{extra[0]}: unknown field")
        ws = data.get("workspace")
        if not isinstance(ws, dict) or set(ws) != {"lower", "upper"}:
            raise FormatError(f"{where}.workspace: expected an object with lower and upper")
        for key in ("lower", "upper"):
            v = ws[key]
            if not isinstance(v, list) or len(v) != 3 or not all(_is_number(x) for x in v):
                raise FormatError(f"{where}.workspace.{key}: expected a list of 3 finite numbers (metres)")
        cams = data.get("cameras", [])
        if not isinstance(cams, list):
            raise FormatError(f"{where}.cameras: expected a list of camera names")
        try:
            return CloudConfig(Box(np.asarray(ws["lower"], np.float32), np.asarray(ws["upper"], np.float32)),
                               data.get("voxel"), tuple(cams), data.get("table", "auto"),
                               data.get("pixel_stride", 1), data.get("feature_crop"))
        except InputError as exc:
            raise FormatError(f"{where}: {exc}") from None

    def key(self) -> str:
        """A short hash of :meth:`to_dict`: what a cache of matches depends on (``cloud:<12 hex>``)."""
        text = json.dumps(self.to_dict(), sort_keys=True)
        return "cloud:" + hashlib.sha256(text.encode()).hexdigest()[:12]


def _is_int(v: Any) -> bool:
    """A JSON integer (no bool)."""
    return isinstance(v, int) and not isinstance(v, bool)


def _is_number(v: Any) -> bool:
    """A JSON number of plausible size for metres (|v| <= 1e6; 10**400 is no number here)."""
    return isinstance(v, (int, float)) and not isinstance(v, bool) and abs(v) <= 1e6 and bool(np.isfinite(v))


class Extractor(Protocol):
    """What :func:`scene_cloud` needs of a feature backend (:mod:`kdil_studio.features.base`)."""

    uses_normals: bool
    """Whether ``extract`` takes the view's surface normals."""

    def extract(self, rgb: np.ndarray, normals: np.ndarray | None = None) -> Any:
        """An object whose ``features`` is the (h, w, D) map of ``rgb`` (H, W, 3) uint8."""


def extract_view(extractor: Extractor, rgb: np.ndarray, depth: np.ndarray, camera: Camera,
                 window: Window | None) -> np.ndarray:
    """(h, w, D) feature map of one camera's image inside ``window`` (None: all of it).

    For an extractor that :attr:`~Extractor.uses_normals`, the normals come from the
    window's depth (:func:`~kdil_studio.geometry.normals.depth_normals`, principal point
    moved by the window's corner); ``depth`` is (H, W) uint16 millimetres or float metres.
    """
    image = crop_image(rgb, window)
    if not extractor.uses_normals:
        return extractor.extract(image).features
    return extractor.extract(image, normals=view_normals(depth, camera, window)).features


def view_normals(depth: np.ndarray, camera: Camera, window: Window | None = None) -> np.ndarray:
    """(h, w, 3) float32 camera-frame normals of one camera's (H, W) depth (uint16 millimetres or
    float metres) inside ``window`` (:func:`~kdil_studio.geometry.normals.depth_normals` of the
    window's depth, the principal point moved by its corner)."""
    u0, v0 = (0, 0) if window is None else window[:2]
    z = crop_image(camera.depth_metres(depth), window)
    return depth_normals(z, (camera.fx, camera.fy, camera.cx - u0, camera.cy - v0))


class FeatureCache:
    """Feature maps of one extractor by a caller's key (e.g. dataset, episode, frame, camera), LRU in memory.

    Args:
        extractor: the backend; :func:`extract_view` is called once per new key.
        capacity: maps kept.
    """

    def __init__(self, extractor: Extractor, capacity: int = 48) -> None:
        self.extractor = extractor
        self.capacity = capacity
        self._maps: OrderedDict[tuple, np.ndarray] = OrderedDict()
        self._lock = threading.Lock()

    def get(self, key: tuple, rgb: np.ndarray, depth: np.ndarray, camera: Camera, window: Window | None) -> np.ndarray:
        """(h, w, D) float32 feature map of one camera's image inside ``window``
        (:func:`extract_view`), computed once per ``key``."""
        with self._lock:
            if key in self._maps:
                self._maps.move_to_end(key)
                return self._maps[key]
        fmap = extract_view(self.extractor, rgb, depth, camera, window)
        with self._lock:
            self._maps[key] = fmap
            while len(self._maps) > self.capacity:
                self._maps.popitem(last=False)
        return fmap


@dataclass(frozen=True)
class SceneCloud:
    """The fused cloud of one multi-camera frame, with an object label per point."""

    cloud: SemanticCloud
    """Cropped, voxel-downsampled cloud, (N, 3) float32 base frame, (N, D) unit features or None."""
    labels: np.ndarray
    """(N,) int16 object index per point into :attr:`roles`; -1 = no object (table, background)."""
    roles: tuple[str, ...]
    """Object names the labels index: the segmentation's objects, or ``cluster0, cluster1, ...``
    (largest first) when the labels come from clustering."""
    from_segmentation: bool
    """True when :attr:`labels` come from the frames' segmentation, False from plane removal + clustering."""
    table: str
    """The config's :attr:`CloudConfig.table` mode."""
    cameras: tuple[Camera, ...]
    """The cameras fused; a point's ``camera_index`` indexes the camera list the frame came with."""
    camera_indices: tuple[int, ...]
    """Index of each of :attr:`cameras` in that list."""
    timings_ms: dict[str, float] = field(default_factory=dict)
    """Wall time of the stages (features, cloud, labels), milliseconds."""

    def object_mask(self, role: str) -> np.ndarray:
        """(N,) bool points of the object ``role``."""
        if role not in self.roles:
            raise InputError(f"object {role!r} is not in this frame; objects: {', '.join(self.roles) or 'none'}")
        return self.labels == self.roles.index(role)

    def match_cloud(self) -> SemanticCloud:
        """The cloud templates are matched in: every object point (labels >= 0), or the whole
        cloud when the table mode is ``keep``.

        Raises:
            InputError: no point is left (nothing but table inside the workspace).
        """
        cloud = self.cloud if self.table == "keep" else self.cloud.select(np.flatnonzero(self.labels >= 0))
        if len(cloud) == 0:
            raise InputError("the scene has no object points inside the workspace (check the cloud's workspace box "
                             "and cameras)")
        return cloud


FeatureSource = Callable[[int, "Window | None"], np.ndarray]
"""``(camera index, window)`` -> the (h, w, D) feature map of that camera's image inside
``window`` (None: the whole image); what :func:`scene_cloud` takes instead of an extractor (a cache)."""


def scene_cloud(rgb: Sequence[np.ndarray], depth: Sequence[np.ndarray], cameras: Sequence[Camera],
                config: CloudConfig, extractor: Extractor | None = None,
                segmentation: Sequence[np.ndarray | None] | None = None, roles: Sequence[str] = (),
                maps: FeatureSource | None = None, object_features: bool = False) -> SceneCloud:
    """The scene cloud of one frame of several cameras (module docstring).

    Args:
        rgb: per camera (H, W, 3) uint8 images, in ``cameras`` order.
        depth: per camera (H, W) uint16 millimetres (0 = invalid) or float metres.
        cameras: intrinsics and ``T_base_cam`` of each image; only those named by
            ``config.cameras`` (all when empty) are fused.
        config: workspace, voxel, cameras, table mode, pixel stride and feature crop.
        extractor: the feature backend; each fused camera's image (or window) is extracted once.
        segmentation: per camera (H, W) int16 object index (-1 none) or None; used for the
            labels when every fused camera has one and ``roles`` is given.
        roles: object names the segmentation indexes (e.g. a dataset episode's ``objects``).
        maps: where the feature maps come from instead of ``extractor`` (a cache).
        object_features: sample features only for the object points (labels >= 0), the
            table's and background's rows staying zero, when the table mode leaves them out
            of :meth:`SceneCloud.match_cloud`: the same match cloud at a fraction of the
            sampling cost (matching needs no more; the studio's heatmaps do). The geometry
            and labels come first, so with ``config.feature_crop`` the features are extracted
            only on the windows around the object pixels (:func:`feature_windows`).

    Returns:
        The :class:`SceneCloud`; features None when neither ``extractor`` nor ``maps`` is given.

    Raises:
        InputError: lists of different lengths, no camera selected, a named camera missing, or
            ``config.table`` needs a segmentation the frame does not have.
    """
    timings: dict[str, float] = {}
    clock = time.perf_counter()

    def lap(name: str) -> None:  # adds the time since the last lap to stage ``name``
        nonlocal clock
        now = time.perf_counter()
        timings[name] = timings.get(name, 0.0) + 1000 * (now - clock)
        clock = now

    n = len(cameras)
    if len(rgb) != n or len(depth) != n or (segmentation is not None and len(segmentation) != n):
        raise InputError(f"scene_cloud: {n} cameras need {n} RGB images, depths (and segmentations)")
    names = [c.name for c in cameras]
    missing = [c for c in config.cameras if c not in names]
    if missing:
        raise InputError(f"the cloud's cameras {missing} are not in the frame; its cameras: {', '.join(names)}")
    chosen = [i for i, c in enumerate(cameras) if not config.cameras or c.name in config.cameras]
    if not chosen:
        raise InputError(f"no camera selected; cameras: {', '.join(names)}")
    if maps is None and extractor is not None:
        def maps(i: int, window: Window | None) -> np.ndarray:
            return extract_view(extractor, rgb[i], depth[i], cameras[i], window)
    views = [View(np.asarray(rgb[i]), np.asarray(depth[i]), cameras[i], i) for i in chosen]
    segs = [None if segmentation is None else segmentation[i] for i in chosen]
    if object_features and config.table != "keep" and maps is not None:
        geometry = lift_geometry(views, config.workspace, config.voxel, config.pixel_stride)
        lap("cloud")
        labels, out_roles, from_seg = _labels(geometry.cloud, chosen, segs, roles, config)
        lap("labels")
        wanted = labels >= 0
        windows = [None] * len(views) if config.feature_crop is None else \
            feature_windows(geometry, wanted, views, config.feature_crop)
        views = [replace(v, features=maps(v.camera_index, w), window=w) for v, w in zip(views, windows)]
        lap("features")
        cloud = voxel_features(geometry, views, wanted)
        lap("cloud")
    else:
        if maps is not None:
            views = [replace(v, features=maps(v.camera_index, None)) for v in views]
        lap("features")
        cloud = lift_views(views, config.workspace, config.voxel, config.pixel_stride)
        lap("cloud")
        labels, out_roles, from_seg = _labels(cloud, chosen, segs, roles, config)
        lap("labels")
    return SceneCloud(cloud=cloud, labels=labels, roles=out_roles, from_segmentation=from_seg, table=config.table,
                      cameras=tuple(cameras[i] for i in chosen), camera_indices=tuple(chosen), timings_ms=timings)


def crop_image(image: np.ndarray, window: Window | None) -> np.ndarray:
    """The (v1 - v0, u1 - u0, ...) pixels of ``image`` inside ``window`` (all of it when None)."""
    image = np.asarray(image)
    if window is None:
        return image
    u0, v0, u1, v1 = window
    return np.ascontiguousarray(image[v0:v1, u0:u1])


def feature_windows(geometry: VoxelGeometry, wanted: np.ndarray, views: Sequence[View], margin: int) -> list[Window]:
    """Per view, the smallest window holding its pixels of the ``wanted`` (V,) voxels grown by
    ``margin`` pixels on every side, its corners moved out to multiples of :data:`CROP_ALIGN`
    and clipped to the image; a view with no such pixel gets the image's top-left
    ``CROP_ALIGN`` square (its map is never sampled)."""
    pixel_wanted = np.asarray(wanted, dtype=bool)[geometry.groups[1]]
    out: list[Window] = []
    for v in views:
        width, height = v.camera.width, v.camera.height
        px = geometry.pixels.pixels[pixel_wanted & (geometry.pixels.camera_index == v.camera_index)]
        if len(px) == 0:
            out.append((0, 0, min(width, CROP_ALIGN), min(height, CROP_ALIGN)))
            continue
        lo = px.min(axis=0).astype(np.int64) - margin
        hi = px.max(axis=0).astype(np.int64) + 1 + margin
        u0, v0 = (int(max(0, x)) // CROP_ALIGN * CROP_ALIGN for x in lo)
        u1 = min(width, -(-int(hi[0]) // CROP_ALIGN) * CROP_ALIGN)
        v1 = min(height, -(-int(hi[1]) // CROP_ALIGN) * CROP_ALIGN)
        out.append((u0, v0, u1, v1))
    return out


def _labels(cloud: SemanticCloud, chosen: Sequence[int], segs: Sequence[np.ndarray | None], roles: Sequence[str],
            config: CloudConfig) -> tuple[np.ndarray, tuple[str, ...], bool]:
    """(N,) int16 object labels of ``cloud`` (-1 none), the roles they index, and whether they
    came from the segmentation (of the ``chosen`` cameras' ``segs``) rather than the plane fit."""
    from_seg = bool(roles) and all(s is not None for s in segs)
    if config.table == "segmentation" and not from_seg:
        raise InputError("the cloud's table mode is 'segmentation' but the frame has no segmentation for every camera")
    if from_seg and config.table != "plane":
        labels = np.full(len(cloud), -1, dtype=np.int16)
        for i, seg in zip(chosen, segs):
            sel = cloud.camera_index == i
            px = cloud.pixels[sel]
            labels[sel] = np.asarray(seg)[px[:, 1], px[:, 0]]
        return labels, tuple(roles), True
    labels = cluster_labels(cloud)
    n_clusters = int(labels.max()) + 1 if len(labels) else 0
    return labels, tuple(roles) if len(roles) == n_clusters else tuple(f"cluster{j}" for j in range(n_clusters)), False


def frame_cloud(frame: Mapping[str, np.ndarray], cameras: Sequence[Camera], config: CloudConfig,
                extractor: Extractor | None = None, roles: Sequence[str] = (),
                features: FeatureCache | None = None, key: tuple = (), object_features: bool = False) -> SceneCloud:
    """:func:`scene_cloud` of a frame dict as datasets and the simulator store one:
    ``<cam>/rgb``, ``<cam>/depth`` and optional ``<cam>/segmentation`` per camera.

    Args:
        features: a cache to take the feature maps from, keyed ``(*key, <camera name>,
            <window>)`` (instead of ``extractor``); the result's ``timings_ms["features"]``
            is the cache's extraction (near 0 on a hit).
        object_features: see :func:`scene_cloud`.
    """
    fused = {i for i, c in enumerate(cameras) if not config.cameras or c.name in config.cameras}
    for i in sorted(fused):
        for kind in ("rgb", "depth"):
            if f"{cameras[i].name}/{kind}" not in frame:
                raise InputError(f"the frame has no {cameras[i].name}/{kind}; a scene cloud needs RGB and depth "
                                 "of every camera")
    # Cameras left out of the cloud get placeholders that are never read.
    empty = np.zeros((0,), np.uint8)
    rgb = [frame[f"{c.name}/rgb"] if i in fused else empty for i, c in enumerate(cameras)]
    depth = [frame[f"{c.name}/depth"] if i in fused else empty for i, c in enumerate(cameras)]
    seg = [frame.get(f"{c.name}/segmentation") for c in cameras]
    source = None
    if features is not None:
        def source(i: int, window: Window | None) -> np.ndarray:
            return features.get((*key, cameras[i].name, window), rgb[i], depth[i], cameras[i], window)
    return scene_cloud(rgb, depth, cameras, config, extractor=None if source is not None else extractor,
                       segmentation=seg, roles=roles, maps=source, object_features=object_features)


PLANE_SAMPLE = 4096
"""Points each RANSAC plane hypothesis is scored on (:func:`table_plane`)."""


def table_plane(points: np.ndarray, distance: float, iterations: int = 200, seed: int = 0) -> np.ndarray:
    """(N,) bool: the points within ``distance`` metres of the dominant plane of the (N, 3)
    ``points``: RANSAC over ``iterations`` seeded triples, each scored on the same seeded sample
    of at most :data:`PLANE_SAMPLE` points (the plane with the most inliers there, the first of
    equals), then refitted by least squares to its inliers among all points.

    Deterministic for a seed. open3d's ``segment_plane`` is not: its iterations run on parallel
    threads that share one random generator, so under CPU load it returned one of two planes
    for the same mug frame and seed (730 of 73 505 labels differing)."""
    points = np.asarray(points, dtype=np.float64)
    rng = np.random.default_rng(seed)
    a, b, c = (points[rng.integers(0, len(points), iterations)] for _ in range(3))
    normals = np.cross(b - a, c - a)
    length = np.linalg.norm(normals, axis=1)
    ok = length > 1e-12
    normals[ok] /= length[ok, None]
    offsets = -np.einsum("ij,ij->i", normals, a)
    sample = points[rng.choice(len(points), min(len(points), PLANE_SAMPLE), replace=False)]
    counts = (np.abs(sample @ normals.T + offsets) <= distance).sum(axis=0)
    counts[~ok] = -1
    best = int(np.argmax(counts))
    inliers = np.abs(points @ normals[best] + offsets[best]) <= distance
    centre = points[inliers].mean(axis=0)
    normal = np.linalg.svd(points[inliers] - centre, full_matrices=False)[2][-1]
    return np.abs((points - centre) @ normal) <= distance


def cluster_labels(cloud: SemanticCloud, plane_distance: float = 0.006, eps: float = 0.012,
                   min_points: int = 20) -> np.ndarray:
    """(N,) int16 object labels without a segmentation: remove the table plane
    (:func:`table_plane`, seed 0), cluster the rest (open3d's DBSCAN); clusters ordered by
    size, largest first; -1 = none (the plane and points in no cluster)."""
    import open3d as o3d

    labels = np.full(len(cloud), -1, dtype=np.int16)
    if len(cloud) < 10:
        return labels
    rest = np.flatnonzero(~table_plane(cloud.points, plane_distance))
    if len(rest) == 0:
        return labels
    sub = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(cloud.points[rest].astype(np.float64)))
    found = np.asarray(sub.cluster_dbscan(eps=eps, min_points=min_points))
    ids, counts = np.unique(found[found >= 0], return_counts=True)
    for rank, cluster in enumerate(ids[np.argsort(-counts)]):
        labels[rest[found == cluster]] = rank
    return labels
