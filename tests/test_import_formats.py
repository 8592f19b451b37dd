"""``kdil-studio import``: real RGB-D frames (Open3D's Redwood and TUM samples) through every format,
compared value by value with their sources; resuming; the LeRobot round trip of simulated episodes."""

from __future__ import annotations

import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest
import yaml

from _recordings import DATA, K, REDWOOD, T_BASE_CAM, redwood_frames, tcp_poses, write_bag, write_knowledgeil
from test_import_errors import cli
from kdil_studio.data.dataset import EpisodeDataset
from kdil_studio.geometry.camera import Camera
from kdil_studio.session.session import Session


def calib_file(path: Path, name: str = "front", scale: float | None = 1000) -> Path:
    entry = {"K": K.tolist(), "T_base_cam": T_BASE_CAM.tolist()}
    if scale is not None:
        entry["depth_scale"] = scale
    path.write_text(yaml.safe_dump({"cameras": {name: entry}}))
    return path


def test_folder_redwood_resumes_and_the_session_trains_on_it(tmp_path, monkeypatch, capsys) -> None:
    root = tmp_path / "sessions"
    args = ("import", "folder", str(REDWOOD), "--session", "real", "--calibration", str(calib_file(tmp_path / "c.yaml")),
            "--roles", "sofa", "--root", str(root))
    code, out, err = cli(monkeypatch, capsys, *args)
    assert code == 0, err
    assert "imported 1 episodes (3 frames)" in out
    ds = EpisodeDataset.open(root / "real" / "redwood.zarr")
    ep = ds.episode(0)
    assert ep.meta["objects"] == ["sofa"] and "task" not in ep.meta and ep.meta["source"]["format"] == "folder"
    for t, (rgb, depth) in enumerate(redwood_frames()):
        np.testing.assert_array_equal(ep.frame(t)["front/rgb"], rgb)
        np.testing.assert_array_equal(ep.frame(t)["front/depth"], depth)  # Redwood depth is millimetres
    np.testing.assert_allclose(ep.array("timestamp"), [0, 1 / 30, 2 / 30])  # numbered frames at --fps 30
    np.testing.assert_allclose(ep.cameras[0].K(), K)
    np.testing.assert_allclose(ep.cameras[0].T_base_cam, T_BASE_CAM, atol=1e-7)
    assert "state" not in ds.keys  # static frames
    from kdil_studio.replay.demo import record_demo

    rrd = record_demo(ds, 0, tmp_path / "redwood.rrd")  # a replay shows images and clouds, no robot
    assert rrd.stat().st_size > 100_000
    sess = Session.open("real", root)
    assert sess.task.role_names == ["sofa"]
    assert [e.ref.episode for e in sess.training_episodes()] == [0]
    code, out, err = cli(monkeypatch, capsys, *args)  # resumed: nothing new
    assert code == 0 and "imported 0 episodes" in out and "1 already there" in out
    assert len(EpisodeDataset.open(root / "real" / "redwood.zarr")) == 1


def test_folder_tum_scale_and_lifted_points(tmp_path, monkeypatch, capsys) -> None:
    tum = tmp_path / "tum"
    shutil.copytree(DATA / "open3d" / "tum", tum)
    calib_file(tum / "calibration.yaml", scale=5000)  # TUM: 5000 units per metre
    code, _out, err = cli(monkeypatch, capsys, "import", "folder", str(tum), "--session", "t", "--root",
                          str(tmp_path / "s"))
    assert code == 0, err
    ep = EpisodeDataset.open(tmp_path / "s" / "t" / "tum.zarr").episode(0)
    raw = cv2.imread(str(tum / "depth" / "000000.png"), cv2.IMREAD_UNCHANGED)
    np.testing.assert_array_equal(ep.frame(0)["front/depth"], np.rint(raw / 5).astype(np.uint16))
    # One lifted pixel by hand: (u, v) = (320, 200) through K and T_base_cam, metres.
    cam = ep.cameras[0]
    z = ep.frame(0)["front/depth"][200, 320] / 1000.0
    p_cam = np.array([(320 - 319.5) / 525.0 * z, (200 - 239.5) / 525.0 * z, z])
    np.testing.assert_allclose(cam.unproject(np.array([[320.0, 200.0]]), np.array([z]))[0],
                               T_BASE_CAM[:3, :3] @ p_cam + T_BASE_CAM[:3, 3], atol=1e-5)


