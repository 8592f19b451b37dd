"""Geometry: rotations, Sim3, Umeyama, the camera model and semantic-cloud operations.

Errors are asserted in millimetres (positions) or degrees (rotations).
"""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from kdil_studio.errors import FormatError, InputError
from kdil_studio.geometry.camera import Camera
from kdil_studio.geometry.cloud import (
    Box,
    SemanticCloud,
    crop,
    empty_cloud,
    fuse,
    lift,
    sample_feature_map,
    voxel_downsample,
)
from kdil_studio.geometry.transforms import (
    Sim3,
    random_rotation,
    rotation_from_6d,
    rotation_to_6d,
    umeyama,
    umeyama_batched,
)

MM = 1000.0


def rotation_angle_deg(a: np.ndarray, b: np.ndarray) -> float:
    """Geodesic angle between two rotations, degrees."""
    cos = (np.trace(a.astype(np.float64).T @ b) - 1.0) / 2.0
    return float(np.degrees(np.arccos(np.clip(cos, -1.0, 1.0))))


def random_sim3(rng: np.random.Generator) -> Sim3:
    return Sim3(
        float(rng.uniform(0.5, 2.0)),
        random_rotation(rng),
        rng.uniform(-0.5, 0.5, size=3).astype(np.float32),
    )


# --------------------------------------------------------------------------- rotations


def test_rotation_6d_round_trip() -> None:
    rng = np.random.default_rng(0)
    rots = np.stack([random_rotation(rng) for _ in range(50)])
    back = rotation_from_6d(rotation_to_6d(rots))
    assert back.shape == (50, 3, 3)
    assert np.abs(back - rots).max() < 1e-5


def test_rotation_from_noisy_6d_is_gram_schmidt() -> None:
    rng = np.random.default_rng(1)
    rots = np.stack([random_rotation(rng) for _ in range(50)]).astype(np.float64)
    d6 = 1.7 * rotation_to_6d(rots) + rng.normal(scale=0.02, size=(50, 6))
    out = rotation_from_6d(d6)
    # Proper rotations.
    assert np.abs(np.einsum("nji,njk->nik", out, out) - np.eye(3)).max() < 1e-12
    assert np.abs(np.linalg.det(out) - 1.0).max() < 1e-12
    # First column is the normalised first half; second lies in span(a, b).
    a = d6[:, :3] / np.linalg.norm(d6[:, :3], axis=1, keepdims=True)
    assert np.abs(out[:, :, 0] - a).max() < 1e-12
    normal = np.cross(d6[:, :3], d6[:, 3:])
    assert np.abs(np.sum(out[:, :, 1] * normal, axis=1)).max() < 1e-12
    # And close to the rotations the noise was added to (noise 0.02 on length-1.7 axes).
    assert max(rotation_angle_deg(r, o) for r, o in zip(rots, out)) < 3.0


# --------------------------------------------------------------------------- Sim3


def test_sim3_apply_inverse_compose() -> None:
    rng = np.random.default_rng(2)
    a, b = random_sim3(rng), random_sim3(rng)
    x = rng.uniform(-1, 1, size=(100, 3)).astype(np.float32)
    assert np.abs(a.inverse().apply(a.apply(x)) - x).max() * MM < 1e-3
    assert np.abs(a.compose(b).apply(x) - a.apply(b.apply(x))).max() * MM < 1e-3
    ident = a.compose(a.inverse())
    assert abs(ident.scale - 1.0) < 1e-6
    assert np.abs(ident.rotation - np.eye(3)).max() < 1e-5
    assert np.abs(ident.translation).max() * MM < 1e-3
    again = Sim3.from_matrix(a.matrix())
    assert abs(again.scale - a.scale) < 1e-5
    assert np.abs(again.rotation - a.rotation).max() < 1e-5
    assert np.abs(again.apply(x) - a.apply(x)).max() * MM < 1e-3
    loaded = Sim3.from_dict(json.loads(json.dumps(a.to_dict())))
    assert np.abs(loaded.apply(x) - a.apply(x)).max() * MM < 1e-3


# --------------------------------------------------------------------------- Umeyama


def test_umeyama_recovers_sim3_from_noisy_points() -> None:
    rng = np.random.default_rng(3)
    truth = random_sim3(rng)
    src = rng.uniform(-0.1, 0.1, size=(200, 3)).astype(np.float32)
    dst = truth.apply(src) + rng.normal(scale=0.001, size=(200, 3)).astype(np.float32)  # 1 mm noise
    est = umeyama(src, dst)
    assert abs(est.scale / truth.scale - 1.0) < 0.01
    assert rotation_angle_deg(est.rotation, truth.rotation) < 0.5
    assert np.abs(est.apply(src) - truth.apply(src)).max() * MM < 1.0
    rms = np.sqrt(np.mean(np.sum((est.apply(src) - dst) ** 2, axis=1))) * MM
    assert 1.4 < rms < 1.9  # ≈ sqrt(3) mm: the fit absorbs the noise, not more


def test_umeyama_rigid_keeps_unit_scale() -> None:
    rng = np.random.default_rng(4)
    truth = Sim3(1.0, random_rotation(rng), np.array([0.1, -0.2, 0.3], dtype=np.float32))
    src = rng.uniform(-0.2, 0.2, size=(30, 3)).astype(np.float32)
    est = umeyama(src, truth.apply(src), with_scale=False)
    assert est.scale == 1.0
    assert np.abs(est.apply(src) - truth.apply(src)).max() * MM < 0.01


