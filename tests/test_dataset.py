"""The zarr episode dataset: round trip, lazy reads, metadata, errors, and a writer killed mid-append."""

from __future__ import annotations

import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import zarr
from zarr.storage import LocalStore

from _writer_proc import BIG_LENGTH, make_cameras, make_episode
from kdil_studio.data.dataset import EpisodeDataset
from kdil_studio.data.episode import Episode
from kdil_studio.data.verify import verify_dataset
from kdil_studio.errors import FormatError, InputError, NotFoundError
from kdil_studio.geometry.camera import Camera

WRITER = Path(__file__).with_name("_writer_proc.py")


@pytest.fixture
def two_episodes(tmp_path: Path) -> tuple[Path, list]:
    cameras = make_cameras()
    episodes = [make_episode(cameras, 0, 5), make_episode(cameras, 1, 7)]
    dataset = EpisodeDataset.create(tmp_path / "ds.zarr", cameras)
    for episode in episodes:
        dataset.append(episode)
    return tmp_path / "ds.zarr", episodes


def assert_episode_equal(view, episode) -> None:
    assert view.length == episode.length
    for key, value in episode.frames.items():
        stored = view.array(key)
        assert stored.dtype == value.dtype and stored.shape == value.shape, key
        np.testing.assert_array_equal(stored, value, err_msg=key)


def test_round_trip(two_episodes) -> None:
    path, episodes = two_episodes
    dataset = EpisodeDataset.open(path)
    assert len(dataset) == 2
    assert dataset.num_frames == 12
    assert dataset.keys == sorted(episodes[0].frames)
    assert len(dataset.keys) == 10
    for i, episode in enumerate(episodes):
        assert_episode_equal(dataset.episode(i), episode)
    assert [c.to_dict() for c in dataset.cameras] == [c.to_dict() for c in make_cameras()]
    # Diffusion Policy convention, readable with plain zarr.
    root = zarr.open_group(path, mode="r")
    np.testing.assert_array_equal(root["meta/episode_ends"][:], [5, 12])
    assert root["meta/episode_ends"].dtype == np.int64
    assert root["data/state"].shape == (12, 10)
    assert root["data/front/rgb"].shape == (12, 32, 40, 3)
    assert root["data/front/rgb"].chunks == (1, 32, 40, 3)
    assert root["data/side/depth"].dtype == np.uint16
    assert root["data/side/segmentation"].dtype == np.int16
    np.testing.assert_array_equal(root["data/action"][5:12], episodes[1].frames["action"])


def test_frame_and_metadata(two_episodes) -> None:
    path, episodes = two_episodes
    view = EpisodeDataset.open(path).episode(1)
    frame = view.frame(3)
    assert sorted(frame) == sorted(episodes[1].frames)
    for key, value in episodes[1].frames.items():
        np.testing.assert_array_equal(frame[key], value[3], err_msg=key)
    np.testing.assert_array_equal(view.frame(-1)["state"], episodes[1].frames["state"][6])
    assert view.start == 5
    assert view.meta == {
        "task": "mug",
        "instance": "mug_001",
        "seed": 1,
        "success": False,
        "objects": ["coaster", "mug"],
        "keypoint_names": ["rim", "handle", "base"],
        "params": {"radius": 0.041, "seed_list": [1, 2]},
        "length": 7,
    }
    assert EpisodeDataset.open(path).episode(-2).meta["success"] is True


def test_reads_only_the_episode_chunks(two_episodes, monkeypatch) -> None:
    path, _ = two_episodes
    dataset = EpisodeDataset.open(path)
    read: list[str] = []
    original = LocalStore.get

    async def spy(self, key, *args, **kwargs):
        read.append(key)
        return await original(self, key, *args, **kwargs)

    monkeypatch.setattr(LocalStore, "get", spy)
    dataset.episode(1).frame(3)
    rgb_chunks = sorted(k for k in read if k.startswith("data/front/rgb/c/"))
    assert rgb_chunks == ["data/front/rgb/c/8/0/0/0"]  # frame 5 + 3 only
    read.clear()
    dataset.episode(0).array("side/depth")
    assert sorted(read) == [f"data/side/depth/c/{t}/0/0" for t in range(5)]