@pytest.mark.parametrize("quat", ["wxyz", "xyzw"])
def test_knowledgeil(quat, tmp_path, monkeypatch, capsys) -> None:
    src = write_knowledgeil(tmp_path / "kil", quat=quat, finish_ms=1100)  # the third frame (1200 ms) is after finish
    flags = () if quat == "wxyz" else ("--quat", "xyzw")
    code, _out, err = cli(monkeypatch, capsys, "import", "knowledgeil", str(src), "--session", "k", "--root",
                          str(tmp_path / "s"), *flags)
    assert code == 0, err
    ep = EpisodeDataset.open(tmp_path / "s" / "k" / "kil.zarr").episode(0)
    assert ep.length == 2 and ep.meta["source"]["calibration"] == "calib_7"
    np.testing.assert_allclose(ep.array("timestamp"), [1.0, 1.1])
    poses = tcp_poses(3)[:2]
    state = ep.array("state")
    np.testing.assert_allclose(state[:, :3], poses[:, :3, 3], atol=1e-6)
    np.testing.assert_allclose(state[:, 3:6], poses[:, :3, 0], atol=1e-6)
    np.testing.assert_allclose(state[:, 6:9], poses[:, :3, 1], atol=1e-6)
    np.testing.assert_allclose(state[:, 9], [100 * 0.095 / 1000, 200 * 0.095 / 1000], atol=1e-7)
    np.testing.assert_allclose(ep.array("action")[0], state[1])
    np.testing.assert_array_equal(ep.frame(1)["cam_A/depth"], redwood_frames()[1][1])
    np.testing.assert_allclose(ep.cameras[0].T_base_cam, T_BASE_CAM, atol=1e-7)


@pytest.mark.parametrize("ros2,compressed", [(True, False), (False, False), (True, True)])
def test_rosbag(ros2, compressed, tmp_path, monkeypatch, capsys) -> None:
    bag = write_bag(tmp_path / ("bag2" if ros2 else "bag1.bag"), ros2, compressed=compressed)
    mapping = tmp_path / "m.yaml"
    mapping.write_text(yaml.safe_dump({
        "cameras": {"front": {"rgb": "/camera/color/image_raw", "depth": "/camera/depth/image_raw",
                              "info": "/camera/color/camera_info"}},
        "base_frame": "base_link", "tcp": {"frame": "tool0"}, "gripper": {"topic": "/joint_states", "scale": 2.0}}))
    code, _out, err = cli(monkeypatch, capsys, "import", "rosbag", str(bag), "--session", "r", "--mapping",
                          str(mapping), "--root", str(tmp_path / "s"), "--dataset", "bags")
    assert code == 0, err
    ep = EpisodeDataset.open(tmp_path / "s" / "r" / "bags.zarr").episode(0)
    frames = redwood_frames()
    assert ep.length == 3
    for t in range(3):
        np.testing.assert_array_equal(ep.frame(t)["front/rgb"], frames[t][0])
        np.testing.assert_array_equal(ep.frame(t)["front/depth"], frames[t][1])
    np.testing.assert_allclose(ep.array("timestamp"), [100.0, 100.1, 100.2])
    np.testing.assert_allclose(ep.cameras[0].K(), K)
    np.testing.assert_allclose(ep.cameras[0].T_base_cam, T_BASE_CAM, atol=1e-6)  # from /tf_static
    np.testing.assert_allclose(ep.array("state")[:, :3], tcp_poses(3)[:, :3, 3], atol=1e-6)  # from /tf
    np.testing.assert_allclose(ep.array("state")[:, 9], [0.02, 0.04, 0.06], atol=1e-7)


def _sim_episode(steps: int = 3):
    """Frames of the simulator's mug world: exact depth (m), rendered colour, states, cameras."""
    from kdil_studio.sim.world import SimEnv

    env = SimEnv("mug", seed=3)
    rgb, depth_m, states = [], [], []
    for _ in range(steps):
        view = env.render_views()["front"]
        rgb.append(view.rgb)
        depth_m.append(view.depth_m)
        states.append(env.state())
        target = env.state().copy()
        target[2] += 0.01
        env.step(target)
    camera = next(c for c in env.cameras if c.name == "front")
    env.close()
    return np.stack(rgb), np.stack(depth_m), np.stack(states).astype(np.float32), camera