def test_umeyama_planar_and_mirrored_data_give_proper_rotation() -> None:
    rng = np.random.default_rng(5)
    truth = random_sim3(rng)
    planar = np.zeros((40, 3), dtype=np.float32)
    planar[:, :2] = rng.uniform(-0.1, 0.1, size=(40, 2))
    est = umeyama(planar, truth.apply(planar))
    assert abs(np.linalg.det(est.rotation) - 1.0) < 1e-5
    assert np.abs(est.apply(planar) - truth.apply(planar)).max() * MM < 0.01
    assert rotation_angle_deg(est.rotation, truth.rotation) < 0.01

    src = rng.uniform(-0.1, 0.1, size=(40, 3)).astype(np.float32)
    mirrored = src * np.array([1.0, 1.0, -1.0], dtype=np.float32)
    est = umeyama(src, mirrored)
    assert abs(np.linalg.det(est.rotation) - 1.0) < 1e-5


def test_umeyama_zero_weights_ignore_outliers() -> None:
    rng = np.random.default_rng(6)
    truth = random_sim3(rng)
    src = rng.uniform(-0.1, 0.1, size=(30, 3)).astype(np.float32)
    dst = truth.apply(src)
    dst[20:] += rng.uniform(0.3, 0.5, size=(10, 3)).astype(np.float32)  # 10 gross outliers
    weights = np.ones(30, dtype=np.float32)
    weights[20:] = 0.0
    est = umeyama(src, dst, weights=weights)
    assert np.abs(est.apply(src[:20]) - dst[:20]).max() * MM < 0.01
    unweighted = umeyama(src, dst)
    assert np.abs(unweighted.apply(src[:20]) - dst[:20]).max() * MM > 50.0


def test_umeyama_batched_matches_per_batch() -> None:
    rng = np.random.default_rng(7)
    src = rng.uniform(-0.1, 0.1, size=(8, 8, 3))
    dst = np.stack([random_sim3(rng).apply(s) for s in src]) + rng.normal(scale=0.002, size=(8, 8, 3))
    dst[6] = src[6] * np.array([1.0, 1.0, -1.0])  # mirrored: the reflection fix must give a rotation
    src[7, :, 2] = 0.0  # planar, as every 3-point RANSAC sample is
    dst[7] = random_sim3(rng).apply(src[7])
    weights = rng.uniform(0.2, 1.0, size=(8, 8))
    scale, rot, trans = umeyama_batched(torch.from_numpy(src), torch.from_numpy(dst), torch.from_numpy(weights))
    assert scale.shape == (8,) and rot.shape == (8, 3, 3) and trans.shape == (8, 3)
    assert np.allclose(np.linalg.det(rot.numpy()), 1.0, atol=1e-6)
    for b in range(8):
        one = umeyama(src[b], dst[b], weights=weights[b])
        assert abs(float(scale[b]) - one.scale) < 1e-5
        assert np.abs(rot[b].numpy() - one.rotation).max() < 1e-5
        assert np.abs(trans[b].numpy() - one.translation).max() * MM < 1e-3


def test_umeyama_rejects_bad_shapes() -> None:
    with pytest.raises(InputError):
        umeyama(np.zeros((5, 3)), np.zeros((4, 3)))
    with pytest.raises(InputError):
        umeyama(np.zeros((2, 3)), np.zeros((2, 3)))


# --------------------------------------------------------------------------- camera


def table_camera(width: int = 64, height: int = 48) -> Camera:
    """A camera 0.6 m above the table looking down at 45°-ish, small image for speed."""
    return Camera.look_at("front", eye=(0.5, -0.4, 0.6), target=(0.5, 0.1, 0.0), width=width, height=height,
                          fx=60.0, fy=60.0)


def test_look_at_conventions() -> None:
    cam = table_camera()
    assert (cam.cx, cam.cy) == (31.5, 23.5)  # centre of a 64x48 image, pixel centres at integers
    uv, z = cam.project(np.array([[0.5, 0.1, 0.0]], dtype=np.float32))
    assert np.abs(uv[0] - [31.5, 23.5]).max() < 1e-4
    assert abs(z[0] - np.sqrt(0.5**2 + 0.6**2)) * MM < 1e-3
    # Base +z (up) appears towards the image top (smaller v); base -x towards the left.
    uv_up, _ = cam.project(np.array([[0.5, 0.1, 0.05], [0.45, 0.1, 0.0]], dtype=np.float32))
    assert uv_up[0, 1] < 23.5 - 1.0 and abs(uv_up[0, 0] - 31.5) < 1e-3
    assert uv_up[1, 0] < 31.5 - 1.0
    np.testing.assert_array_equal(cam.K(), [[60, 0, 31.5], [0, 60, 23.5], [0, 0, 1]])
    assert np.abs(cam.T_base_cam[:3, :3].T @ cam.T_base_cam[:3, :3] - np.eye(3)).max() < 1e-6
    with pytest.raises(InputError):
        Camera.look_at("bad", eye=(0, 0, 1), target=(0, 0, 0))  # looking along up


