"""The semantic point cloud: lifting RGB-D (+ features) into the robot base frame.

A :class:`SemanticCloud` is the one currency between lifting, sampling, matching
and the UI. Fields are parallel arrays over N points.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, replace

import numpy as np

from kdil_studio.errors import InputError
from kdil_studio.geometry.camera import Camera


@dataclass(frozen=True)
class Box:
    """An axis-aligned box in the robot base frame (the workspace)."""

    lower: np.ndarray
    """(3,) float32 minimum corner, metres."""
    upper: np.ndarray
    """(3,) float32 maximum corner, metres."""

    def contains(self, points: np.ndarray) -> np.ndarray:
        """(N,) bool: which of the (N, 3) points lie inside (borders included)."""
        return np.all((points >= self.lower) & (points <= self.upper), axis=1)


@dataclass(frozen=True)
class SemanticCloud:
    """N points with color, optional semantic feature and the pixel each came from."""

    points: np.ndarray
    """(N, 3) float32 positions in the robot base frame, metres."""
    colors: np.ndarray
    """(N, 3) uint8 RGB."""
    features: np.ndarray | None
    """(N, D) float32 semantic features, or None for a geometry-only cloud."""
    pixels: np.ndarray
    """(N, 2) int32 source pixel (u = column, v = row); -1 where a point has no pixel."""
    camera_index: np.ndarray
    """(N,) int16 index of the source camera; -1 where a point has no camera."""
    unit_features: bool = False
    """Every feature row has unit L2 norm or is all zero, as :func:`voxel_downsample` and
    :func:`lift_views` make them; matching then skips a pass over the (N, D) features."""

    def __len__(self) -> int:
        return int(self.points.shape[0])

    def select(self, index: np.ndarray) -> SemanticCloud:
        """The sub-cloud at ``index`` (a boolean mask (N,) or integer indices)."""
        return SemanticCloud(
            points=self.points[index],
            colors=self.colors[index],
            features=None if self.features is None else self.features[index],
            pixels=self.pixels[index],
            camera_index=self.camera_index[index],
            unit_features=self.unit_features,
        )


def unit_rows(x: np.ndarray, in_place: bool = False) -> np.ndarray:
    """(N, D) float rows scaled to unit L2 norm, dtype kept; zero rows stay zero.

    ``in_place`` overwrites ``x`` (no (N, D) temporary)."""
    x = np.asarray(x)
    norm = np.sqrt(np.einsum("nd,nd->n", x, x))[:, None]
    return np.divide(x, norm, out=x if in_place else np.zeros_like(x), where=norm > 0)


def empty_cloud(dim: int | None) -> SemanticCloud:
    """A cloud with no points; ``dim`` is the feature dimension D, or None for no features."""
    return SemanticCloud(
        points=np.zeros((0, 3), dtype=np.float32),
        colors=np.zeros((0, 3), dtype=np.uint8),
        features=None if dim is None else np.zeros((0, dim), dtype=np.float32),
        pixels=np.zeros((0, 2), dtype=np.int32),
        camera_index=np.zeros((0,), dtype=np.int16),
    )


CHUNK_FLOATS = 256 * 384
"""Float32 values per row block of :func:`sample_feature_map`'s temporaries (384 KiB)."""


def _distinct(values: np.ndarray, size: int) -> tuple[np.ndarray, np.ndarray]:
    """``np.unique(values, return_inverse=True)``; in O(N) for integers in ``[0, size)``."""
    if not np.issubdtype(values.dtype, np.integer) or len(values) == 0 \
            or values.min() < 0 or values.max() >= size:
        return np.unique(values, return_inverse=True)
    present = np.zeros(size, dtype=bool)
    present[values] = True
    rank = np.cumsum(present) - 1
    return np.flatnonzero(present).astype(values.dtype), rank[values]