def test_errors(tmp_path: Path, two_episodes) -> None:
    path, episodes = two_episodes
    with pytest.raises(NotFoundError, match="does not exist"):
        EpisodeDataset.open(tmp_path / "missing.zarr")
    (tmp_path / "plain").mkdir()
    with pytest.raises(FormatError, match="not a kdil-studio dataset"):
        EpisodeDataset.open(tmp_path / "plain")
    zarr.open_group(tmp_path / "other.zarr", mode="w").create_array("x", shape=(3,), dtype="f4")
    with pytest.raises(FormatError, match="not a kdil-studio dataset"):
        EpisodeDataset.open(tmp_path / "other.zarr")
    with pytest.raises(InputError, match="already exists"):
        EpisodeDataset.create(path, make_cameras())
    with pytest.raises(InputError, match="read-only"):
        EpisodeDataset.open(path).append(episodes[0])
    dataset = EpisodeDataset.open(path, mode="a")
    resized = make_cameras()
    resized[1] = Camera.look_at("side", eye=(0.55, -0.85, 0.55), target=(0.52, 0.0, 0.02), width=48, height=32, fx=40.0, fy=40.0)
    with pytest.raises(InputError, match="differ from the dataset"):
        dataset.append(make_episode(resized, 2, 3))
    with pytest.raises(InputError, match="differ from the dataset"):
        dataset.append(make_episode(make_cameras()[::-1], 2, 3))
    bad = make_episode(make_cameras(), 3, 3)
    bad.frames["state"] = bad.frames["state"].astype(np.float64)
    with pytest.raises(InputError, match="state must be float32"):
        dataset.append(bad)
    bad = make_episode(make_cameras(), 3, 3)
    del bad.frames["keypoints_gt"]
    with pytest.raises(InputError, match="keys"):
        dataset.append(bad)
    bad = make_episode(make_cameras(), 3, 3)
    bad.frames["action"] = bad.frames["action"][:2]
    with pytest.raises(InputError, match="action has 2 frames"):
        dataset.append(bad)
    with pytest.raises(NotFoundError, match="episode 2 does not exist"):
        dataset.episode(2)
    with pytest.raises(NotFoundError, match="frame 7 does not exist"):
        dataset.episode(1).frame(7)
    with pytest.raises(NotFoundError, match="'nope' is not in dataset"):
        dataset.episode(1).array("nope")
    assert len(EpisodeDataset.open(path)) == 2  # rejected appends wrote nothing


