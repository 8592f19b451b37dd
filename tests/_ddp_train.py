"""Trains a tiny policy on made-up demonstrations into ``argv[1]`` (a run folder) for ``argv[2]``
steps; run alone or under ``torchrun --nproc_per_node N`` by tests/test_scale.py."""

from __future__ import annotations

import sys

import numpy as np
import torch

from kdil_studio.policy.config import tiny_config
from kdil_studio.policy.dataset import from_arrays
from kdil_studio.policy.train import train


def demos(n: int = 3, length: int = 40, k: int = 4) -> list:
    """``n`` smooth made-up demonstrations (seeded): keypoints (k, 3), states and actions (length, 10)."""
    rng = np.random.default_rng(0)
    out = []
    for _ in range(n):
        t = np.linspace(0, 1, length, dtype=np.float32)[:, None]
        start, end = rng.normal(size=(2, 10)).astype(np.float32)
        states = start + t * (end - start)
        out.append(from_arrays(rng.normal(size=(k, 3)), states, np.roll(states, -1, axis=0)))
    return out


if __name__ == "__main__":
    torch.set_num_threads(1)
    cfg = tiny_config(log_every=1, checkpoint_every=1000, batch_size=8)
    train(demos(), cfg, steps=int(sys.argv[2]), seed=3, run_dir=sys.argv[1])
