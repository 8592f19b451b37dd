"""Keypoints of yaw-symmetric objects reach the policy in a canonical yaw."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from kdil_studio.errors import InputError
from kdil_studio.geometry.transforms import rotation_about_z
from kdil_studio.policy.config import tiny_config
from kdil_studio.policy.diffusion import KeypointDiffusionPolicy
from kdil_studio.policy.symmetry import canonical_yaw, symmetric_groups

ROLES = ["coaster"] * 5 + ["mug"] * 2


def _scene(yaw: float, centre=(0.5, 0.1, 0.006), radius: float = 0.062) -> np.ndarray:
    """(7, 3): a coaster (centre + 4 edges, rotated by ``yaw``) and two mug keypoints."""
    angles = yaw + np.arange(4) * np.pi / 2
    edges = np.stack([radius * np.cos(angles), radius * np.sin(angles), np.zeros(4)], axis=1) + centre
    mug = np.array([[0.40, -0.10, 0.10], [0.43, -0.12, 0.06]])
    return np.concatenate([np.asarray(centre)[None], edges, mug]).astype(np.float32)


def _yaw_about(points: np.ndarray, angle: float, pivot: np.ndarray) -> np.ndarray:
    return (points - pivot) @ rotation_about_z(angle).T + pivot


def test_groups_take_an_edge_as_reference_not_the_centre():
    groups = symmetric_groups(ROLES, ["coaster"], _scene(0.3))
    assert groups == ((1, 0, 2, 3, 4),)
    assert symmetric_groups(ROLES, [], _scene(0.3)) == ()
    with pytest.raises(InputError, match="needs >= 2 keypoints"):
        symmetric_groups(ROLES, ["holder"], _scene(0.3))
    with pytest.raises(InputError, match="must be"):
        symmetric_groups(ROLES, ["coaster"], _scene(0.3)[:5])


def test_canonical_yaw_removes_the_rotation_about_the_object_axis_only():
    rng = np.random.default_rng(0)
    groups = symmetric_groups(ROLES, ["coaster"], _scene(0.0))
    scenes = np.stack([_scene(float(y)) for y in rng.uniform(-np.pi, np.pi, 8)])
    out = canonical_yaw(torch.from_numpy(scenes), groups).numpy()
    # every yaw of the coaster gives one canonical coaster; the mug is untouched
    assert np.allclose(out[:, :5], out[:1, :5], atol=1e-6)
    assert np.array_equal(out[:, 5:], scenes[:, 5:])
    # the reference edge lies along +x from the centroid, the cyclic order is kept
    d = out[0, :5] - out[0, :5].mean(axis=0)
    assert d[1, 0] > 0.06 and abs(d[1, 1]) < 1e-6 and d[2, 1] > 0.06
    # rigid and centroid-preserving, also for a noisy match and a turn about another axis
    noisy = _scene(0.7) + rng.normal(0, 0.01, (7, 3)).astype(np.float32)
    moved = noisy.copy()
    moved[:5] = _yaw_about(noisy[:5], 1.9, np.array([0.2, -0.3, 0.0]))
    a, b = canonical_yaw(torch.from_numpy(np.stack([noisy, moved])), groups).numpy()
    assert np.allclose(a[:5].mean(0), noisy[:5].mean(0), atol=1e-6)
    assert np.allclose(b[:5] - b[:5].mean(0), a[:5] - a[:5].mean(0), atol=1e-5)
    dist = lambda p: np.linalg.norm(p[:, None] - p[None], axis=-1)  # noqa: E731
    assert np.allclose(dist(a[:5]), dist(noisy[:5]), atol=1e-5)
    # a real scene change (the coaster moved) still reaches the policy
    shifted = canonical_yaw(torch.from_numpy(_scene(0.0, centre=(0.55, 0.1, 0.006))[None]), groups).numpy()
    assert np.allclose(shifted[0, :5] - out[0, :5], [0.05, 0, 0], atol=1e-6)


def test_the_policy_acts_the_same_for_any_yaw_of_a_symmetric_object():
    torch.manual_seed(0)
    groups = symmetric_groups(ROLES, ["coaster"], _scene(0.0))
    state = np.zeros(10, np.float32)
    state[3:9] = [1, 0, 0, 0, 1, 0]
    plain = KeypointDiffusionPolicy(tiny_config(n_keypoints=7))
    aware = KeypointDiffusionPolicy(tiny_config(n_keypoints=7, yaw_symmetric=groups))
    aware.load_state_dict(plain.state_dict())
    for p in (plain, aware):
        p.eval()
    a0, a1 = (aware.predict_action(_scene(y), state, 0.3, seed=1) for y in (0.2, 2.0))
    p0, p1 = (plain.predict_action(_scene(y), state, 0.3, seed=1) for y in (0.2, 2.0))
    assert np.allclose(a0, a1, atol=1e-5)
    assert not np.allclose(p0, p1, atol=1e-3)  # without the groups the yaw does reach the network
