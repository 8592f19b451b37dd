"""``rosbag``: ROS 1 (``.bag``) and ROS 2 (a folder with ``metadata.yaml``) bags, through ``rosbags``.

``source`` is one bag (one episode) or a folder of bags. The mapping YAML (``--mapping``)::

    cameras:
      front:
        rgb: /camera/color/image_raw      # sensor_msgs/Image (rgb8, bgr8, rgba8, bgra8, mono8) or CompressedImage
        depth: /camera/depth/image_raw    # Image 16UC1 / mono16 (mm) or 32FC1 (m), or compressedDepth
        info: /camera/color/camera_info   # CameraInfo (K); optional when --calibration gives K
    base_frame: base_link                 # the robot base: camera extrinsics and the TCP are taken in it
    tcp:                                  # optional (no state / action without it):
      frame: tool0                        #   a TF frame, or
      topic: /tcp_pose                    #   geometry_msgs/PoseStamped in base_frame
    gripper:                              # optional (width 0 without it): sensor_msgs/JointState
      topic: /joint_states
      index: 0                            #   position[index] x scale = width, metres
      scale: 1.0

Camera extrinsics: ``T_base_cam`` from ``--calibration`` when it has one, else the TF tree
(``/tf_static``, and the first ``/tf`` of each edge) from ``base_frame`` to the image's
``header.frame_id``. Association: the first camera's colour frames are the episode's frames
(their header stamps its timestamps, which must increase strictly); every other stream
contributes its message nearest in time, and a frame with a stream farther than
``--tolerance`` is dropped. The action of a frame is the next frame's state. A bag's episode is
read in one pass and held in memory until it is written (association needs every stream's stamps).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from kdil_studio.data.episode import Episode
from kdil_studio.data.importers import ImportOptions
from kdil_studio.data.importers.calibration import CameraCalibration, check_rigid, load_calibration
from kdil_studio.data.importers.frames import (check_same_size, check_timestamps, decode_rgb, depth_to_mm,
                                               next_actions, pose_state, quat_rotations)
from kdil_studio.data.importers.mapping import field, load_mapping
from kdil_studio.data.importers.writer import EpisodeSource
from kdil_studio.errors import InputError, first_line

_FIELDS = {"cameras", "base_frame", "tcp", "gripper"}
_TF_TOPICS = ("/tf", "/tf_static")
_DEPTH_SCALE = {"16UC1": 1000.0, "mono16": 1000.0, "32FC1": 1.0}
"""Depth units per metre of each depth encoding (REP 118: 16-bit millimetres, float metres)."""


@dataclass(frozen=True)
class _Mapping:
    cameras: dict[str, dict[str, str]]
    base_frame: str
    tcp: dict[str, Any] | None
    gripper: dict[str, Any] | None


def plan(source: Path, options: ImportOptions) -> list[EpisodeSource]:
    """One :class:`EpisodeSource` per bag of ``source`` (module docstring)."""
    if options.mapping is None:
        raise InputError("a rosbag import needs --mapping FILE naming the topics (cameras, base_frame, tcp)")
    mapping = _read_mapping(options.mapping, options.cameras)
    calibration = load_calibration(options.calibration) if options.calibration is not None else {}
    if source.is_file() or (source / "metadata.yaml").is_file():
        bags = [source]
    else:
        bags = sorted(p for p in source.iterdir() if p.suffix == ".bag" or (p / "metadata.yaml").is_file())
        if not bags:
            raise InputError(f"{source}: no bags (a .bag file or a ROS 2 bag folder with metadata.yaml)")
    return [_plan_bag(bag, mapping, calibration, options) for bag in bags]


def _read_mapping(path: Path, only: tuple[str, ...]) -> _Mapping:
    data = load_mapping(path, _FIELDS)
    where = f"mapping {path}"
    cams = field(data, "cameras", dict, where)
    cameras = {}
    for name, entry in cams.items():
        if only and name not in only:
            continue
        w = f"{where}: cameras.{name}"
        if not isinstance(entry, dict):
            raise InputError(f"{w}: expected rgb, depth and info topics")
        cameras[str(name)] = {k: field(entry, k, str, w) for k in ("rgb", "depth")}
        if entry.get("info") is not None:
            cameras[str(name)]["info"] = field(entry, "info", str, w)
    missing = [c for c in only if c not in cameras]
    if missing or not cameras:
        raise InputError(f"{where}: no camera {missing[0] if missing else ''} (cameras: {', '.join(map(str, cams))})")
    tcp = field(data, "tcp", dict, where, None)
    if tcp is not None and (("frame" in tcp) == ("topic" in tcp)):
        raise InputError(f"{where}: tcp needs either frame (TF) or topic (PoseStamped)")
    gripper = field(data, "gripper", dict, where, None)
    if gripper is not None:
        field(gripper, "topic", str, f"{where}: gripper")
        field(gripper, "index", int, f"{where}: gripper", 0)
        field(gripper, "scale", (int, float), f"{where}: gripper", 1.0)
    return _Mapping(cameras, field(data, "base_frame", str, where), tcp, gripper)


def _open(bag: Path) -> Any:
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore

    store = get_typestore(Stores.ROS2_HUMBLE if bag.is_dir() else Stores.ROS1_NOETIC)
    try:
        reader = AnyReader([bag], default_typestore=store)
        reader.open()
    except Exception as exc:  # rosbags raises its own error types, and struct / OS errors on a damaged file
        raise InputError(f"{bag}: not a readable ROS bag ({first_line(exc)})") from None
    return reader


def _plan_bag(bag: Path, mapping: _Mapping, calibration: dict[str, CameraCalibration],
              options: ImportOptions) -> EpisodeSource:
    reader = _open(bag)
    try:
        topics = {c.topic: c.msgcount for c in reader.connections}
        needed = [t for cam in mapping.cameras.values() for t in cam.values()]
        if mapping.tcp is not None and "topic" in mapping.tcp:
            needed.append(mapping.tcp["topic"])
        if mapping.gripper is not None:
            needed.append(mapping.gripper["topic"])
        for topic in needed:
            if topic not in topics:
                raise InputError(f"{bag}: no topic {topic} (topics: {', '.join(sorted(topics))})")
        for name, cam in mapping.cameras.items():
            if "info" not in cam and (name not in calibration or calibration[name].K is None):
                raise InputError(f"{bag}: camera {name} has no calibration (no info topic in the mapping and no K "
                                 "for it in --calibration)")
        frames = topics[next(iter(mapping.cameras.values()))["rgb"]]
    finally:
        reader.close()
    sid = f"rosbag:{bag.resolve()}"
    return EpisodeSource(sid, frames, lambda progress: (_load(bag, sid, mapping, calibration, options, progress), ()))


def _stamp(msg: Any) -> float:
    return float(msg.header.stamp.sec) + 1e-9 * float(msg.header.stamp.nanosec)


def _load(bag: Path, sid: str, mapping: _Mapping, calibration: dict[str, CameraCalibration],
          options: ImportOptions, progress) -> Episode:
    reader = _open(bag)
    streams: dict[str, list[tuple[float, Any]]] = {}
    tf_edges: dict[tuple[str, str], list[tuple[float, np.ndarray]]] = {}
    static: dict[tuple[str, str], np.ndarray] = {}
    images = {t: kind for cam in mapping.cameras.values() for kind, t in cam.items() if kind != "info"}
    wanted = set(images) | {t for cam in mapping.cameras.values() for k, t in cam.items() if k == "info"}
    wanted |= {mapping.tcp["topic"]} if mapping.tcp is not None and "topic" in mapping.tcp else set()
    wanted |= {mapping.gripper["topic"]} if mapping.gripper is not None else set()
    frame_ids: dict[str, str] = {}
    count = 0
    try:
        conns = [c for c in reader.connections if c.topic in wanted or c.topic in _TF_TOPICS]
        for conn, _time, raw in reader.messages(connections=conns):
            try:
                msg = reader.deserialize(raw, conn.msgtype)
            except Exception as exc:  # a truncated or foreign message
                raise InputError(f"{bag}: topic {conn.topic}: a message does not deserialize ({first_line(exc)})") \
                    from None
            if conn.topic in _TF_TOPICS:
                for tr in msg.transforms:
                    edge = (tr.header.frame_id.lstrip("/"), tr.child_frame_id.lstrip("/"))
                    t = _transform(tr.transform)
                    if conn.topic == "/tf_static":
                        static[edge] = t
                    else:
                        tf_edges.setdefault(edge, []).append((_stamp(tr), t))
                continue
            if conn.topic in images:
                value = _image(msg, conn.topic, images[conn.topic] == "depth", bag)
                frame_ids.setdefault(conn.topic, msg.header.frame_id.lstrip("/"))
                if conn.topic == next(iter(mapping.cameras.values()))["rgb"]:
                    count += 1
                    progress(count)
            else:
                value = msg
            streams.setdefault(conn.topic, []).append((_stamp(msg), value))
    finally:
        reader.close()
    ref_topic = next(iter(mapping.cameras.values()))["rgb"]
    ref = streams.get(ref_topic, [])
    if not ref:
        raise InputError(f"{bag}: topic {ref_topic} has no messages")
    stamps = check_timestamps(np.array([s for s, _ in ref]), f"{bag}: topic {ref_topic} header stamps")
    keep = np.ones(len(ref), bool)
    picks: dict[str, np.ndarray] = {}
    others = [t for t in images if t != ref_topic]
    others += [mapping.tcp["topic"]] if mapping.tcp is not None and "topic" in mapping.tcp else []
    others += [mapping.gripper["topic"]] if mapping.gripper is not None else []
    for topic in others:
        times = np.array([s for s, _ in streams.get(topic, [])])
        if times.size == 0:
            raise InputError(f"{bag}: topic {topic} has no messages")
        idx, ok = _nearest(times, stamps, options.tolerance)
        picks[topic] = idx
        keep &= ok
    tcp_edges = None
    if mapping.tcp is not None and "frame" in mapping.tcp:
        chain = _chain(mapping.base_frame, mapping.tcp["frame"], static, tf_edges, bag)
        tcp_edges = []
        for edge, fixed in chain:
            if fixed is not None:
                tcp_edges.append((fixed, None, None))
            else:
                times = np.array([s for s, _ in tf_edges[edge]])
                idx, ok = _nearest(times, stamps, options.tolerance)
                keep &= ok
                tcp_edges.append((None, edge, idx))
    if not keep.any():
        raise InputError(f"{bag}: no frame of {ref_topic} has every stream within --tolerance {options.tolerance} s")
    rows = np.flatnonzero(keep)
    cameras, data = [], {}
    for name, cam in mapping.cameras.items():
        rgb = np.stack([streams[cam["rgb"]][i if cam["rgb"] == ref_topic else picks[cam["rgb"]][i]][1] for i in rows])
        depth_frames = [streams[cam["depth"]][picks[cam["depth"]][i]][1] for i in rows]
        depth = np.stack([depth_to_mm(raw, scale, f"{bag}: topic {cam['depth']}") for raw, scale in depth_frames])
        check_same_size(rgb[0], depth[0], f"topic {cam['rgb']}", f"{bag}: topic {cam['depth']}")
        k = None
        if "info" in cam:
            infos = streams.get(cam["info"], [])
            if not infos:
                raise InputError(f"{bag}: topic {cam['info']} has no messages (camera {name} has no calibration)")
            info = infos[0][1]
            k = np.asarray(info.K if hasattr(info, "K") else info.k, dtype=np.float64).reshape(3, 3)
        calib = calibration.get(name, CameraCalibration(name, None, None, None, None, None))
        t_base_cam = None
        if calib.T_base_cam is None:
            frame = frame_ids[cam["rgb"]]
            chain = _chain(mapping.base_frame, frame, static, tf_edges, bag, what=f"camera {name}")
            t_base_cam = np.eye(4)
            for edge, fixed in chain:
                t_base_cam = t_base_cam @ (fixed if fixed is not None else tf_edges[edge][0][1])
        cameras.append(calib.camera(size=(rgb.shape[2], rgb.shape[1]), T_base_cam=t_base_cam, K=k,
                                    where=f"{bag}: camera {name}"))
        data[f"{name}/rgb"], data[f"{name}/depth"] = rgb, depth
    data["timestamp"] = stamps[rows]
    if mapping.tcp is not None:
        if tcp_edges is not None:
            poses = []
            for i in rows:
                t = np.eye(4)
                for fixed, edge, idx in tcp_edges:
                    t = t @ (fixed if fixed is not None else tf_edges[edge][idx[i]][1])
                poses.append(t)
            poses = np.stack(poses)
        else:
            topic = mapping.tcp["topic"]
            msgs = [streams[topic][picks[topic][i]][1] for i in rows]
            if msgs[0].header.frame_id.lstrip("/") not in ("", mapping.base_frame):
                raise InputError(f"{bag}: topic {topic} poses are in frame {msgs[0].header.frame_id!r}, not base_frame "
                                 f"{mapping.base_frame!r}")
            quats = np.array([[m.pose.orientation.x, m.pose.orientation.y, m.pose.orientation.z, m.pose.orientation.w]
                              for m in msgs])
            poses = np.tile(np.eye(4), (len(msgs), 1, 1))
            poses[:, :3, :3] = quat_rotations(quats, "xyzw", f"{bag}: topic {topic}")
            poses[:, :3, 3] = [[m.pose.position.x, m.pose.position.y, m.pose.position.z] for m in msgs]
        width = np.zeros(len(rows))
        if mapping.gripper is not None:
            g = mapping.gripper
            msgs = [streams[g["topic"]][picks[g["topic"]][i]][1] for i in rows]
            index = int(g.get("index", 0))
            if any(len(m.position) <= index for m in msgs):
                raise InputError(f"{bag}: topic {g['topic']}: position has no index {index}")
            width = np.array([m.position[index] for m in msgs]) * float(g.get("scale", 1.0))
        state = pose_state(poses[:, :3, 3], poses[:, :3, :3], width)
        data["state"], data["action"] = state, next_actions(state)
    return Episode(cameras=cameras, frames=data, objects=list(options.objects),
                   source={"format": "rosbag", "path": str(bag.resolve()), "id": sid,
                           "dropped": int(len(ref) - len(rows))})


def _nearest(times: np.ndarray, at: np.ndarray, tolerance: float) -> tuple[np.ndarray, np.ndarray]:
    """Index of the nearest of ``times`` (sorted here) to each of ``at``, and whether it is within ``tolerance``."""
    order = np.argsort(times, kind="stable")
    sorted_t = times[order]
    pos = np.clip(np.searchsorted(sorted_t, at), 1, max(len(sorted_t) - 1, 1))
    left = np.clip(pos - 1, 0, len(sorted_t) - 1)
    right = np.clip(pos, 0, len(sorted_t) - 1)
    pick = np.where(np.abs(sorted_t[left] - at) <= np.abs(sorted_t[right] - at), left, right)
    return order[pick], np.abs(sorted_t[pick] - at) <= tolerance


def _transform(tr: Any) -> np.ndarray:
    q = np.array([[tr.rotation.x, tr.rotation.y, tr.rotation.z, tr.rotation.w]])
    t = np.eye(4)
    t[:3, :3] = quat_rotations(q, "xyzw", "tf")[0]
    t[:3, 3] = [tr.translation.x, tr.translation.y, tr.translation.z]
    return t


def _chain(base: str, frame: str, static: dict, dynamic: dict, bag: Path,
           what: str = "the TCP") -> list[tuple[tuple[str, str], np.ndarray | None]]:
    """The TF edges from ``base`` down to ``frame`` (parent, child), each with its static transform or None."""
    parent = {child: (p, (p, child)) for (p, child) in [*static, *dynamic]}
    path = []
    node = frame
    while node != base:
        if node not in parent or len(path) > 64:
            raise InputError(f"{bag}: {what}: no TF path from {base!r} to frame {frame!r} in /tf or /tf_static "
                             "(give T_base_cam in --calibration)" if what != "the TCP" else
                             f"{bag}: no TF path from {base!r} to the TCP frame {frame!r} in /tf or /tf_static")
        p, edge = parent[node]
        path.append((edge, check_rigid(static[edge], f"{bag}: /tf_static {edge}") if edge in static else None))
        node = p
    return path[::-1]


def _image(msg: Any, topic: str, depth: bool, bag: Path) -> Any:
    """A colour image (H, W, 3) uint8, or a depth ``(raw (H, W), units per metre)``."""
    where = f"{bag}: topic {topic}"
    data = np.frombuffer(bytes(msg.data), np.uint8)
    if hasattr(msg, "encoding"):
        enc = msg.encoding
        h, w = int(msg.height), int(msg.width)
        if depth:
            if enc not in _DEPTH_SCALE:
                raise InputError(f"{where}: depth in unknown units (encoding {enc!r}; expected "
                                 f"{', '.join(_DEPTH_SCALE)})")
            dtype = np.dtype(np.float32 if enc == "32FC1" else np.uint16).newbyteorder(">" if msg.is_bigendian else "<")
            row = w * dtype.itemsize
            if int(msg.step) < row or data.size < int(msg.step) * h:
                raise InputError(f"{where}: image data is {data.size} bytes, {h} rows of step {msg.step} expected")
            raw = data[: int(msg.step) * h].reshape(h, int(msg.step))[:, :row].copy().view(dtype).reshape(h, w)
            return raw.astype(raw.dtype.newbyteorder("=")), _DEPTH_SCALE[enc]
        channels = {"rgb8": 3, "bgr8": 3, "rgba8": 4, "bgra8": 4, "mono8": 1}.get(enc)
        if channels is None:
            raise InputError(f"{where}: colour encoding {enc!r} is not supported (rgb8, bgr8, rgba8, bgra8, mono8)")
        if int(msg.step) < w * channels or data.size < int(msg.step) * h:
            raise InputError(f"{where}: image data is {data.size} bytes, {h} rows of step {msg.step} expected")
        img = data[: int(msg.step) * h].reshape(h, int(msg.step))[:, : w * channels].reshape(h, w, channels)
        if enc in ("bgr8", "bgra8"):
            img = img[..., [2, 1, 0]]
        elif enc == "mono8":
            img = np.repeat(img, 3, axis=2)
        return np.ascontiguousarray(img[..., :3])
    fmt = str(msg.format)
    if depth:
        payload = data[12:] if "compressedDepth" in fmt else data  # image_transport's 12-byte depth header
        raw = cv2.imdecode(payload, cv2.IMREAD_UNCHANGED)
        if raw is None or raw.ndim != 2 or raw.dtype != np.uint16:
            raise InputError(f"{where}: compressed depth is not a 16-bit single-channel image (format {fmt!r})")
        return raw, 1000.0
    return decode_rgb(data.tobytes(), where)
