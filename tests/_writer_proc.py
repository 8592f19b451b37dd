"""Synthetic episodes for the dataset tests, and a writer process for the kill test.

Run as ``python _writer_proc.py <path> <ready-file> <how>``: creates a dataset at
<path>, commits episodes 0 and 1 (seeds 0, 1; 5 and 7 frames), writes <ready-file>, then
appends a big episode 2 (seed 2, ``BIG_LENGTH`` frames) and is killed during it:

- ``slow``: every store write sleeps ``SLOW_WRITE_S``; the parent SIGKILLs it.
- ``before-commit``: SIGKILLs itself just before writing the commit record (meta/zarr.json).
- ``after-commit``: SIGKILLs itself just after writing the commit record.
"""

from __future__ import annotations

import os
import signal
import sys
import time

import numpy as np

from kdil_studio.data.dataset import EpisodeDataset
from kdil_studio.data.episode import Episode
from kdil_studio.geometry.camera import Camera

BIG_LENGTH = 200
"""Frames of the episode the writer is killed in."""
SLOW_WRITE_S = 0.002
"""Sleep per store write in ``slow`` mode, seconds (≥ 1200 writes → ≥ 2.4 s)."""


def make_cameras() -> list[Camera]:
    """Two tiny 40×32 cameras looking at the workspace."""
    return [
        Camera.look_at("front", eye=(1.4, 0.0, 0.6), target=(0.52, 0.0, 0.02), width=40, height=32, fx=40.0, fy=40.0),
        Camera.look_at("side", eye=(0.55, -0.85, 0.55), target=(0.52, 0.0, 0.02), width=40, height=32, fx=40.0, fy=40.0),
    ]


def make_episode(cameras: list[Camera], seed: int, length: int) -> Episode:
    """A random but seed-reproducible episode of ``length`` frames (2 objects, 3 keypoints)."""
    rng = np.random.default_rng(seed)
    frames: dict[str, np.ndarray] = {
        "state": rng.standard_normal((length, 10), dtype=np.float32),
        "action": rng.standard_normal((length, 10), dtype=np.float32),
        "object_pose": np.tile(np.eye(4, dtype=np.float32), (length, 2, 1, 1)) + rng.random((length, 2, 4, 4), dtype=np.float32),
        "keypoints_gt": rng.random((length, 3, 3), dtype=np.float32),
    }
    for cam in cameras:
        shape = (length, cam.height, cam.width)
        frames[f"{cam.name}/rgb"] = rng.integers(0, 256, (*shape, 3), dtype=np.uint8)
        frames[f"{cam.name}/depth"] = rng.integers(0, 3000, shape, dtype=np.uint16)
        frames[f"{cam.name}/segmentation"] = rng.integers(-1, 2, shape, dtype=np.int16)
    return Episode(
        task="mug",
        instance=f"mug_{seed:03d}",
        seed=seed,
        cameras=cameras,
        objects=["coaster", "mug"],
        keypoint_names=["rim", "handle", "base"],
        frames=frames,
        success=seed % 2 == 0,
        params={"radius": 0.04 + 0.001 * seed, "seed_list": [seed, seed + 1]},
    )


def _hook_store_writes(how: str) -> None:
    """Patch zarr's LocalStore.set to slow down or to SIGKILL around the commit record."""
    from zarr.storage import LocalStore

    original = LocalStore.set

    async def set_hooked(self: LocalStore, key: str, value: object) -> None:
        if how == "slow":
            time.sleep(SLOW_WRITE_S)
        if how == "before-commit" and key == "meta/zarr.json":
            os.kill(os.getpid(), signal.SIGKILL)
        await original(self, key, value)
        if how == "after-commit" and key == "meta/zarr.json":
            os.kill(os.getpid(), signal.SIGKILL)

    LocalStore.set = set_hooked


def main(path: str, ready: str, how: str) -> None:
    cameras = make_cameras()
    dataset = EpisodeDataset.create(path, cameras)
    dataset.append(make_episode(cameras, 0, 5))
    dataset.append(make_episode(cameras, 1, 7))
    big = make_episode(cameras, 2, BIG_LENGTH)
    _hook_store_writes(how)
    with open(ready, "w") as f:
        f.write("2\n")
    dataset.append(big)
    sys.exit("writer was not killed")


if __name__ == "__main__":
    main(*sys.argv[1:4])
