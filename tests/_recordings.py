"""Recordings in other tools' formats for the import tests, built from the real Open3D frames in data/open3d/.

- :func:`write_bag`: a ROS 1 or ROS 2 bag written by the ``rosbags`` library (its writers and
  serialisers): colour, 16UC1 depth, CameraInfo, /tf_static (base -> camera), /tf (base -> tool0)
  and a JointState gripper, at 10 Hz with depth 5 ms after colour.
- :func:`write_knowledgeil`: the paper's real-robot layout around the same frames.
"""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np

DATA = Path(__file__).with_name("data")
REDWOOD = DATA / "open3d" / "redwood"
K = np.array([[525.0, 0, 319.5], [0, 525.0, 239.5], [0, 0, 1]])
"""Open3D's PrimeSense default intrinsics, which its tutorials use for these frames."""
T_BASE_CAM = np.array([[0, -1, 0, 0.5], [-1, 0, 0, 0.0], [0, 0, -1, 2.0], [0, 0, 0, 1]], dtype=np.float64)
"""A camera 2 m above the base looking down (rigid: a proper rotation)."""


def redwood_frames() -> list[tuple[np.ndarray, np.ndarray]]:
    """(rgb (480, 640, 3) uint8, depth (480, 640) uint16 mm) of the three Redwood frames."""
    out = []
    for i in range(3):
        bgr = cv2.imread(str(REDWOOD / "rgb" / f"{i:05d}.jpg"))
        out.append((bgr[..., ::-1].copy(), cv2.imread(str(REDWOOD / "depth" / f"{i:05d}.png"), cv2.IMREAD_UNCHANGED)))
    return out


def tcp_poses(n: int) -> np.ndarray:
    """(n, 4, 4) TCP poses: a line in x, turning about z."""
    out = np.tile(np.eye(4), (n, 1, 1))
    for i in range(n):
        a = 0.1 * i
        out[i, :3, :3] = [[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]]
        out[i, :3, 3] = [0.4 + 0.01 * i, 0.0, 0.2]
    return out


def quat_xyzw(rot: np.ndarray) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    return Rotation.from_matrix(rot).as_quat()