def test_project_unproject_round_trip() -> None:
    rng = np.random.default_rng(8)
    cam = Camera.look_at("side", eye=(1.0, 0.3, 0.5), target=(0.0, 0.0, 0.1))
    pixels = rng.uniform([0, 0], [639, 479], size=(500, 2)).astype(np.float32)
    z = rng.uniform(0.2, 2.5, size=500).astype(np.float32)
    points = cam.unproject(pixels, z)
    assert points.dtype == np.float32 and points.shape == (500, 3)
    uv, z_back = cam.project(points)
    assert np.abs(uv - pixels).max() < 1e-2  # pixels
    assert np.abs(z_back - z).max() * MM < 1e-1
    again = cam.unproject(uv, z_back)
    assert np.abs(again - points).max() < 1e-4  # metres
    behind = cam.T_base_cam[:3, 3] - 0.5 * cam.T_base_cam[:3, 2]
    uv_behind, z_behind = cam.project(behind[None])
    assert np.isnan(uv_behind).all() and z_behind[0] < 0


def test_depth_metres_validity() -> None:
    cam = Camera("d", 6, 1, 10.0, 10.0, 2.5, 0.0, np.eye(4, dtype=np.float32), depth_min=0.1, depth_max=3.0)
    mm = cam.depth_metres(np.array([[0, 50, 100, 1234, 3000, 3001]], dtype=np.uint16))
    assert mm.dtype == np.float32
    np.testing.assert_array_equal(np.isnan(mm), [[True, True, False, False, False, True]])
    assert np.abs(mm[0, 2:5] - [0.1, 1.234, 3.0]).max() < 1e-7
    metres = cam.depth_metres(np.array([[np.nan, np.inf, -1.0, 0.0, 1.5, 3.5]], dtype=np.float64))
    np.testing.assert_array_equal(np.isnan(metres), [[True, True, True, True, False, True]])
    assert metres[0, 4] == np.float32(1.5)
    with pytest.raises(InputError, match=r"expected \(1, 6\)"):
        cam.depth_metres(np.zeros((6, 1), dtype=np.uint16))
    with pytest.raises(InputError, match="dtype"):
        cam.depth_metres(np.zeros((1, 6), dtype=np.int32))


def test_camera_dict_round_trip_and_validation() -> None:
    cam = table_camera()
    data = json.loads(json.dumps(cam.to_dict()))
    back = Camera.from_dict(data)
    assert back.to_dict() == cam.to_dict()
    assert not back.T_base_cam.flags.writeable
    for field, value in [("fx", -1.0), ("width", 0), ("width", 1.5), ("depth_max", 0.05), ("name", "")]:
        with pytest.raises(FormatError, match=field):
            Camera.from_dict({**data, field: value})
    missing = dict(data)
    del missing["cy"]
    with pytest.raises(FormatError, match="'cy' is missing"):
        Camera.from_dict(missing)
    with pytest.raises(FormatError, match="T_base_cam"):
        Camera.from_dict({**data, "T_base_cam": np.diag([2.0, 1.0, 1.0, 1.0]).tolist()})
    with pytest.raises(FormatError, match="T_base_cam"):
        Camera.from_dict({**data, "T_base_cam": [[1, 0], [0, 1]]})
    with pytest.raises(FormatError, match="T_base_cam"):
        Camera.from_dict({**data, "T_base_cam": "identity"})


# --------------------------------------------------------------------------- lift


def render_table_depth(cam: Camera, table_z: float) -> np.ndarray:
    """(H, W) float64 metres: analytic depth of the plane z = table_z seen by ``cam``."""
    u, v = np.meshgrid(np.arange(cam.width), np.arange(cam.height))
    rays = np.stack([(u - cam.cx) / cam.fx, (v - cam.cy) / cam.fy, np.ones_like(u, dtype=np.float64)], axis=-1)
    rot = cam.T_base_cam[:3, :3].astype(np.float64)
    eye = cam.T_base_cam[:3, 3].astype(np.float64)
    dz = rays @ rot[2]  # base-frame z component of each ray (camera z = 1)
    with np.errstate(divide="ignore"):
        depth = (table_z - eye[2]) / dz
    depth[depth <= 0] = np.nan
    return depth


def test_lift_plane_lands_on_plane() -> None:
    cam = table_camera()
    depth = render_table_depth(cam, table_z=0.02)
    rgb = np.zeros((48, 64, 3), dtype=np.uint8)
    rgb[..., 0] = np.arange(64, dtype=np.uint8)[None]
    rgb[..., 1] = np.arange(48, dtype=np.uint8)[:, None]
    cloud = lift(rgb, depth, cam, camera_index=3)
    valid = np.isfinite(depth) & (depth >= 0.1) & (depth <= 3.0)
    assert len(cloud) == int(valid.sum()) > 2000
    assert np.abs(cloud.points[:, 2] - 0.02).max() * MM < 0.01
    assert cloud.features is None and cloud.camera_index.dtype == np.int16 and set(cloud.camera_index) == {3}
    np.testing.assert_array_equal(cloud.colors[:, 0], cloud.pixels[:, 0])
    np.testing.assert_array_equal(cloud.colors[:, 1], cloud.pixels[:, 1])
    uv, _ = cam.project(cloud.points)
    assert np.abs(uv - cloud.pixels).max() < 1e-2

    # uint16 millimetres: quantisation of ≤ 0.5 mm in depth keeps points within 0.5 mm of the plane.
    depth_mm = np.nan_to_num(np.round(depth * MM), nan=0.0).astype(np.uint16)
    cloud_mm = lift(rgb, depth_mm, cam)
    assert len(cloud_mm) == len(cloud)
    assert np.abs(cloud_mm.points[:, 2] - 0.02).max() * MM < 0.5


