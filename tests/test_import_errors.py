"""Bad input to ``kdil-studio import``: each refused with one ``error:`` line naming the file and field,
exit 2, no traceback, and nothing written (no session, no dataset, no partial episode)."""

from __future__ import annotations

import hashlib
import shutil
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
import yaml

from _recordings import K, REDWOOD, T_BASE_CAM, write_bag, write_knowledgeil
from kdil_studio.cli import main
from kdil_studio.data.dataset import EpisodeDataset


def cli(monkeypatch, capsys, *args: str) -> tuple[int, str, str]:
    """Run the command line in-process: (exit code, stdout, stderr)."""
    monkeypatch.setattr(sys, "argv", ["kdil-studio", *args])
    try:
        main()
        code = 0
    except SystemExit as exc:
        code = exc.code
    out, err = capsys.readouterr()
    return code, out, err


def refused(monkeypatch, capsys, root: Path, *args: str, needles: tuple[str, ...], same_bytes: bool = True) -> str:
    """Assert the import is refused as the module docstring says; returns the error line.
    ``same_bytes=False``: files may differ in bytes (a rolled-back append leaves a shared time chunk
    rewritten with the same committed values); the caller compares the contents."""
    before = snapshot(root)
    code, _out, err = cli(monkeypatch, capsys, "import", *args, "--root", str(root))
    lines = [line for line in err.splitlines() if line.strip()]
    assert code == 2, err
    assert len(lines) == 1 and lines[0].startswith("error: "), err
    assert "Traceback" not in err
    for needle in needles:
        assert needle in lines[0], lines[0]
    after = snapshot(root)
    assert (after == before) if same_bytes else (sorted(after) == sorted(before)), "the refused import changed files"
    return lines[0]


def snapshot(root: Path) -> dict[str, str]:
    """Every file under ``root`` and its sha256."""
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file()} if root.exists() else {}


def calibration(path: Path, **override) -> Path:
    entry = {"K": K.tolist(), "T_base_cam": T_BASE_CAM.tolist(), "depth_scale": 1000}
    entry.update(override)
    entry = {k: v for k, v in entry.items() if v is not None}
    path.write_text(yaml.safe_dump({"cameras": {"front": entry}}))
    return path


@pytest.fixture
def folder(tmp_path: Path) -> Path:
    """A copy of the Redwood folder with its calibration."""
    out = tmp_path / "redwood"
    shutil.copytree(REDWOOD, out)
    calibration(out / "calibration.yaml")
    return out


ROOT = "sessions"


def test_missing_depth(folder, tmp_path, monkeypatch, capsys) -> None:
    (folder / "depth" / "00001.png").unlink()
    refused(monkeypatch, capsys, tmp_path / ROOT, "folder", str(folder), "--session", "s",
            needles=("00001.jpg", "missing depth"))


def test_colour_and_depth_of_different_sizes(folder, tmp_path, monkeypatch, capsys) -> None:
    depth = cv2.imread(str(folder / "depth" / "00002.png"), cv2.IMREAD_UNCHANGED)
    cv2.imwrite(str(folder / "depth" / "00002.png"), cv2.resize(depth, (320, 240), interpolation=cv2.INTER_NEAREST))
    refused(monkeypatch, capsys, tmp_path / ROOT, "folder", str(folder), "--session", "s",
            needles=("depth/00002.png", "320x240", "640x480"))