def _run_writer(tmp_path: Path, how: str) -> tuple[Path, int]:
    """Run the writer until it dies; returns the store path and the writer's return code."""
    path, ready = tmp_path / "ds.zarr", tmp_path / "ready"
    proc = subprocess.Popen([sys.executable, str(WRITER), str(path), str(ready), how])
    try:
        if how == "slow":
            deadline = time.monotonic() + 60
            while not ready.exists():
                assert proc.poll() is None and time.monotonic() < deadline, "writer died before episode 1 committed"
                time.sleep(0.01)
            time.sleep(0.5)
            proc.send_signal(signal.SIGKILL)
        return path, proc.wait(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()


@pytest.mark.parametrize("how", ["slow", "before-commit", "after-commit"])
def test_kill_mid_append(tmp_path: Path, how: str) -> None:
    path, rc = _run_writer(tmp_path, how)
    assert rc == -signal.SIGKILL
    cameras = make_cameras()
    expected = [make_episode(cameras, 0, 5), make_episode(cameras, 1, 7)]
    committed = 3 if how == "after-commit" else 2
    if committed == 3:
        expected.append(make_episode(cameras, 2, BIG_LENGTH))
    root = zarr.open_group(path, mode="r")
    stored = root["data/state"].shape[0]
    if how == "slow":  # the kill landed among the data writes: frames beyond the commit exist
        assert stored == 12 + BIG_LENGTH and root["meta/episode_ends"].shape == (2,)
    if how == "before-commit":  # data and episode_ends are ahead of the commit record
        assert stored == 12 + BIG_LENGTH and root["meta/episode_ends"].shape == (3,)
    reader = EpisodeDataset.open(path)
    assert len(reader) == committed
    assert reader.num_frames == sum(e.length for e in expected)
    for i, episode in enumerate(expected):
        assert_episode_equal(reader.episode(i), episode)
        assert reader.episode(i).meta["instance"] == episode.instance

    writer = EpisodeDataset.open(path, mode="a")  # repairs: truncates to the commit
    root = zarr.open_group(path, mode="r")
    assert root["data/state"].shape[0] == writer.num_frames
    assert root["data/front/rgb"].shape[0] == writer.num_frames
    assert root["meta/episode_ends"].shape == (committed,)
    extra = make_episode(cameras, 9, 4)
    writer.append(extra)
    reopened = EpisodeDataset.open(path)
    assert len(reopened) == committed + 1
    for i, episode in enumerate([*expected, extra]):
        assert_episode_equal(reopened.episode(i), episode)
    np.testing.assert_array_equal(
        zarr.open_group(path, mode="r")["meta/episode_ends"][:], np.cumsum([e.length for e in [*expected, extra]])
    )


def test_first_episode_killed_leaves_an_empty_dataset(tmp_path: Path) -> None:
    cameras = make_cameras()
    path = tmp_path / "ds.zarr"
    EpisodeDataset.create(path, cameras)
    # Simulate a writer killed after creating arrays of an uncommitted first episode.
    zarr.open_group(path, mode="r+")["data"].create_array("state", shape=(3, 4), dtype="f4")
    assert EpisodeDataset.open(path).keys == ["state"]
    repaired = EpisodeDataset.open(path, mode="a")
    assert repaired.keys == [] and len(repaired) == 0
    repaired.append(make_episode(cameras, 0, 5))
    assert_episode_equal(EpisodeDataset.open(path).episode(0), make_episode(cameras, 0, 5))


V1 = Path(__file__).with_name("data") / "v1" / "sim_v1.zarr"


def test_a_version_1_dataset_reads_unchanged_and_migrates_on_append(tmp_path: Path) -> None:
    """tests/data/v1/sim_v1.zarr was written by the version-1 writer (main at e87c161)."""
    cameras = make_cameras()
    old = EpisodeDataset.open(V1)
    assert old.version == 1 and len(old) == 2
    for i, (seed, length) in enumerate([(0, 2), (1, 3)]):
        assert_episode_equal(old.episode(i), make_episode(cameras, seed, length))
        assert old.episode(i).meta["instance"] == f"mug_{seed:03d}"
        assert [c.to_dict() for c in old.episode(i).cameras] == [c.to_dict() for c in cameras]
    np.testing.assert_allclose(old.episode(1).timestamps(), [0.0, 0.1, 0.2])
    copy = tmp_path / "v1.zarr"
    shutil.copytree(V1, copy)
    writer = EpisodeDataset.open(copy, mode="a")
    writer.append(make_episode(cameras, 5, 4))
    assert zarr.open_group(copy, mode="r").attrs["kdil_dataset"]["schema_version"] == 2
    assert_episode_equal(EpisodeDataset.open(copy).episode(2), make_episode(cameras, 5, 4))
    assert verify_dataset(copy).ok


def test_per_episode_cameras_and_static_frames(tmp_path: Path) -> None:
    cameras = make_cameras()
    moved = [cameras[0], Camera.look_at("side", eye=(0.55, -0.80, 0.55), target=(0.52, 0.0, 0.02), width=40,
                                        height=32, fx=41.0, fy=41.0)]
    dataset = EpisodeDataset.create(tmp_path / "ds.zarr", cameras)
    for cams, seed in ((cameras, 0), (moved, 1)):
        ep = make_episode(cams, seed, 3)
        frames = {k: v for k, v in ep.frames.items() if "/" in k}  # images only: static frames
        frames["timestamp"] = 5.0 + 0.25 * np.arange(3)
        dataset.append(Episode(cameras=cams, frames=frames, objects=["mug"]))
    reader = EpisodeDataset.open(tmp_path / "ds.zarr")
    assert "state" not in reader.keys and "cameras" not in reader.episode(0).meta
    assert [c.to_dict() for c in reader.episode(1).cameras] == [c.to_dict() for c in moved]
    assert reader.episode(1).cameras[1].fx == 41.0 and reader.cameras[1].fx == 40.0
    np.testing.assert_allclose(reader.episode(1).timestamps(), [0.0, 0.25, 0.5])
    bad = make_episode(cameras, 2, 3)
    frames = {k: v for k, v in bad.frames.items() if "/" in k}
    frames["timestamp"] = np.array([1.0, 1.0, 2.0])
    with pytest.raises(InputError, match="strictly increasing"):
        dataset.append(Episode(cameras=cameras, frames=frames))


@pytest.mark.parametrize("damage", ["deleted", "garbage"])
def test_a_damaged_chunk_is_an_error_not_zeros(damage: str, two_episodes, capsys, monkeypatch) -> None:
    path, _ = two_episodes
    assert verify_dataset(path).ok
    for key in ("data/state/c/0/0", "data/front/rgb/c/6/0/0/0"):
        if damage == "deleted":
            (path / key).unlink()
        else:
            (path / key).write_bytes(b"\x00garbage" * 8)
    view = EpisodeDataset.open(path).episode(1)
    with pytest.raises(FormatError, match="data/state"):
        view.array("state")
    with pytest.raises(FormatError, match="data/front/rgb"):
        view.frame(1)  # frame 6 of the store
    assert EpisodeDataset.open(path).episode(0).array("front/rgb").shape == (5, 32, 40, 3)  # intact chunks read
    report = verify_dataset(path)
    word = "missing" if damage == "deleted" else "does not decode"
    assert len(report.problems) == 2 and all(word in p for p in report.problems), report.problems
    assert "frames 6-6" in " ".join(report.problems) or "data/front/rgb/c/6/0/0/0" in " ".join(report.problems)
    quick = verify_dataset(path, images=False)  # training's check: decodes only the non-image arrays
    assert len(quick.problems) == (2 if damage == "deleted" else 1)
    result = subprocess.run([sys.executable, "-m", "kdil_studio.cli", "dataset", "verify", str(path)],
                            capture_output=True, text=True)
    assert result.returncode == 2 and "Traceback" not in result.stderr
    assert result.stderr.strip().splitlines()[-1].startswith("error: ") and "2 problems" in result.stderr


def test_verify_finds_counts_that_disagree(two_episodes) -> None:
    path, _ = two_episodes
    root = zarr.open_group(path, mode="r+")
    root["meta/episode_ends"][1] = 11
    report = verify_dataset(path)
    assert not report.ok and "episode_ends disagrees" in report.problems[0]


def test_train_verifies_its_datasets_first(tmp_path: Path) -> None:
    from kdil_studio.policy.train_session import train_session
    from kdil_studio.session.store import open_or_create
    from kdil_studio.session.task import Role, TaskSpec

    open_or_create("s", tmp_path, task=TaskSpec("mug", (Role("coaster"), Role("mug"))))
    cameras = make_cameras()
    dataset = EpisodeDataset.create(tmp_path / "s" / "ds.zarr", cameras)
    for seed in (0, 2):
        dataset.append(make_episode(cameras, seed, 5))
    (tmp_path / "s" / "ds.zarr" / "data" / "action" / "c" / "0" / "0").unlink()
    with pytest.raises(FormatError, match="data/action: chunk missing .*dataset verify"):
        train_session("s", obs="oracle", steps=1, root=tmp_path)
    assert not (tmp_path / "s" / "runs").exists()


def test_append_in_batches_and_a_bad_batch_leaves_the_dataset_as_it_was(tmp_path: Path) -> None:
    cameras = make_cameras()
    whole = make_episode(cameras, 4, 9)
    whole.frames["timestamp"] = 10.0 + 0.1 * np.arange(9)
    parts = [{k: v[i:i + 3] for k, v in whole.frames.items()} for i in (0, 3, 6)]
    dataset = EpisodeDataset.create(tmp_path / "ds.zarr", cameras)
    head = make_episode(cameras, 4, 3)
    head.frames = parts[0]
    dataset.append(head, iter(parts[1:]))
    assert_episode_equal(EpisodeDataset.open(tmp_path / "ds.zarr").episode(0), whole)
    bad = [dict(p) for p in parts]
    bad[2]["timestamp"] = bad[2]["timestamp"] - 1.0  # goes back in time in the last batch
    with pytest.raises(InputError, match="strictly increasing"):
        dataset.append(head, iter(bad[1:]))
    wrong = [dict(p) for p in parts]
    wrong[1]["state"] = wrong[1]["state"][:, :9].copy()
    with pytest.raises(InputError, match="state has frame shape"):
        dataset.append(head, iter(wrong[1:]))
    reader = EpisodeDataset.open(tmp_path / "ds.zarr")
    assert len(reader) == 1 and reader.num_frames == 9
    assert zarr.open_group(tmp_path / "ds.zarr", mode="r")["data/front/rgb"].shape[0] == 9
    assert verify_dataset(tmp_path / "ds.zarr").ok