def test_lift_mask_and_workspace() -> None:
    cam = table_camera()
    depth = render_table_depth(cam, table_z=0.0).astype(np.float32)
    rgb = np.full((48, 64, 3), 7, dtype=np.uint8)
    mask = np.zeros((48, 64), dtype=bool)
    mask[10:20, 30:40] = True
    masked = lift(rgb, depth, cam, mask=mask)
    assert len(masked) == 100
    assert set(map(tuple, masked.pixels)) == {(u, v) for v in range(10, 20) for u in range(30, 40)}
    box = Box(np.array([0.4, -0.1, -0.01], dtype=np.float32), np.array([0.6, 0.1, 0.01], dtype=np.float32))
    inside = lift(rgb, depth, cam, workspace=box)
    everything = lift(rgb, depth, cam)
    assert 0 < len(inside) < len(everything)
    assert len(inside) == int(box.contains(everything.points).sum())
    assert box.contains(inside.points).all()
    with pytest.raises(InputError, match="mask"):
        lift(rgb, depth, cam, mask=mask.astype(np.uint8))
    with pytest.raises(InputError, match="rgb"):
        lift(rgb[:, :, :1], depth, cam)


# --------------------------------------------------------------------------- features


def ramp_map(h: int, w: int) -> np.ndarray:
    """(h, w, 2) float32: channel 0 = 2 x_f + 3 y_f + 1, channel 1 = -x_f (feature-cell coordinates)."""
    y, x = np.mgrid[0:h, 0:w].astype(np.float32)
    return np.stack([2 * x + 3 * y + 1, -x], axis=-1)


def test_sample_feature_map_is_bilinear() -> None:
    fmap = ramp_map(6, 8)  # covering a 64 x 48 image: stride 8
    rng = np.random.default_rng(9)
    pixels = np.concatenate([rng.integers(0, [64, 48], size=(300, 2)), [[0, 0], [63, 47], [3, 4], [4, 3]]])
    out = sample_feature_map(fmap, pixels, (64, 48))
    assert out.dtype == np.float32 and out.shape == (304, 2)
    xf = np.clip((pixels[:, 0] + 0.5) * 8 / 64 - 0.5, 0, 7)
    yf = np.clip((pixels[:, 1] + 0.5) * 6 / 48 - 0.5, 0, 5)
    assert np.abs(out[:, 0] - (2 * xf + 3 * yf + 1)).max() < 1e-5
    assert np.abs(out[:, 1] + xf).max() < 1e-5
    # Pixel (3, 4) sits between feature cells 0 and 1 in x: x_f = 3.5 / 8 - 0.5 = -0.0625 -> clamped 0.
    np.testing.assert_allclose(out[-2], [2 * 0 + 3 * 0.0625 + 1, 0.0], atol=1e-6)
    # float16 maps give float32 features of the same values.
    half = sample_feature_map(fmap.astype(np.float16), pixels, (64, 48))
    assert half.dtype == np.float32 and np.abs(half - out).max() < 0.02
    # Fewer samples than cells widens per corner instead of widening the map: same values.
    np.testing.assert_array_equal(sample_feature_map(fmap.astype(np.float16), pixels[:3], (64, 48)), half[:3])
    # Full resolution with integer pixels is an exact gather.
    full = rng.normal(size=(48, 64, 5)).astype(np.float32)
    np.testing.assert_array_equal(sample_feature_map(full, pixels, (64, 48)), full[pixels[:, 1], pixels[:, 0]])
    with pytest.raises(InputError, match="float32 or float16"):
        sample_feature_map(full.astype(np.float64), pixels, (64, 48))


def test_lift_samples_features_at_valid_pixels() -> None:
    cam = table_camera()
    depth = render_table_depth(cam, table_z=0.0)
    rgb = np.zeros((48, 64, 3), dtype=np.uint8)
    fmap = ramp_map(12, 16).astype(np.float16)  # stride 4
    cloud = lift(rgb, depth, cam, features=fmap)
    assert cloud.features is not None and cloud.features.dtype == np.float32
    assert cloud.features.shape == (len(cloud), 2)
    xf = np.clip((cloud.pixels[:, 0] + 0.5) / 4 - 0.5, 0, 15)
    yf = np.clip((cloud.pixels[:, 1] + 0.5) / 4 - 0.5, 0, 11)
    assert np.abs(cloud.features[:, 1] + xf).max() < 1e-2  # float16 storage of values up to 15
    assert np.abs(cloud.features[:, 0] - (2 * xf + 3 * yf + 1)).max() < 0.05


# --------------------------------------------------------------------------- fuse / crop / voxel


