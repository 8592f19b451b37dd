"""Dense hypothesis verification: a mug spun about its axis loses to the right pose.

The synthetic mug: a cylinder wall (r 4 cm, 9 cm tall) whose points all carry one
feature (a symmetric look-alike: any spin about the axis fits the wall) and a handle
arc at +x with its own feature. Template: 9 wall and 3 handle keypoints.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from kdil_studio.geometry.cloud import SemanticCloud
from kdil_studio.geometry.transforms import rotation_about_z
from kdil_studio.matching.coarse import verify
from kdil_studio.matching.params import MatchParams
from kdil_studio.matching.pipeline import match
from kdil_studio.template.model import FeatureBackend, Keypoint, KnowledgeTemplate, Provenance

DIM = 16


def _mug(rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(N, 3) points (metres), (N, D) unit features and (N,) bool handle mask of the mug at the origin."""
    a, z = rng.uniform(0, 2 * np.pi, 12000), rng.uniform(0, 0.09, 12000)
    wall = np.c_[0.04 * np.cos(a), 0.04 * np.sin(a), z]
    t = rng.uniform(-np.pi / 2, np.pi / 2, 1500)
    handle = np.c_[0.04 + 0.025 * np.cos(t), rng.normal(0, 0.002, t.size), 0.045 + 0.03 * np.sin(t)]
    points = np.concatenate([wall, handle]).astype(np.float32)
    is_handle = np.r_[np.zeros(len(wall), bool), np.ones(len(handle), bool)]
    basis = np.eye(DIM, dtype=np.float32)
    features = np.where(is_handle[:, None], basis[1], basis[0]) + rng.normal(0, 0.05, (len(points), DIM))
    features /= np.linalg.norm(features, axis=1, keepdims=True)
    return points, features.astype(np.float32), is_handle


def _template(points: np.ndarray, features: np.ndarray, is_handle: np.ndarray, rng) -> KnowledgeTemplate:
    idx = np.r_[rng.choice(np.flatnonzero(~is_handle), 9, replace=False), rng.choice(np.flatnonzero(is_handle), 3, replace=False)]
    kps = tuple(Keypoint(f"k{i}", points[j], features[j]) for i, j in enumerate(idx))
    return KnowledgeTemplate(name="mug", category="mug", backend=FeatureBackend("synthetic", DIM, ""), keypoints=kps,
                             provenance=Provenance.now())


def _cloud(points: np.ndarray, features: np.ndarray) -> SemanticCloud:
    n = len(points)
    return SemanticCloud(points=points, colors=np.zeros((n, 3), np.uint8), features=features,
                         pixels=np.full((n, 2), -1, np.int32), camera_index=np.full(n, -1, np.int16))


def test_verify_scores_the_true_pose_above_a_spun_one():
    rng = np.random.default_rng(0)
    points, features, is_handle = _mug(rng)
    template = _template(points, features, is_handle, rng)
    sim = torch.from_numpy(template.features @ features.T)
    true = template.positions
    spun = true @ rotation_about_z(np.pi / 2).T.astype(np.float32)  # the wall keypoints stay on the wall
    score = verify(torch.from_numpy(np.stack([true, spun])), torch.from_numpy(points), sim, MatchParams())
    assert score[0] > 11.0  # every keypoint on a surface of its own feature
    assert score[1] < 9.6 and score[0] - score[1] > 2.0  # the spun handle keypoints find air or wall


@pytest.mark.parametrize("seed", range(6))
def test_verified_coarse_fit_keeps_the_handle_where_it_is(seed):
    """The scene: the mug yawed and moved, 30 % of the wall's far side dropped (one camera).
    With verification every handle keypoint lands within 1 cm."""
    rng = np.random.default_rng(100 + seed)
    points, features, is_handle = _mug(rng)
    template = _template(points, features, is_handle, rng)
    yaw, shift = rng.uniform(-np.pi, np.pi), np.array([0.5, 0.1, 0.0], np.float32)
    R = rotation_about_z(yaw).astype(np.float32)
    scene_points = points @ R.T + shift
    keep = ~((points[:, 0] < -0.01) & (rng.random(len(points)) < 0.3))
    cloud = _cloud(scene_points[keep], features[keep])
    truth = template.positions @ R.T + shift
    result = match(template, cloud, method="coarse", params=MatchParams(), seed=seed)
    err = np.linalg.norm(result.positions - truth, axis=1)
    assert err[9:].max() < 0.01, err