def write_bag(path: Path, ros2: bool, stamps: list[float] | None = None, with_tf: bool = True,
              compressed: bool = False) -> Path:
    """A bag of the three Redwood frames (module docstring); ``stamps`` overrides the colour stamps;
    ``compressed``: CompressedImage topics instead (PNG colour, image_transport's compressedDepth PNG)."""
    from rosbags.typesys import Stores, get_typestore

    store = get_typestore(Stores.ROS2_HUMBLE if ros2 else Stores.ROS1_NOETIC)
    if "tf2_msgs/msg/TFMessage" not in store.types:  # ROS 1's store lacks tf2_msgs
        from rosbags.typesys import get_types_from_msg

        store.register(get_types_from_msg("geometry_msgs/TransformStamped[] transforms", "tf2_msgs/msg/TFMessage"))
    T = store.types
    Header, Time = T["std_msgs/msg/Header"], T["builtin_interfaces/msg/Time"]
    frames = redwood_frames()
    stamps = stamps if stamps is not None else [100.0 + 0.1 * i for i in range(len(frames))]

    def header(t: float, frame: str):
        time = Time(sec=int(t), nanosec=int(round((t - int(t)) * 1e9)))
        return Header(stamp=time, frame_id=frame) if ros2 else Header(seq=0, stamp=time, frame_id=frame)

    def transform(parent: str, child: str, m: np.ndarray, t: float):
        q = quat_xyzw(m[:3, :3])
        return T["geometry_msgs/msg/TransformStamped"](
            header=header(t, parent), child_frame_id=child,
            transform=T["geometry_msgs/msg/Transform"](
                translation=T["geometry_msgs/msg/Vector3"](x=m[0, 3], y=m[1, 3], z=m[2, 3]),
                rotation=T["geometry_msgs/msg/Quaternion"](x=q[0], y=q[1], z=q[2], w=q[3])))

    Image, Info = T["sensor_msgs/msg/Image"], T["sensor_msgs/msg/CameraInfo"]
    ROI = T["sensor_msgs/msg/RegionOfInterest"]
    messages = []  # (topic, msgtype, time, message)
    Compressed = T["sensor_msgs/msg/CompressedImage"]
    for i, ((rgb, depth), t) in enumerate(zip(frames, stamps)):
        if compressed:
            png = cv2.imencode(".png", rgb[..., ::-1])[1].reshape(-1)
            messages.append(("/camera/color/image_raw", "sensor_msgs/msg/CompressedImage", t, Compressed(
                header=header(t, "camera_optical"), format="rgb8; png compressed bgr8", data=png)))
            dpng = np.concatenate([np.zeros(12, np.uint8), cv2.imencode(".png", depth)[1].reshape(-1)])
            messages.append(("/camera/depth/image_raw", "sensor_msgs/msg/CompressedImage", t + 0.005, Compressed(
                header=header(t + 0.005, "camera_optical"), format="16UC1; compressedDepth png", data=dpng)))
        else:
            messages.append(("/camera/color/image_raw", "sensor_msgs/msg/Image", t, Image(
                header=header(t, "camera_optical"), height=480, width=640, encoding="rgb8", is_bigendian=0,
                step=640 * 3, data=rgb.reshape(-1))))
            messages.append(("/camera/depth/image_raw", "sensor_msgs/msg/Image", t + 0.005, Image(
                header=header(t + 0.005, "camera_optical"), height=480, width=640, encoding="16UC1", is_bigendian=0,
                step=640 * 2, data=depth.astype("<u2").view(np.uint8).reshape(-1))))
        if with_tf:
            messages.append(("/tf", "tf2_msgs/msg/TFMessage", t, T["tf2_msgs/msg/TFMessage"](
                transforms=[transform("base_link", "tool0", tcp_poses(len(frames))[i], t)])))
        messages.append(("/joint_states", "sensor_msgs/msg/JointState", t, T["sensor_msgs/msg/JointState"](
            header=header(t, ""), name=["finger"], position=np.array([0.01 * (i + 1)]), velocity=np.zeros(0),
            effort=np.zeros(0))))
    info_fields = dict(header=header(stamps[0], "camera_optical"), height=480, width=640, distortion_model="plumb_bob",
                       binning_x=0, binning_y=0, roi=ROI(x_offset=0, y_offset=0, height=0, width=0, do_rectify=False))
    mats = {"D": np.zeros(5), "K": K.reshape(-1), "R": np.eye(3).reshape(-1), "P": np.zeros(12)}
    info_fields.update({(k if not ros2 else k.lower()): v for k, v in mats.items()})
    messages.append(("/camera/color/camera_info", "sensor_msgs/msg/CameraInfo", stamps[0], Info(**info_fields)))
    if with_tf:
        messages.append(("/tf_static", "tf2_msgs/msg/TFMessage", stamps[0], T["tf2_msgs/msg/TFMessage"](
            transforms=[transform("base_link", "camera_optical", T_BASE_CAM, stamps[0])])))
    messages.sort(key=lambda m: m[2])
    if ros2:
        from rosbags.rosbag2 import Writer

        writer = Writer(path, version=8)
    else:
        from rosbags.rosbag1 import Writer

        writer = Writer(path)
    with writer:
        conns = {}
        for topic, msgtype, t, msg in messages:
            if topic not in conns:
                conns[topic] = writer.add_connection(topic, msgtype, typestore=store)
            raw = store.serialize_cdr(msg, msgtype) if ros2 else store.serialize_ros1(msg, msgtype)
            writer.write(conns[topic], int(t * 1e9), raw)
    return path


def write_knowledgeil(root: Path, quat: str = "wxyz", calib: bool = True, finish_ms: int | None = None) -> Path:
    """``root/train/demo_0001`` with the three Redwood frames as camera ``cam_A``, 100 ms apart."""
    demo = root / "train" / "demo_0001"
    frames = redwood_frames()
    poses = tcp_poses(len(frames))
    for i, (rgb, depth) in enumerate(frames):
        name = str(1000 + 100 * i)
        for kind, img in (("color", rgb[..., ::-1]), ("depth", depth)):
            (demo / "cam_A" / kind).mkdir(parents=True, exist_ok=True)
            cv2.imwrite(str(demo / "cam_A" / kind / f"{name}.png"), img)
        q = quat_xyzw(poses[i, :3, :3])
        q = q if quat == "xyzw" else q[[3, 0, 1, 2]]
        (demo / "tcp").mkdir(exist_ok=True)
        (demo / "gripper_command").mkdir(exist_ok=True)
        np.save(demo / "tcp" / f"{name}.npy", np.concatenate([poses[i, :3, 3], q]))
        np.save(demo / "gripper_command" / f"{name}.npy", np.array([100.0 * (i + 1)]))
    (demo / "timestamp.txt").write_text("calib_7\n1000\n")
    (demo / "metadata.json").write_text(json.dumps({"finish_time": finish_ms if finish_ms is not None else 1200}))
    if calib:
        (root / "calib" / "calib_7").mkdir(parents=True)
        np.save(root / "calib" / "calib_7" / "cam_A_intr.npy", K)
        np.save(root / "calib" / "calib_7" / "cam_A_to_base.npy", T_BASE_CAM)
    return root