def make_cloud(points: list[list[float]], colors: list[list[int]], features: list[list[float]] | None,
               camera: int) -> SemanticCloud:
    n = len(points)
    return SemanticCloud(
        points=np.array(points, dtype=np.float32),
        colors=np.array(colors, dtype=np.uint8),
        features=None if features is None else np.array(features, dtype=np.float32),
        pixels=np.stack([np.arange(n), np.arange(n) + 100], axis=1).astype(np.int32),
        camera_index=np.full(n, camera, dtype=np.int16),
    )


def test_fuse_and_crop() -> None:
    a = make_cloud([[0, 0, 0], [1, 1, 1]], [[1, 2, 3], [4, 5, 6]], [[1, 0], [0, 1]], camera=0)
    b = make_cloud([[0.5, 0.5, 0.5]], [[7, 8, 9]], [[0.5, 0.5]], camera=1)
    fused = fuse([a, b])
    np.testing.assert_array_equal(fused.points, [[0, 0, 0], [1, 1, 1], [0.5, 0.5, 0.5]])
    np.testing.assert_array_equal(fused.camera_index, [0, 0, 1])
    np.testing.assert_array_equal(fused.features, [[1, 0], [0, 1], [0.5, 0.5]])
    np.testing.assert_array_equal(fused.pixels[:, 0], [0, 1, 0])
    geo = fuse([make_cloud([[0, 0, 0]], [[0, 0, 0]], None, 0), empty_cloud(None)])
    assert geo.features is None and len(geo) == 1
    with pytest.raises(InputError):
        fuse([a, make_cloud([[0, 0, 0]], [[0, 0, 0]], None, 1)])
    with pytest.raises(InputError):
        fuse([a, make_cloud([[0, 0, 0]], [[0, 0, 0]], [[1, 2, 3]], 1)])
    with pytest.raises(InputError):
        fuse([])
    box = Box(np.full(3, 0.25, dtype=np.float32), np.full(3, 1.0, dtype=np.float32))
    cropped = crop(fused, box)
    np.testing.assert_array_equal(cropped.points, [[1, 1, 1], [0.5, 0.5, 0.5]])
    np.testing.assert_array_equal(cropped.colors, [[4, 5, 6], [7, 8, 9]])
    assert len(crop(fused, Box(np.full(3, 5.0, dtype=np.float32), np.full(3, 6.0, dtype=np.float32)))) == 0


def test_voxel_downsample_averages() -> None:
    cloud = make_cloud(
        points=[[0.15, 0.01, 0.01], [0.01, 0.01, 0.01], [0.03, 0.05, 0.07], [-0.01, 0.02, 0.03], [0.17, 0.03, 0.05]],
        colors=[[10, 0, 255], [10, 20, 30], [11, 21, 30], [1, 2, 3], [11, 0, 254]],
        features=[[1, 0], [1, 0], [0, 1], [3, 3], [0, 1]],
        camera=0,
    )
    assert not cloud.unit_features
    cloud = SemanticCloud(cloud.points, cloud.colors, cloud.features, cloud.pixels,
                          np.array([5, 6, 7, 8, 9], dtype=np.int16))
    down = voxel_downsample(cloud, 0.1)
    # Voxels in lexicographic order: (-1,0,0) <- [3]; (0,0,0) <- [1, 2]; (1,0,0) <- [0, 4].
    assert len(down) == 3
    np.testing.assert_allclose(down.points, [[-0.01, 0.02, 0.03], [0.02, 0.03, 0.04], [0.16, 0.02, 0.03]], atol=1e-7)
    np.testing.assert_array_equal(down.colors, [[1, 2, 3], [11, 21, 30], [11, 0, 255]])  # 10.5 -> 11, 254.5 -> 255
    half = np.sqrt(0.5)  # the means (3, 3), (0.5, 0.5), (0.5, 0.5) in unit length
    np.testing.assert_allclose(down.features, [[half, half]] * 3, rtol=1e-6)
    assert down.unit_features and down.select(np.array([0, 2])).unit_features
    assert down.features.dtype == np.float32 and down.points.dtype == np.float32 and down.colors.dtype == np.uint8
    np.testing.assert_array_equal(down.pixels, [[3, 103], [1, 101], [0, 100]])  # first point of each voxel
    np.testing.assert_array_equal(down.camera_index, [8, 6, 5])
    assert len(voxel_downsample(empty_cloud(4), 0.1)) == 0
    with pytest.raises(InputError, match="voxel_size"):
        voxel_downsample(cloud, 0.0)


def test_voxel_downsample_is_deterministic_on_a_plane() -> None:
    cam = table_camera()
    cloud = lift(np.zeros((48, 64, 3), dtype=np.uint8), render_table_depth(cam, 0.0), cam)
    a, b = voxel_downsample(cloud, 0.02), voxel_downsample(cloud.select(np.arange(len(cloud))[::-1]), 0.02)
    assert 0 < len(a) < len(cloud)
    np.testing.assert_allclose(a.points, b.points, atol=1e-6)  # same voxels, same order, same means
    assert np.abs(a.points[:, 2]).max() * MM < 0.01
    keys = np.floor(a.points / 0.02).astype(np.int64)
    assert len(np.unique(keys, axis=0)) == len(a)


