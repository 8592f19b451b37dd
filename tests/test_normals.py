"""Surface normals from depth (kdil_studio.geometry.normals): the geometry input of kdil-dense."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from kdil_studio.errors import InputError
from kdil_studio.geometry.normals import RADIUS, STEP, depth_normals, normals_from_depth
from kdil_studio.sim.cameras import add_depth_noise

H, W = 240, 320
INTRINSICS = (300.0, 300.0, 159.5, 119.5)


def plane_depth(normal: np.ndarray, offset: float) -> np.ndarray:
    """(H, W) depth of the plane {p : normal . p = offset} seen by the camera of INTRINSICS."""
    fx, fy, cx, cy = INTRINSICS
    u, v = np.meshgrid(np.arange(W), np.arange(H))
    rays = np.stack([(u - cx) / fx, (v - cy) / fy, np.ones((H, W))], -1)
    return (offset / (rays @ normal)).astype(np.float32)


def test_a_tilted_plane_gets_its_normal_facing_the_camera() -> None:
    normal = np.array([0.3, 0.2, -1.0]) / np.linalg.norm([0.3, 0.2, -1.0])  # faces the camera (z < 0)
    out = depth_normals(plane_depth(normal, -0.6), INTRINSICS)
    assert out.shape == (H // STEP, W // STEP, 3) and out.dtype == np.float32
    inside = np.linalg.norm(out, axis=-1) > 0
    assert inside[RADIUS:-RADIUS, RADIUS:-RADIUS].all() and not inside[:RADIUS].any()  # no difference reaches out
    assert (out[inside] @ normal).min() > 0.995
    # the same plane given with its normal turned away gives the same (camera-facing) normals
    flipped = depth_normals(plane_depth(-normal, 0.6), INTRINSICS)
    assert np.abs(flipped - out).max() < 1e-4


def test_sensor_noise_is_smoothed_out_and_edges_and_holes_are_zero() -> None:
    normal = np.array([0.0, -0.5, -1.0]) / np.linalg.norm([0.0, -0.5, -1.0])
    exact = plane_depth(normal, -0.6)
    exact[100:160, 120:200] -= 0.10  # a box 10 cm in front: occluding edges
    exact[20:40, 20:40] = 0.0  # a hole (no depth)
    noisy = add_depth_noise(exact, np.random.default_rng(0)).astype(np.float32) / 1000.0  # millimetres -> metres
    out = depth_normals(noisy, INTRINSICS)
    defined = np.linalg.norm(out, axis=-1) > 0
    assert not defined[10:20, 10:20].any()  # the hole (sub-sampled rows and columns 20..40)
    assert not defined[55, 57:63].any()  # the box's left edge, u = 120 at sub-sampled column 60
    angle = np.degrees(np.arccos(np.clip(out[defined] @ normal, -1, 1)))
    assert np.median(angle) < 6 and np.percentile(angle, 90) < 12  # 2 mm noise at 0.6 m


def test_batched_normals_take_per_view_intrinsics_and_reject_bad_shapes() -> None:
    normal = np.array([0.0, 0.0, -1.0])
    depth = torch.from_numpy(np.stack([plane_depth(normal, -0.5)] * 2))
    shifted = torch.tensor([INTRINSICS, (300.0, 300.0, 100.0, 80.0)])
    out = normals_from_depth(depth, shifted)
    assert out.shape == (2, 3, H // STEP, W // STEP)
    # a fronto-parallel plane at 0.5 m: its normal is -z whatever the principal point
    assert torch.allclose(out[:, :, 10:-10, 10:-10], torch.tensor([0.0, 0.0, -1.0]).view(1, 3, 1, 1), atol=1e-3)
    with pytest.raises(InputError, match="intrinsics"):
        normals_from_depth(depth, shifted[:1])
    with pytest.raises(InputError, match=r"\(B, H, W\)"):
        normals_from_depth(depth[0], shifted[:1])