@pytest.mark.parametrize("video", [False, True])
def test_lerobot_round_trip_of_simulated_episodes(video, tmp_path, monkeypatch, capsys) -> None:
    """Written in LeRobot's v3 layout (by tests/_lerobot_v3.py: the lerobot package itself does not
    install beside this torch), imported back: RGB equal (PNG images; lossless video within 2 levels
    of its YUV conversion), depth within lerobot's 12-bit quantiser, states equal, and the lifted
    cloud within 3 mm of the simulator's exact depth."""
    from _lerobot_v3 import write_dataset

    rgb, depth_m, states, camera = _sim_episode()
    valid = (depth_m >= 0.1) & (depth_m <= 3.0)
    depth_mm = np.where(valid, np.rint(depth_m * 1000), 0).astype(np.uint16)
    src = write_dataset(tmp_path / "lr", [dict(rgb=rgb, depth=depth_mm, state=states, action=states)], video=video)
    cal = tmp_path / "cal.yaml"
    cal.write_text(yaml.safe_dump({"cameras": {"front": {"K": camera.K().tolist(),
                                                         "T_base_cam": camera.T_base_cam.tolist()}}}))
    mapping = tmp_path / "map.yaml"
    mapping.write_text(yaml.safe_dump({"cameras": {"front": {"rgb": "observation.images.front",
                                                             "depth": "observation.depth.front"}},
                                       "state": {"key": "observation.state", "layout": "tcp_pos_rot6d_gripper"},
                                       "action": {"key": "action", "layout": "tcp_pos_rot6d_gripper"}}))
    code, _out, err = cli(monkeypatch, capsys, "import", "lerobot", str(src), "--session", "l", "--calibration",
                          str(cal), "--mapping", str(mapping), "--root", str(tmp_path / "s"))
    assert code == 0, err
    ep = EpisodeDataset.open(tmp_path / "s" / "l" / "lr.zarr").episode(0)
    got_rgb = ep.array("front/rgb")
    assert np.abs(got_rgb.astype(int) - rgb).max() <= (2 if video else 0)
    np.testing.assert_array_equal(ep.array("state"), states)
    got = ep.array("front/depth")
    step_mm = 1000 * (10.0 + 3.5) * (np.log(13.5) - np.log(3.51)) / 4095  # the quantiser's step at 10 m, mm
    assert np.abs(got.astype(int) - depth_mm.astype(int))[valid].max() <= step_mm / 2 + 1
    if not video:
        np.testing.assert_array_equal(got, depth_mm)
    cam = ep.cameras[0]
    v, u = np.nonzero(valid[0] & (got[0] > 0))
    pixels = np.stack([u, v], axis=1).astype(np.float32)
    lifted = cam.unproject(pixels, got[0][v, u] / 1000.0)
    exact = camera.unproject(pixels, depth_m[0][v, u])
    err_mm = 1000 * np.linalg.norm(lifted - exact, axis=1)
    assert len(err_mm) > 10000 and err_mm.max() < 3.0, (len(err_mm), err_mm.max())


def test_camera_from_k_matches_the_calibration() -> None:
    cam = Camera.from_K(K, (640, 480), T_BASE_CAM, name="front")
    assert (cam.width, cam.height, cam.fx, cam.cx, cam.cy) == (640, 480, 525.0, 319.5, 239.5)
    with pytest.raises(Exception, match="no skew"):
        Camera.from_K(np.array([[525, 1, 319.5], [0, 525, 239.5], [0, 0, 1]]), (640, 480), T_BASE_CAM)


def test_the_documented_python_api_runs_on_a_real_frame() -> None:
    """The ten lines of docs/importing.md, run on the first Redwood frame with the shipped mug template."""
    text = (Path(__file__).parents[1] / "docs" / "importing.md").read_text()
    code = text.split("## The one-call Python API")[1].split("```python\n")[1].split("```")[0]
    assert len([line for line in code.splitlines() if line.strip()]) <= 10
    rgb, depth_mm = redwood_frames()[0]
    template = Path(__file__).parents[1] / "kdil_studio" / "templates" / "mug.json"
    scope = {"K": K, "T_base_cam": T_BASE_CAM, "rgb": rgb, "depth_mm": depth_mm,
             "lower": np.array([-1.5, -1.5, -1.0]), "upper": np.array([2.5, 1.5, 2.0])}
    exec(code.replace('"templates/mug.json"', repr(str(template))), scope)
    result, scene = scope["result"], scope["scene"]
    assert len(scene.cloud) > 1000 and scene.cloud.features is not None
    assert result.positions.shape == (len(scope["KnowledgeTemplate"].load(template).keypoints), 3)