def test_lift_views_averages_every_pixels_features_per_voxel(monkeypatch):
    import kdil_studio.geometry.cloud as cloud_module
    from kdil_studio.geometry.cloud import View, lift_views

    cam = Camera("c", 32, 24, 100.0, 100.0, 15.5, 11.5, np.eye(4, dtype=np.float32))
    moved = np.eye(4, dtype=np.float32)
    moved[0, 3] = 0.05  # the second camera's points overlap the first's half way
    cam2 = Camera("c2", 32, 24, 100.0, 100.0, 15.5, 11.5, moved)
    rng = np.random.default_rng(3)
    rgb = rng.integers(0, 256, (24, 32, 3), dtype=np.uint8)
    depth = rng.integers(950, 1050, (24, 32)).astype(np.uint16)
    depth[:4] = 0  # invalid rows
    fmap = rng.normal(size=(6, 8, 5)).astype(np.float32)
    views = [View(rgb, depth, cam, 0, features=fmap), View(rgb, depth, cam2, 3, features=-fmap)]
    monkeypatch.setattr(cloud_module, "FEATURE_BLOCK", 37)  # many blocks per view
    cloud = lift_views(views, workspace=None, voxel_size=0.01)
    per_pixel = fuse([lift(v.rgb, v.depth, v.camera, features=v.features, camera_index=v.camera_index) for v in views])
    expected = voxel_downsample(per_pixel, 0.01)
    assert 0 < len(cloud) < len(per_pixel) and set(np.unique(cloud.camera_index)) == {0, 3}
    np.testing.assert_array_equal(cloud.points, expected.points)
    np.testing.assert_array_equal(cloud.pixels, expected.pixels)
    np.testing.assert_allclose(cloud.features, expected.features, atol=1e-6)
    assert cloud.unit_features and expected.unit_features
    np.testing.assert_allclose(np.linalg.norm(cloud.features, axis=1), 1.0, rtol=1e-6)
    unvoxelised = lift_views(views, None, None)
    np.testing.assert_array_equal(unvoxelised.features, per_pixel.features)
    assert not unvoxelised.unit_features  # bilinear samples of unit cells are shorter
    geometry = lift_views([View(rgb, depth, cam, 0), View(rgb, depth, cam2, 3)], workspace=None, voxel_size=0.01)
    assert geometry.features is None and np.array_equal(geometry.points, cloud.points) and not geometry.unit_features
    with pytest.raises(InputError, match="every view"):
        lift_views([View(rgb, depth, cam, 0, features=fmap), View(rgb, depth, cam, 1)], None, None)
    with pytest.raises(InputError, match="own camera_index"):
        lift_views([View(rgb, depth, cam, 0), View(rgb, depth, cam2, 0)], None, None)


def test_voxel_groups_and_distinct_columns_equal_their_definitions():
    """The packed-key voxel sort and the O(N) column ranks give what lexsort and np.unique give."""
    from kdil_studio.geometry.cloud import _distinct, _voxel_groups

    rng = np.random.default_rng(0)
    points = rng.uniform(-0.4, 0.9, (20000, 3)).astype(np.float32)
    points[5000:6000] = points[:1000]  # ties: the earliest point is the voxel's first
    first, inverse, counts = _voxel_groups(points, 0.01)
    keys = np.floor(points / np.float32(0.01)).astype(np.int64)
    order = np.lexsort((keys[:, 2], keys[:, 1], keys[:, 0]))
    start = np.r_[True, np.any(np.diff(keys[order], axis=0) != 0, axis=1)]
    want = np.empty(len(points), np.int64)
    want[order] = np.cumsum(start) - 1
    np.testing.assert_array_equal(inverse, want)
    np.testing.assert_array_equal(first, order[start])
    np.testing.assert_array_equal(counts, np.bincount(want))
    for values, size in ((rng.integers(0, 640, 5000).astype(np.int32), 640), (np.array([3, 3, -1]), 10),
                         (np.array([0.5, 2.0, 0.5]), 4)):
        got, want_values = _distinct(values, size), np.unique(values, return_inverse=True)
        for a, b in zip(got, want_values):
            np.testing.assert_array_equal(a, b)
            assert a.dtype == b.dtype


@pytest.mark.parametrize("labels", ["segmentation", "plane"])
def test_object_features_give_the_same_match_cloud(labels):
    """Features sampled only on object points (what matching reads) leave the match cloud bit for
    bit as it is with every feature, on a rendered frame, with segmentation and plane labels."""
    from kdil_studio.features.registry import get_extractor
    from kdil_studio.geometry.scene import frame_cloud
    from kdil_studio.sim.presets import CLOUD
    from kdil_studio.sim.rollouts import env_frame
    from kdil_studio.sim.world import SimEnv

    env = SimEnv("mug", seed=0, render=True)
    try:
        frame, cameras, roles = env_frame(env), env.cameras, env.roles
    finally:
        env.close()
    if labels == "plane":
        frame = {k: v for k, v in frame.items() if not k.endswith("/segmentation")}
    extractor = get_extractor()
    every = frame_cloud(frame, cameras, CLOUD, extractor=extractor, roles=roles)
    objects = frame_cloud(frame, cameras, CLOUD, extractor=extractor, roles=roles, object_features=True)
    assert every.from_segmentation == objects.from_segmentation == (labels == "segmentation")
    np.testing.assert_array_equal(every.labels, objects.labels)
    a, b = every.match_cloud(), objects.match_cloud()
    assert len(a) > 1000
    for name in ("points", "colors", "features", "pixels", "camera_index"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name))
    table = objects.labels < 0
    assert not objects.cloud.features[table].any() and every.cloud.features[table].any()