def sample_feature_map(fmap: np.ndarray, pixels: np.ndarray, image_size: tuple[int, int]) -> np.ndarray:
    """Bilinearly sample a feature map that covers the image uniformly, at given pixels only.

    A pixel centre (u, v) maps to feature-map coordinates
    ``x_f = (u + 0.5) * w / W - 0.5`` and ``y_f = (v + 0.5) * h / H - 0.5``, clamped to
    ``[0, w - 1]`` and ``[0, h - 1]`` (feature cells have their centres at integers, like
    pixels). A full-resolution map (h, w) = (H, W) with integer pixels is gathered exactly.

    Args:
        fmap: (h, w, D) float32 or float16 feature map (channels last).
        pixels: (N, 2) pixel coordinates (u = column, v = row) in the image.
        image_size: (W, H) of the image the pixels index, pixels.

    Returns:
        (N, D) float32 features. Memory is O(N * D); no (H, W, D) map is built.
    """
    fmap = np.asarray(fmap)
    pixels = np.asarray(pixels)
    if fmap.ndim != 3 or fmap.dtype not in (np.float32, np.float16):
        raise InputError(f"feature map must be (h, w, D) float32 or float16, got {fmap.shape} {fmap.dtype}")
    if pixels.ndim != 2 or pixels.shape[1] != 2:
        raise InputError(f"pixels must have shape (N, 2), got {pixels.shape}")
    h, w, dim = fmap.shape
    width, height = image_size
    if (h, w) == (height, width) and np.issubdtype(pixels.dtype, np.integer):
        return fmap[pixels[:, 1], pixels[:, 0]].astype(np.float32)
    # Separable: interpolate along x once per distinct column u, then along y per pixel,
    # so each output row costs two gathers instead of four. Per pixel the arithmetic is
    # the same whether or not columns are shared: row(y) = f[y, x0] (1 - a_x) + f[y, x1] a_x
    # (float32), out = row(y0) + (row(y1) - row(y0)) a_y.
    columns, column_of = _distinct(pixels[:, 0], width)
    shared = h * len(columns) <= len(pixels)  # else (few or sub-pixel samples) x-interpolate per pixel
    if not shared:
        columns = pixels[:, 0]
    xf = np.clip((columns.astype(np.float32) + 0.5) * (w / width) - 0.5, 0, w - 1)
    yf = np.clip((pixels[:, 1].astype(np.float32) + 0.5) * (h / height) - 0.5, 0, h - 1)
    x0 = np.floor(xf).astype(np.intp)
    y0 = np.floor(yf).astype(np.intp)
    x1 = np.minimum(x0 + 1, w - 1)
    y1 = np.minimum(y0 + 1, h - 1)
    ax = (xf - x0).astype(np.float32)[:, None]
    ay = (yf - y0).astype(np.float32)[:, None]
    if shared:  # (h * U, D) float32 x-interpolated rows; at most N * D
        rows = (fmap[:, x0] * (1 - ax) + fmap[:, x1] * ax).reshape(h * len(columns), dim)
    # Chunks of 384 KiB of float32 temporaries (256 pixels at D = 384, 3072 at D = 32) keep
    # them in cache while the loop's per-chunk overhead stays small.
    out = np.empty((len(pixels), dim), dtype=np.float32)
    chunk = max(256, CHUNK_FLOATS // dim)
    for start in range(0, len(pixels), chunk):
        s = slice(start, start + chunk)
        if shared:
            top = np.take(rows, y0[s] * len(columns) + column_of[s], axis=0)
            bottom = np.take(rows, y1[s] * len(columns) + column_of[s], axis=0)
        else:
            a = ax[s]
            top = fmap[y0[s], x0[s]] * (1 - a) + fmap[y0[s], x1[s]] * a
            bottom = fmap[y1[s], x0[s]] * (1 - a) + fmap[y1[s], x1[s]] * a
        bottom -= top
        bottom *= ay[s]
        np.add(top, bottom, out=out[s])
    return out


def lift(
    rgb: np.ndarray,
    depth: np.ndarray,
    camera: Camera,
    features: np.ndarray | None = None,
    mask: np.ndarray | None = None,
    workspace: Box | None = None,
    camera_index: int = 0,
    stride: int = 1,
) -> SemanticCloud:
    """Lift one RGB-D frame (+ a feature map) into a cloud in the robot base frame.

    A pixel becomes a point when it lies on the ``stride`` grid (row and column multiples
    of ``stride``), its depth is valid (see :meth:`Camera.depth_metres`), ``mask`` is
    True there, and the point lies inside ``workspace``. Features are sampled
    (:func:`sample_feature_map`) at the surviving pixels only.

    Args:
        rgb: (H, W, 3) uint8.
        depth: (H, W) uint16 millimetres or float32/float64 metres.
        camera: the camera that took the frame; (H, W) must match it.
        features: (H, W, D) or lower-resolution (h, w, D) float32/float16 map, or None.
        mask: (H, W) bool, or None for all pixels.
        workspace: keep only points inside this box, or None for all.
        camera_index: stored in :attr:`SemanticCloud.camera_index` for every point.
        stride: lift every ``stride``-th pixel of every ``stride``-th row (1: all);
            ``stride``² times fewer points to unproject, crop and voxelise.

    Returns:
        The cloud; points in row-major pixel order, features (N, D) float32 or None.
    """
    if isinstance(stride, bool) or not isinstance(stride, int) or stride < 1:
        raise InputError(f"stride must be an integer >= 1, got {stride!r}")
    z = camera.depth_metres(depth)
    shape = (camera.height, camera.width)
    rgb = np.asarray(rgb)
    if rgb.shape != (*shape, 3) or rgb.dtype != np.uint8:
        raise InputError(f"rgb must be ({shape[0]}, {shape[1]}, 3) uint8, got {rgb.shape} {rgb.dtype}")
    valid = np.isfinite(z)
    if mask is not None:
        mask = np.asarray(mask)
        if mask.shape != shape or mask.dtype != np.bool_:
            raise InputError(f"mask must be ({shape[0]}, {shape[1]}) bool, got {mask.shape} {mask.dtype}")
        valid &= mask
    if stride > 1:
        valid = valid[::stride, ::stride]
    v, u = np.nonzero(valid)
    if stride > 1:
        v, u = v * stride, u * stride
    pixels = np.stack([u, v], axis=1).astype(np.int32)
    points = camera.unproject(pixels, z[v, u])
    if workspace is not None:
        keep = workspace.contains(points)
        points, pixels = points[keep], pixels[keep]
    return SemanticCloud(
        points=points,
        colors=rgb[pixels[:, 1], pixels[:, 0]],
        features=None if features is None else sample_feature_map(features, pixels, (camera.width, camera.height)),
        pixels=pixels,
        camera_index=np.full(len(points), camera_index, dtype=np.int16),
    )


def fuse(clouds: Sequence[SemanticCloud]) -> SemanticCloud:
    """Concatenate clouds (e.g. from several cameras) in the given order.

    All clouds must have features of one dimension D, or all have none.
    """
    if len(clouds) == 0:
        raise InputError("fuse needs at least one cloud")
    dims = {None if c.features is None else c.features.shape[1] for c in clouds}
    if len(dims) != 1:
        raise InputError(f"cannot fuse clouds with different feature dimensions {sorted(dims, key=str)}")
    return SemanticCloud(
        points=np.concatenate([c.points for c in clouds]),
        colors=np.concatenate([c.colors for c in clouds]),
        features=None if dims == {None} else np.concatenate([c.features for c in clouds]),
        pixels=np.concatenate([c.pixels for c in clouds]),
        camera_index=np.concatenate([c.camera_index for c in clouds]),
        unit_features=all(c.unit_features for c in clouds),
    )


def crop(cloud: SemanticCloud, box: Box) -> SemanticCloud:
    """The points of ``cloud`` inside ``box`` (borders included), order kept."""
    return cloud.select(box.contains(cloud.points))


def voxel_downsample(cloud: SemanticCloud, voxel_size: float) -> SemanticCloud:
    """One point per occupied voxel of a grid aligned with the base-frame origin.

    Each output point has the mean position, the mean color (rounded half up to uint8)
    and the direction of the mean feature of its voxel, scaled to unit length (zero
    stays zero), so the cloud has :attr:`~SemanticCloud.unit_features`; cosine
    similarity, the only way features are compared, is that of the mean feature.
    Pixel and camera index are those of the voxel's first input point. Output order is
    the lexicographic order of the voxel indices (ix, iy, iz), so it is deterministic.

    Args:
        cloud: the input cloud.
        voxel_size: voxel edge length, metres, > 0.
    """
    if not voxel_size > 0:
        raise InputError(f"voxel_size must be > 0 metres, got {voxel_size}")
    if len(cloud) == 0:
        return cloud
    groups = _voxel_groups(cloud.points, voxel_size)
    features = None
    if cloud.features is not None:
        import torch  # here, not at the top: reading a template file needs no torch (CLI start-up)

        sums = torch.zeros((len(groups[0]), cloud.features.shape[1]), dtype=torch.float32)
        sums.index_add_(0, torch.from_numpy(groups[1]), torch.from_numpy(np.ascontiguousarray(cloud.features, np.float32)))
        features = unit_rows(sums.numpy())
    return _merge_voxels(cloud, groups, features)


def _voxel_groups(points: np.ndarray, voxel_size: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Voxels of (N, 3) points: first point index (V,), voxel of each point (N,) and counts (V,).

    Voxels are in lexicographic order of their indices (ix, iy, iz); a voxel's first point
    is its earliest in input order.
    """
    keys = np.floor(points / np.float32(voxel_size)).astype(np.int64)
    keys -= keys.min(axis=0)
    extent = keys.max(axis=0) + 1
    if float(np.prod(extent.astype(np.float64))) < 2.0 ** 62:  # one int64 key per voxel, same order
        keys = (keys[:, 0] * extent[1] + keys[:, 1]) * extent[2] + keys[:, 2]
        order = np.argsort(keys, kind="stable")  # stable: ties keep input order
    else:
        order = np.lexsort((keys[:, 2], keys[:, 1], keys[:, 0]))
    sorted_keys = keys[order].reshape(len(order), -1)
    is_start = np.ones(len(order), dtype=bool)
    is_start[1:] = np.any(sorted_keys[1:] != sorted_keys[:-1], axis=1)
    inverse = np.empty(len(order), dtype=np.int64)
    inverse[order] = np.cumsum(is_start) - 1
    return order[is_start], inverse, np.bincount(inverse)


def _merge_voxels(
    cloud: SemanticCloud, groups: tuple[np.ndarray, np.ndarray, np.ndarray], features: np.ndarray | None
) -> SemanticCloud:
    """The voxel cloud of ``groups`` (see :func:`_voxel_groups`): mean positions and colors, the
    first point's pixel and camera, and the given (V, D) unit features (or None)."""
    first, inverse, counts = groups

    def mean3(values: np.ndarray) -> np.ndarray:
        return np.stack([np.bincount(inverse, weights=values[:, i]) for i in range(3)], axis=1) / counts[:, None]

    return SemanticCloud(
        points=mean3(cloud.points).astype(np.float32),
        colors=np.clip(np.floor(mean3(cloud.colors) + 0.5), 0, 255).astype(np.uint8),
        features=features,
        pixels=cloud.pixels[first],
        camera_index=cloud.camera_index[first],
        unit_features=features is not None,
    )


FEATURE_BLOCK = 16384
"""Pixels whose features :func:`lift_views` samples at once (16384 x 384 float32 = 25 MB)."""


Window = tuple[int, int, int, int]
"""``(u0, v0, u1, v1)``: the image pixels with u0 <= u < u1 and v0 <= v < v1."""


@dataclass(frozen=True)
class View:
    """One camera's RGB-D frame (+ its feature map) for :func:`lift_views`."""

    rgb: np.ndarray
    """(H, W, 3) uint8."""
    depth: np.ndarray
    """(H, W) uint16 millimetres or float metres."""
    camera: Camera
    camera_index: int
    """Stored in :attr:`SemanticCloud.camera_index` for this view's points."""
    features: np.ndarray | None = None
    """(h, w, D) feature map covering :attr:`window` (the whole image when None), or None."""
    mask: np.ndarray | None = None
    """(H, W) bool pixels to lift, or None for all."""
    window: Window | None = None
    """The pixels ``features`` covers, or None for the whole image; only :func:`voxel_features`
    reads a windowed map (its pixels outside the window must not be sampled)."""


def lift_views(views: Sequence[View], workspace: Box | None, voxel_size: float | None,
               stride: int = 1) -> SemanticCloud:
    """The scene cloud of several views: lift, fuse, crop, voxel-downsample.

    The same cloud as ``voxel_downsample(fuse([lift(..., features=...) for each view]))``:
    each voxel's feature is the unit direction of the mean of the bilinear samples at
    all its pixels (:func:`voxel_features`).

    Args:
        views: at least one view, distinct ``camera_index``; all with a feature map or
            all without.
        workspace: crop box, base frame, or None.
        voxel_size: voxel edge, metres, or None to keep every pixel.
        stride: :func:`lift`'s pixel stride.

    Returns:
        The cloud, features (N, D) float32 or None; unit features when voxelised.
    """
    with_features = _check_views(views)
    if any(v.window is not None for v in views):
        raise InputError("lift_views samples whole-image feature maps; a windowed map goes through voxel_features")
    if voxel_size is None or not with_features:
        cloud = fuse([lift(v.rgb, v.depth, v.camera, features=v.features, mask=v.mask, workspace=workspace,
                           camera_index=v.camera_index, stride=stride) for v in views])
        return cloud if voxel_size is None else voxel_downsample(cloud, voxel_size)
    return voxel_features(lift_geometry(views, workspace, voxel_size, stride), views)


def _check_views(views: Sequence[View]) -> bool:
    """Whether the views have feature maps; InputError unless there is at least one view,
    each with its own camera index, and all or none have a map."""
    if not views:
        raise InputError("lift_views needs at least one view")
    if len({v.camera_index for v in views}) != len(views):
        raise InputError("every view needs its own camera_index")
    with_features = {v.features is not None for v in views}
    if len(with_features) != 1:
        raise InputError("either every view has a feature map or none has")
    return with_features == {True}


@dataclass(frozen=True)
class VoxelGeometry:
    """The voxel cloud of several views before its features: what :func:`voxel_features` completes."""

    pixels: SemanticCloud
    """Every lifted pixel inside the workspace (fused, no features)."""
    groups: tuple[np.ndarray, np.ndarray, np.ndarray]
    """:func:`_voxel_groups` of ``pixels``."""
    cloud: SemanticCloud
    """One point per voxel (mean position and colour, first pixel), features None."""


def lift_geometry(views: Sequence[View], workspace: Box | None, voxel_size: float, stride: int = 1) -> VoxelGeometry:
    """Lift (every ``stride``-th pixel, :func:`lift`), fuse, crop and voxelise the views'
    depth, without sampling any feature."""
    _check_views(views)
    if not voxel_size > 0:
        raise InputError(f"voxel_size must be > 0 metres, got {voxel_size}")
    pixels = fuse([lift(v.rgb, v.depth, v.camera, mask=v.mask, workspace=workspace, camera_index=v.camera_index,
                        stride=stride) for v in views])
    if len(pixels) == 0:
        none = np.zeros(0, dtype=np.int64)
        return VoxelGeometry(pixels, (none, none, none), pixels)
    groups = _voxel_groups(pixels.points, voxel_size)
    return VoxelGeometry(pixels, groups, _merge_voxels(pixels, groups, None))


def voxel_features(geometry: VoxelGeometry, views: Sequence[View], where: np.ndarray | None = None) -> SemanticCloud:
    """``geometry``'s cloud with each voxel's feature: the unit direction of the mean of the
    bilinear samples (:func:`sample_feature_map`) of the views' maps at all its pixels.

    torch's ``index_add_`` sums the samples (deterministic on CPU and 5-10x faster than
    ``np.add.at`` for (N, D) rows); they are taken and summed per view in blocks of
    :data:`FEATURE_BLOCK` pixels, so memory is O(voxels x D), never O(pixels x D) (a DINOv2
    map has D = 384).

    Args:
        geometry: :func:`lift_geometry` of ``views``.
        views: the same views, each with a feature map; a map with a :attr:`View.window`
            covers that window only, and every wanted pixel of its view must lie inside it.
        where: (V,) bool voxels whose features are wanted, or None for all; the others get
            zero rows (what the sampling of their pixels costs is saved).
    """
    dim = views[0].features.shape[-1]
    if len(geometry.pixels) == 0:
        return empty_cloud(dim)
    import torch

    first, inverse, _ = geometry.groups
    wanted = None if where is None else np.asarray(where, dtype=bool)[inverse]
    sums = torch.zeros((len(first), dim), dtype=torch.float32)
    for v in views:
        mine = geometry.pixels.camera_index == v.camera_index
        mine = np.flatnonzero(mine if wanted is None else mine & wanted)
        u0, v0, u1, v1 = (0, 0, v.camera.width, v.camera.height) if v.window is None else v.window
        px = geometry.pixels.pixels[mine] - np.array([u0, v0], dtype=np.int32)  # in the map's window
        if len(px) and (px.min() < 0 or px[:, 0].max() >= u1 - u0 or px[:, 1].max() >= v1 - v0):
            raise InputError(f"camera {v.camera.name!r}: a wanted pixel lies outside its feature window {v.window}")
        for start in range(0, len(mine), FEATURE_BLOCK):
            block = slice(start, start + FEATURE_BLOCK)
            samples = sample_feature_map(v.features, px[block], (u1 - u0, v1 - v0))
            sums.index_add_(0, torch.from_numpy(inverse[mine[block]]), torch.from_numpy(samples))
    return replace(geometry.cloud, features=unit_rows(sums.numpy()), unit_features=True)
