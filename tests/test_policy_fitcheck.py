"""First-chunk error on the demonstrations: the computation, and its place in the training log."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from kdil_studio.geometry.transforms import random_rotation, rotation_to_6d
from kdil_studio.policy.config import tiny_config
from kdil_studio.policy.dataset import WindowSampler, from_arrays
from kdil_studio.policy.fitcheck import FIT_KEYS, first_chunk_error, latest_fit, rotation_angle_deg
from kdil_studio.policy.train import train

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def _episode(rng: np.random.Generator, T: int = 25) -> object:
    poses = np.zeros((T, 10), np.float32)
    poses[:, :3] = rng.uniform(-0.3, 0.3, size=3) + np.linspace(0, 0.1, T)[:, None]
    poses[:, 3:9] = rotation_to_6d(random_rotation(rng))
    poses[:, 9] = 0.04
    return from_arrays(rng.uniform(-0.3, 0.3, size=(3, 3)), poses, np.concatenate([poses[1:], poses[-1:]]))


class _OffsetPolicy(torch.nn.Module):
    """Predicts each demonstration's own first chunk, moved by ``offset`` (m) and turned by
    ``yaw_deg`` about the base z axis; the stand-in for a policy with a known error."""

    def __init__(self, episodes, horizon: int, offset: np.ndarray, yaw_deg: float) -> None:
        super().__init__()
        self.anchor = torch.nn.Parameter(torch.zeros(1))
        self.config = tiny_config(horizon=horizon)
        R = Rotation.from_euler("z", yaw_deg, degrees=True).as_matrix()
        chunks = []
        for e in episodes:
            a = e.actions[np.minimum(np.arange(horizon), e.length - 1)].astype(np.float64)
            a[:, :3] += offset
            a[:, 3:6], a[:, 6:9] = a[:, 3:6] @ R.T, a[:, 6:9] @ R.T
            chunks.append(a)
        self.chunks = torch.tensor(np.stack(chunks), dtype=torch.float32)

    def predict_action_batch(self, keypoints, state, progress, generator=None):
        assert torch.all(progress == 0)
        return self.chunks[: keypoints.shape[0]]


def test_rotation_angle_matches_scipy():
    rng = np.random.default_rng(3)
    a = np.stack([random_rotation(rng) for _ in range(50)])
    b = np.stack([random_rotation(rng) for _ in range(50)])
    want = (Rotation.from_matrix(a).inv() * Rotation.from_matrix(b)).magnitude() * 180 / np.pi
    np.testing.assert_allclose(rotation_angle_deg(rotation_to_6d(a), rotation_to_6d(b)), want, atol=1e-6)


def test_first_chunk_error_measures_a_known_offset_and_turn():
    rng = np.random.default_rng(0)
    episodes = [_episode(rng, T=t) for t in (25, 12, 30)]  # one shorter than the horizon (padded)
    fake = _OffsetPolicy(episodes, horizon=16, offset=np.array([0.003, -0.004, 0.0]), yaw_deg=30.0)
    windows = WindowSampler(episodes, horizon=16)
    fit = first_chunk_error(fake, windows)
    assert set(fit) == set(FIT_KEYS)
    assert fit["t0_pos_mm"] == pytest.approx(5.0, abs=1e-3)
    assert fit["t0_rot_deg"] == pytest.approx(30.0, abs=1e-3)
    assert fit["t0_rot_deg_max"] == pytest.approx(30.0, abs=1e-3)
    exact = first_chunk_error(_OffsetPolicy(episodes, 16, np.zeros(3), 0.0), windows)
    assert exact["t0_pos_mm"] < 1e-3 and exact["t0_rot_deg"] < 0.05
    assert first_chunk_error(fake, windows, max_episodes=1)["t0_rot_deg"] == pytest.approx(30.0, abs=1e-3)


def test_training_logs_the_first_chunk_error_at_checkpoints(tmp_path):
    rng = np.random.default_rng(1)
    episodes = [_episode(rng) for _ in range(2)]
    train(episodes, tiny_config(augment=False, log_every=10, checkpoint_every=20), steps=40, seed=0, run_dir=tmp_path)
    rows = [json.loads(line) for line in (tmp_path / "metrics.jsonl").read_text().splitlines()]
    assert [r["step"] for r in rows] == [10, 20, 30, 40]
    with_fit = [r["step"] for r in rows if all(k in r for k in FIT_KEYS)]
    assert with_fit == [20, 40]  # the checkpoint steps only
    assert latest_fit(rows) == {k: rows[-1][k] for k in FIT_KEYS}
    assert rows[-1]["t0_pos_mm"] > 0 and 0 <= rows[-1]["t0_rot_deg"] <= rows[-1]["t0_rot_deg_max"] <= 180
    assert latest_fit(rows[:1]) is None