def test_a_pixel_stride_lifts_exactly_the_pixels_of_its_grid():
    """``stride`` 2 gives the cloud a mask of the even rows and columns gives, point for point."""
    rng = np.random.default_rng(3)
    cam = Camera(name="c", width=64, height=48, fx=60.0, fy=60.0, cx=31.5, cy=23.5,
                 T_base_cam=np.eye(4, dtype=np.float32))
    depth = rng.integers(400, 900, (48, 64)).astype(np.uint16)
    depth[rng.random((48, 64)) < 0.2] = 0
    rgb = rng.integers(0, 256, (48, 64, 3), dtype=np.uint8)
    grid = np.zeros((48, 64), bool)
    grid[::2, ::2] = True
    strided, masked = lift(rgb, depth, cam, stride=2), lift(rgb, depth, cam, mask=grid)
    assert 0 < len(strided) < 48 * 64 / 4
    for name in ("points", "colors", "pixels", "camera_index"):
        np.testing.assert_array_equal(getattr(strided, name), getattr(masked, name))
    assert np.all(strided.pixels % 2 == 0)
    for bad in (0, 1.5, True):
        with pytest.raises(InputError, match="stride"):
            lift(rgb, depth, cam, stride=bad)


def test_a_cloud_config_without_stride_or_crop_keeps_its_old_form_and_key():
    """The two fields appear in ``to_dict`` only when set, so sessions, runs and match caches made
    before them keep their keys; set, they round-trip; bad values are refused naming the field."""
    import hashlib

    from kdil_studio.geometry.scene import CloudConfig
    from kdil_studio.sim.presets import CLOUD

    old = {"workspace": {"lower": [0.25, -0.36, -0.01], "upper": [0.95, 0.36, 0.28]}, "voxel": 0.004,
           "cameras": [], "table": "auto"}
    assert CLOUD.to_dict() == old
    assert CLOUD.key() == "cloud:" + hashlib.sha256(json.dumps(old, sort_keys=True).encode()).hexdigest()[:12]
    fast = CloudConfig.from_dict({**old, "pixel_stride": 2, "feature_crop": 32})
    assert (fast.pixel_stride, fast.feature_crop) == (2, 32)
    assert CloudConfig.from_dict(fast.to_dict()).to_dict() == fast.to_dict() and fast.key() != CLOUD.key()
    for field, value in (("pixel_stride", 0), ("pixel_stride", 9), ("pixel_stride", 2.0), ("pixel_stride", True),
                         ("feature_crop", -1), ("feature_crop", 2000), ("feature_crop", "32")):
        with pytest.raises(FormatError, match=field):
            CloudConfig.from_dict({**old, field: value})


class _BlockExtractor:
    """Features of every 4 x 4 pixel block from its own colours (no context at all), so a window's
    map is the whole image's map inside it; records the image sizes it is given."""

    uses_normals = False

    def __init__(self) -> None:
        self.sizes: list[tuple[int, int]] = []

    def extract(self, rgb: np.ndarray):
        from types import SimpleNamespace

        h, w = rgb.shape[0] // 4, rgb.shape[1] // 4
        self.sizes.append((rgb.shape[1], rgb.shape[0]))
        block = rgb[: 4 * h, : 4 * w].reshape(h, 4, w, 4, 3).astype(np.float32).mean(axis=(1, 3))
        fmap = np.concatenate([block, 255.0 - block, np.full((h, w, 2), 40.0, np.float32)], axis=2)
        return SimpleNamespace(features=(fmap / np.linalg.norm(fmap, axis=2, keepdims=True)).astype(np.float32))


def test_feature_windows_give_the_match_cloud_of_whole_images_to_a_context_free_extractor():
    """With ``feature_crop`` the features are extracted only on aligned windows around each
    camera's object pixels (a fraction of the image); sampled there they land on the same
    feature grid, so a backend without context gives the match cloud bit for bit; each window
    holds its camera's object pixels with the margin to spare, inside the image."""
    import dataclasses

    from kdil_studio.geometry.cloud import View, lift_geometry
    from kdil_studio.geometry.scene import CROP_ALIGN, feature_windows, frame_cloud
    from kdil_studio.sim.presets import CLOUD
    from kdil_studio.sim.rollouts import env_frame
    from kdil_studio.sim.world import SimEnv

    env = SimEnv("mug", seed=0, render=True)
    try:
        frame, cameras, roles = env_frame(env), env.cameras, env.roles
    finally:
        env.close()
    whole, cropped = _BlockExtractor(), _BlockExtractor()
    config = dataclasses.replace(CLOUD, feature_crop=8)
    a = frame_cloud(frame, cameras, CLOUD, extractor=whole, roles=roles, object_features=True)
    b = frame_cloud(frame, cameras, config, extractor=cropped, roles=roles, object_features=True)
    assert whole.sizes == [(640, 480)] * 2
    assert len(cropped.sizes) == 2 and all(w * h < 640 * 480 / 4 for w, h in cropped.sizes)
    np.testing.assert_array_equal(a.labels, b.labels)
    ma, mb = a.match_cloud(), b.match_cloud()
    assert len(ma) > 1000
    for name in ("points", "colors", "features", "pixels", "camera_index"):
        np.testing.assert_array_equal(getattr(ma, name), getattr(mb, name))

    views = [View(frame[f"{c.name}/rgb"], frame[f"{c.name}/depth"], c, i) for i, c in enumerate(cameras)]
    geometry = lift_geometry(views, CLOUD.workspace, CLOUD.voxel)
    wanted = b.labels >= 0
    for i, (u0, v0, u1, v1) in enumerate(feature_windows(geometry, wanted, views, 8)):
        px = geometry.pixels.pixels[wanted[geometry.groups[1]] & (geometry.pixels.camera_index == i)]
        assert u0 % CROP_ALIGN == 0 and v0 % CROP_ALIGN == 0 and u1 % CROP_ALIGN == 0 and v1 % CROP_ALIGN == 0
        assert 0 <= u0 <= px[:, 0].min() - 8 and px[:, 0].max() + 8 < u1 <= 640
        assert 0 <= v0 <= px[:, 1].min() - 8 and px[:, 1].max() + 8 < v1 <= 480
    nothing = np.zeros_like(wanted)
    assert feature_windows(geometry, nothing, views, 8) == [(0, 0, CROP_ALIGN, CROP_ALIGN)] * 2