@pytest.mark.parametrize("case", ["no-scale", "8-bit", "wrong-scale", "all-zero"])
def test_depth_in_unknown_units_or_all_zero(case, folder, tmp_path, monkeypatch, capsys) -> None:
    first = folder / "depth" / "00000.png"
    if case == "no-scale":
        calibration(folder / "calibration.yaml", depth_scale=None)
        needles = ("unknown units", "depth_scale")
    elif case == "8-bit":
        cv2.imwrite(str(first), (cv2.imread(str(first), cv2.IMREAD_UNCHANGED) // 16).astype(np.uint8))
        needles = ("00000.png", "unknown units", "8-bit")
    elif case == "wrong-scale":
        calibration(folder / "calibration.yaml", depth_scale=1)  # millimetres read as metres
        needles = ("00000.png", "unknown units", "median")
    else:
        cv2.imwrite(str(folder / "depth" / "00002.png"), np.zeros((480, 640), np.uint16))
        needles = ("00002.png", "all zero")
    refused(monkeypatch, capsys, tmp_path / ROOT, "folder", str(folder), "--session", "s", needles=needles)


@pytest.mark.parametrize("stamps,word", [([0.0, 0.2, 0.1], "non-monotonic"), ([0.0, 0.1, 0.1], "duplicate")])
def test_bad_timestamps_in_a_folder(stamps, word, folder, tmp_path, monkeypatch, capsys) -> None:
    (folder / "timestamps.txt").write_text("".join(f"{i:05d} {t}\n" for i, t in enumerate(stamps)))
    refused(monkeypatch, capsys, tmp_path / ROOT, "folder", str(folder), "--session", "s",
            needles=("timestamps", word))


@pytest.mark.parametrize("ros2", [True, False])
def test_bad_timestamps_in_a_bag(ros2, tmp_path, monkeypatch, capsys) -> None:
    bag = write_bag(tmp_path / ("b" if ros2 else "b.bag"), ros2, stamps=[100.0, 100.1, 100.1])
    refused(monkeypatch, capsys, tmp_path / ROOT, "rosbag", str(bag), "--session", "s", "--mapping",
            str(_bag_mapping(tmp_path)), needles=("/camera/color/image_raw", "duplicate"))


def test_camera_without_calibration(tmp_path, monkeypatch, capsys) -> None:
    src = write_knowledgeil(tmp_path / "kil", calib=False)
    (src / "calib").mkdir()
    refused(monkeypatch, capsys, tmp_path / ROOT, "knowledgeil", str(src), "--session", "s",
            needles=("cam_A_intr.npy", "no calibration"))
    bag = write_bag(tmp_path / "b2", True, with_tf=False)
    refused(monkeypatch, capsys, tmp_path / ROOT, "rosbag", str(bag), "--session", "s", "--mapping",
            str(_bag_mapping(tmp_path, tcp=False)), needles=("camera front", "no TF path", "camera_optical"))
    folder = tmp_path / "nocal"
    shutil.copytree(REDWOOD, folder)
    refused(monkeypatch, capsys, tmp_path / ROOT, "folder", str(folder), "--session", "s",
            needles=("no calibration", "--calibration"))


def test_calibration_that_is_not_rigid(folder, tmp_path, monkeypatch, capsys) -> None:
    scaled = T_BASE_CAM.copy()
    scaled[:3, :3] *= 1.1
    calibration(folder / "calibration.yaml", T_base_cam=scaled.tolist())
    refused(monkeypatch, capsys, tmp_path / ROOT, "folder", str(folder), "--session", "s",
            needles=("calibration.yaml", "T_base_cam", "not a rigid transform"))
    src = write_knowledgeil(tmp_path / "kil")
    mirrored = T_BASE_CAM.copy()
    mirrored[:3, 0] *= -1  # a reflection: orthonormal, det -1
    np.save(src / "calib" / "calib_7" / "cam_A_to_base.npy", mirrored)
    refused(monkeypatch, capsys, tmp_path / ROOT, "knowledgeil", str(src), "--session", "s",
            needles=("cam_A_to_base.npy", "not a rigid transform"))


@pytest.mark.parametrize("case", ["empty", "truncated-png", "truncated-jpg", "truncated-bag", "truncated-parquet"])
def test_empty_or_truncated_file(case, folder, tmp_path, monkeypatch, capsys) -> None:
    root = tmp_path / ROOT
    if case == "empty":
        (folder / "depth" / "00001.png").write_bytes(b"")
        refused(monkeypatch, capsys, root, "folder", str(folder), "--session", "s", needles=("00001.png", "empty"))
    elif case == "truncated-png":
        data = (folder / "depth" / "00002.png").read_bytes()
        (folder / "depth" / "00002.png").write_bytes(data[: len(data) // 2])
        refused(monkeypatch, capsys, root, "folder", str(folder), "--session", "s",
                needles=("00002.png", "truncated"))
    elif case == "truncated-jpg":
        data = (folder / "rgb" / "00001.jpg").read_bytes()
        (folder / "rgb" / "00001.jpg").write_bytes(data[: len(data) // 2])
        refused(monkeypatch, capsys, root, "folder", str(folder), "--session", "s",
                needles=("00001.jpg", "truncated"))
    elif case == "truncated-bag":
        bag = write_bag(tmp_path / "t.bag", False)
        bag.write_bytes(bag.read_bytes()[:4000])
        refused(monkeypatch, capsys, root, "rosbag", str(bag), "--session", "s", "--mapping",
                str(_bag_mapping(tmp_path)), needles=("t.bag", "not a readable ROS bag"))
    else:
        from _lerobot_v3 import write_dataset
        from _recordings import redwood_frames

        rgb, depth = redwood_frames()[0]
        lr = write_dataset(tmp_path / "lr", [dict(rgb=rgb[None], depth=depth[None], state=np.zeros((1, 10), np.float32),
                                                  action=np.zeros((1, 10), np.float32))], video=False)
        data = lr / "data/chunk-000/file-000.parquet"
        data.write_bytes(data.read_bytes()[:300])
        cal = tmp_path / "cal.yaml"
        cal.write_text(yaml.safe_dump({"cameras": {"camera": {"K": K.tolist(), "T_base_cam": T_BASE_CAM.tolist()}}}))
        refused(monkeypatch, capsys, root, "lerobot", str(lr), "--session", "s", "--calibration", str(cal),
                needles=("file-000.parquet", "not a readable parquet"))


@pytest.mark.parametrize("ros2", [True, False])
def test_bag_without_the_named_topic(ros2, tmp_path, monkeypatch, capsys) -> None:
    bag = write_bag(tmp_path / ("b" if ros2 else "b.bag"), ros2)
    mapping = _bag_mapping(tmp_path, depth="/camera/aligned_depth/image_raw")
    refused(monkeypatch, capsys, tmp_path / ROOT, "rosbag", str(bag), "--session", "s", "--mapping", str(mapping),
            needles=("no topic /camera/aligned_depth/image_raw", "/camera/depth/image_raw"))


def test_a_real_ros1_bag_without_the_named_topic(tmp_path, monkeypatch, capsys) -> None:
    """tests/data/inorbit/: a bag recorded by ROS 1's rosbag, holding only two sensor topics."""
    bag = Path(__file__).with_name("data") / "inorbit" / "fake_sensors_sample.bag"
    refused(monkeypatch, capsys, tmp_path / ROOT, "rosbag", str(bag), "--session", "s", "--mapping",
            str(_bag_mapping(tmp_path)), needles=("no topic /camera/color/image_raw", "/my_magnetic_field, "
                                                                                       "/my_temperature"))


def test_a_bad_episode_takes_back_the_whole_run(folder, tmp_path, monkeypatch, capsys) -> None:
    """Two episode folders, the second bad in its last frame (found while loading, after the first
    was appended): the existing dataset is left exactly as it was."""
    root = tmp_path / ROOT
    code, out, err = cli(monkeypatch, capsys, "import", "folder", str(folder), "--session", "s", "--root", str(root),
                         "--dataset", "frames")
    assert code == 0, err
    two = tmp_path / "two"
    for name in ("a", "b"):
        shutil.copytree(folder, two / name)
    cv2.imwrite(str(two / "b" / "depth" / "00002.png"), np.zeros((480, 640), np.uint16))
    path = root / "s" / "frames.zarr"
    before = EpisodeDataset.open(path)
    arrays = {k: before.episode(0).array(k) for k in before.keys}
    refused(monkeypatch, capsys, root, "folder", str(two), "--session", "s", "--dataset", "frames",
            needles=("b/depth/00002.png", "all zero"), same_bytes=False)
    after = EpisodeDataset.open(path)
    assert len(after) == 1 and after.num_frames == 3 and after.keys == sorted(arrays)
    for key, value in arrays.items():
        np.testing.assert_array_equal(after.episode(0).array(key), value, err_msg=key)
    assert after._root["data/timestamp"].shape == (3,)  # the arrays are cut back to the record


def _bag_mapping(tmp_path: Path, depth: str = "/camera/depth/image_raw", tcp: bool = True) -> Path:
    path = tmp_path / "mapping.yaml"
    mapping = {"cameras": {"front": {"rgb": "/camera/color/image_raw", "depth": depth,
                                     "info": "/camera/color/camera_info"}}, "base_frame": "base_link"}
    if tcp:
        mapping.update({"tcp": {"frame": "tool0"}, "gripper": {"topic": "/joint_states"}})
    path.write_text(yaml.safe_dump(mapping))
    return path


@pytest.mark.parametrize("args,needle", [
    (("nope",), "unknown format 'nope'"),
    (("folder", "--quat", "abcd"), "--quat must be xyzw or wxyz"),
    (("folder", "--dataset", "../x"), "--dataset"),
    (("rosbag",), "--mapping"),
    (("lerobot",), "meta/info.json: missing"),
])
def test_bad_options(args, needle, folder, tmp_path, monkeypatch, capsys) -> None:
    refused(monkeypatch, capsys, tmp_path / ROOT, args[0], str(folder), *args[1:], "--session", "s", needles=(needle,))


def test_a_failed_import_into_a_folder_without_a_session_leaves_no_session(folder, tmp_path, monkeypatch,
                                                                           capsys) -> None:
    root = tmp_path / ROOT
    (root / "s").mkdir(parents=True)
    (root / "s" / "notes.txt").write_text("mine")
    cv2.imwrite(str(folder / "depth" / "00002.png"), np.zeros((480, 640), np.uint16))  # found while loading
    refused(monkeypatch, capsys, root, "folder", str(folder), "--session", "s", needles=("all zero",))
    assert sorted(p.name for p in (root / "s").iterdir()) == ["notes.txt"]