def test_the_table_plane_is_the_same_every_time_and_only_the_table():
    """The seeded RANSAC plane: the same inliers on every call (open3d's parallel RANSAC gave one
    of two planes under load), exactly the table's points, not the box standing on it."""
    from kdil_studio.geometry.scene import table_plane

    rng = np.random.default_rng(1)
    table = np.c_[rng.uniform(0.2, 0.9, (20000, 2)), rng.normal(0.0, 0.001, 20000)]
    box = np.c_[rng.uniform(0.4, 0.5, (3000, 2)), rng.uniform(0.02, 0.1, 3000)]
    points = np.concatenate([table, box]).astype(np.float32)
    first = table_plane(points, 0.006)
    assert all(np.array_equal(first, table_plane(points, 0.006)) for _ in range(5))
    assert first[:20000].all() and not first[20000:].any()
    assert not np.array_equal(first, table_plane(points, 0.0005, seed=1))  # the threshold is used


class _NormalsRecorder(_BlockExtractor):
    """A :class:`_BlockExtractor` that takes normals and records them."""

    uses_normals = True

    def __init__(self) -> None:
        super().__init__()
        self.normals: list[np.ndarray] = []

    def extract(self, rgb: np.ndarray, normals: np.ndarray | None = None):
        self.normals.append(normals)
        return super().extract(rgb)


def test_an_extractor_that_takes_normals_gets_its_window_s_normals_from_the_depth():
    """Scene clouds give a normals-taking backend each view's normals from its depth
    (:func:`depth_normals`); a feature window's normals, computed on the window with the
    principal point moved, are the whole image's inside it, away from the window's border;
    the feature cache passes them too."""
    import dataclasses

    from kdil_studio.geometry.cloud import View, lift_geometry
    from kdil_studio.geometry.normals import RADIUS, STEP, depth_normals
    from kdil_studio.geometry.scene import FeatureCache, feature_windows, frame_cloud
    from kdil_studio.sim.presets import CLOUD
    from kdil_studio.sim.rollouts import env_frame
    from kdil_studio.sim.world import SimEnv

    env = SimEnv("mug", seed=0, render=True)
    try:
        frame, cameras, roles = env_frame(env), env.cameras, env.roles
    finally:
        env.close()
    cropped = _NormalsRecorder()
    result = frame_cloud(frame, cameras, dataclasses.replace(CLOUD, feature_crop=8), extractor=cropped, roles=roles,
                         object_features=True)
    for (w, h), normals, cam in zip(cropped.sizes, cropped.normals, cameras):
        assert normals.shape == (h // STEP, w // STEP, 3)
        assert (np.linalg.norm(normals, axis=-1) > 0.99).mean() > 0.5  # the object and the table
    whole = [depth_normals(np.nan_to_num(c.depth_metres(frame[f"{c.name}/depth"])), (c.fx, c.fy, c.cx, c.cy))
             for c in cameras]
    cached = _NormalsRecorder()
    frame_cloud(frame, cameras, CLOUD, roles=roles, features=FeatureCache(cached), key=("f",))
    for got, expected in zip(cached.normals, whole):
        np.testing.assert_allclose(got, expected, atol=1e-6)
    # a window's interior (two differences in from its border) has the whole image's normals there
    views = [View(frame[f"{c.name}/rgb"], frame[f"{c.name}/depth"], c, i) for i, c in enumerate(cameras)]
    windows = feature_windows(lift_geometry(views, CLOUD.workspace, CLOUD.voxel), result.labels >= 0, views, 8)
    inner = slice(2 * RADIUS, -2 * RADIUS)
    for (u0, v0, u1, v1), got, expected in zip(windows, cropped.normals, whole):
        region = expected[v0 // STEP:v1 // STEP, u0 // STEP:u1 // STEP]
        np.testing.assert_allclose(got[inner, inner], region[inner, inner], atol=1e-4)
