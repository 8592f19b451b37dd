"""``lerobot``: a LeRobot v3 dataset folder (parquet + videos), read with pyarrow and PyAV.

Not through the ``lerobot`` package: every release of it pins torch below the 2.13 this
project runs on (and needs torchvision), so it cannot be installed beside it; the v3 layout
below is read directly, as lerobot's own ``dataset_metadata.py`` / ``video_utils.py`` /
``depth_utils.py`` write it::

    <source>/meta/info.json                       codebase_version "v3.x", fps, features, data_path, video_path
    <source>/meta/episodes/chunk-*/file-*.parquet one row per episode: episode_index, length,
                                                  data/chunk_index, data/file_index, dataset_from_index,
                                                  videos/<key>/{chunk_index,file_index,from_timestamp,to_timestamp}
    <source>/data/chunk-*/file-*.parquet          one row per frame: episode_index, frame_index, timestamp,
                                                  observation.state, action, image features (PNG / TIFF bytes)
    <source>/videos/<key>/chunk-*/file-*.mp4      video features, episodes one after another in time

Depth: a feature flagged ``is_depth_map`` (in its ``info``, or the older ``video.is_depth_map``).
A depth *video* holds 12-bit codes (``gray12le``, HEVC Main 12 by default) of lerobot's
quantiser, logarithmic by default: ``d = exp(log(min + shift) + q (log(max + shift) -
log(min + shift)) / 4095) - shift`` metres, with ``video.depth_min``, ``video.depth_max``,
``video.shift``, ``video.use_log`` from the feature's info (lerobot's defaults 0.01, 10, 3.5,
log); code 0 (at or below ``depth_min``: no return) is stored as 0, invalid. A depth
*image* is a lossless PNG / TIFF: uint16 millimetres, or float metres.

The mapping YAML (``--mapping``; without one: the dataset's only colour and depth features
make camera ``camera``, and ``observation.state`` / ``action`` are used when they have 10
values in this project's layout)::

    cameras:
      front: {rgb: observation.images.front, depth: observation.depth.front}
    state:                                # optional: no state / action without it
      key: observation.state
      layout: pos_quat_gripper            # tcp_pos_rot6d_gripper (10) | pos_quat_gripper (8) | pos_quat (7)
      indices: [0, 1, 2, 3, 4, 5, 6, 7]   # the key's columns in the layout's order (default 0..n-1)
      quat: xyzw                          # or wxyz (default xyzw, or --quat)
      gripper_scale: 1.0                  # metres per unit (or --gripper-scale)
    action: {key: action, layout: pos_quat_gripper}   # optional: default the next frame's state

LeRobot datasets carry no camera calibration: ``--calibration`` gives every camera's K and
``T_base_cam``. An episode is decoded whole before it is written (one batch).
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from kdil_studio.data.episode import Episode
from kdil_studio.data.importers import ImportOptions
from kdil_studio.data.importers.calibration import load_calibration
from kdil_studio.data.importers.frames import (check_same_size, check_timestamps, decode_rgb, depth_to_mm,
                                               next_actions, pose_state, quat_rotations)
from kdil_studio.data.importers.mapping import field, load_mapping
from kdil_studio.data.importers.writer import EpisodeSource
from kdil_studio.errors import InputError, first_line

LAYOUTS = {"tcp_pos_rot6d_gripper": 10, "pos_quat_gripper": 8, "pos_quat": 7}
"""Robot vector layouts a mapping can name, with their number of values."""
DEPTH_QMAX = 4095
"""Largest code of lerobot's 12-bit depth quantiser."""
DEPTH_DEFAULTS = {"depth_min": 0.01, "depth_max": 10.0, "shift": 3.5, "use_log": True}
"""lerobot's quantiser defaults (``lerobot/configs/video.py``), metres."""
_FIELDS = {"cameras", "state", "action"}


def plan(source: Path, options: ImportOptions) -> list[EpisodeSource]:
    """One :class:`EpisodeSource` per episode of the dataset at ``source`` (module docstring)."""
    import pyarrow.parquet as pq

    info = _read_json(source / "meta" / "info.json")
    version = str(info.get("codebase_version", ""))
    if not version.startswith("v3"):
        raise InputError(f"{source / 'meta/info.json'}: codebase_version {version!r} is not v3 (convert older "
                         "datasets with lerobot's convert_dataset_v21_to_v30)")
    features = info.get("features")
    fps = info.get("fps")
    if not isinstance(features, dict) or isinstance(fps, bool) or not isinstance(fps, (int, float)) or fps <= 0:
        raise InputError(f"{source / 'meta/info.json'}: features (an object) and fps (> 0) are required")
    mapping = load_mapping(options.mapping, _FIELDS) if options.mapping is not None else {}
    where = f"mapping {options.mapping}" if options.mapping is not None else "the dataset"
    cameras = _cameras(mapping, features, options.cameras, where)
    state = _vector_spec(mapping.get("state"), "observation.state", features, options, f"{where}: state")
    action = _vector_spec(mapping.get("action"), "action", features, options, f"{where}: action")
    if options.calibration is None:
        raise InputError(f"{source}: a LeRobot dataset carries no camera calibration; give --calibration FILE with "
                         f"K and T_base_cam for {', '.join(cameras)}")
    calibration = load_calibration(options.calibration)
    for name in cameras:
        if name not in calibration:
            raise InputError(f"{options.calibration}: camera {name} has no calibration "
                             f"(cameras: {', '.join(calibration)})")
    rows = []
    for f in sorted((source / "meta" / "episodes").glob("chunk-*/file-*.parquet")):
        try:
            rows += pq.read_table(f).to_pylist()
        except Exception as exc:  # pyarrow raises ArrowInvalid / OSError on a damaged file
            raise InputError(f"{f}: not a readable parquet file ({first_line(exc)})") from None
    if not rows:
        raise InputError(f"{source / 'meta/episodes'}: no episode metadata (chunk-*/file-*.parquet)")
    out = []
    for row in sorted(rows, key=lambda r: r.get("episode_index", -1)):
        for key in ("episode_index", "length", "data/chunk_index", "data/file_index"):
            if not isinstance(row.get(key), int):
                raise InputError(f"{source / 'meta/episodes'}: episode row lacks {key!r}")
        sid = f"lerobot:{source.resolve()}#{row['episode_index']}"
        out.append(EpisodeSource(sid, int(row["length"]), lambda progress, row=row, sid=sid: (_load(
            source, info, float(fps), row, cameras, state, action, calibration, options, sid, progress), ())))
    return out


def _read_json(path: Path) -> dict:
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise InputError(f"{path}: missing (not a LeRobot dataset folder)") from None
    except (ValueError, UnicodeDecodeError) as exc:
        raise InputError(f"{path}: not valid JSON ({first_line(exc)})") from None
    if not isinstance(data, dict):
        raise InputError(f"{path}: expected a JSON object")
    return data


def _is_depth(feature: dict) -> bool:
    info = feature.get("info") or {}
    video_info = feature.get("video_info") or {}
    return bool(info.get("is_depth_map") or info.get("video.is_depth_map") or video_info.get("video.is_depth_map"))


def _cameras(mapping: dict, features: dict, only: tuple[str, ...], where: str) -> dict[str, dict[str, str]]:
    visual = {k: f for k, f in features.items() if isinstance(f, dict) and f.get("dtype") in ("video", "image")}
    if "cameras" in mapping:
        cams = field(mapping, "cameras", dict, where)
        out = {}
        for name, entry in cams.items():
            if not isinstance(entry, dict):
                raise InputError(f"{where}: cameras.{name}: expected rgb and depth feature keys")
            out[str(name)] = {k: field(entry, k, str, f"{where}: cameras.{name}") for k in ("rgb", "depth")}
    else:
        rgb = [k for k, f in visual.items() if not _is_depth(f)]
        depth = [k for k, f in visual.items() if _is_depth(f)]
        if len(rgb) != 1 or len(depth) != 1:
            raise InputError(f"{where}: {len(rgb)} colour and {len(depth)} depth features (is_depth_map); give "
                             "--mapping naming each camera's rgb and depth keys")
        out = {"camera": {"rgb": rgb[0], "depth": depth[0]}}
    for name, keys in out.items():
        for kind, key in keys.items():
            if key not in visual:
                raise InputError(f"{where}: camera {name}: feature {key!r} is not a video or image feature of the "
                                 f"dataset (features: {', '.join(visual)})")
            if (kind == "depth") != _is_depth(visual[key]):
                raise InputError(f"{where}: camera {name}: feature {key!r} is "
                                 f"{'not ' if kind == 'depth' else ''}a depth map (is_depth_map)")
    if only:
        missing = [c for c in only if c not in out]
        if missing:
            raise InputError(f"{where}: no camera {missing[0]} (cameras: {', '.join(out)})")
        out = {c: out[c] for c in only}
    return out


def _vector_spec(spec: Any, default_key: str, features: dict, options: ImportOptions, where: str) -> dict | None:
    """The checked ``state`` / ``action`` entry of the mapping (None: the dataset has no such vector)."""
    if spec is None:
        feature = features.get(default_key)
        if feature is None:
            return None
        n = int(np.prod(feature.get("shape", [0])))
        if n != LAYOUTS["tcp_pos_rot6d_gripper"]:
            raise InputError(f"{where}: {default_key} has {n} values; give --mapping with its layout "
                             f"({', '.join(LAYOUTS)}) and indices")
        spec = {"key": default_key, "layout": "tcp_pos_rot6d_gripper"}
    if not isinstance(spec, dict):
        raise InputError(f"{where}: expected key, layout, indices")
    key = field(spec, "key", str, where)
    layout = field(spec, "layout", str, where)
    if layout not in LAYOUTS:
        raise InputError(f"{where}.layout: {layout!r} is not one of {', '.join(LAYOUTS)}")
    if key not in features:
        raise InputError(f"{where}.key: {key!r} is not a feature of the dataset")
    n = int(np.prod(features[key].get("shape", [0])))
    indices = field(spec, "indices", list, where, list(range(LAYOUTS[layout])))
    if len(indices) != LAYOUTS[layout] or not all(isinstance(i, int) and 0 <= i < n for i in indices):
        raise InputError(f"{where}.indices: layout {layout} needs {LAYOUTS[layout]} column indices of {key} "
                         f"(0..{n - 1}), got {indices!r}")
    quat = field(spec, "quat", str, where, options.quat or "xyzw")
    scale = field(spec, "gripper_scale", (int, float), where,
                  options.gripper_scale if options.gripper_scale is not None else 1.0)
    return {"key": key, "layout": layout, "indices": indices, "quat": quat, "gripper_scale": float(scale)}


def _robot(values: np.ndarray, spec: dict, where: str) -> np.ndarray:
    """(T, 10) float32 robot vectors of (T, n) recorded values under ``spec``."""
    v = np.asarray(values, dtype=np.float64)[:, spec["indices"]]
    if not np.all(np.isfinite(v)):
        raise InputError(f"{where}: {spec['key']} has values that are not finite")
    if spec["layout"] == "tcp_pos_rot6d_gripper":  # this project's layout: taken as recorded
        out = v.astype(np.float32)
        out[:, 9] *= spec["gripper_scale"]
        return out
    else:
        rot = quat_rotations(v[:, 3:7], spec["quat"], f"{where}: {spec['key']}")
        grip = v[:, 7] if spec["layout"] == "pos_quat_gripper" else np.zeros(len(v))
    return pose_state(v[:, :3], rot, grip * spec["gripper_scale"])


def _load(source: Path, info: dict, fps: float, row: dict, cameras: dict, state: dict | None,
          action: dict | None, calibration: dict, options: ImportOptions, sid: str, progress) -> Episode:
    import pyarrow.parquet as pq

    ep = row["episode_index"]
    data_path = source / str(info.get("data_path", "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet")
                             ).format(chunk_index=row["data/chunk_index"], file_index=row["data/file_index"])
    try:
        table = pq.read_table(data_path, filters=[("episode_index", "=", ep)])
    except FileNotFoundError:
        raise InputError(f"{data_path}: missing (episode {ep}'s frames)") from None
    except Exception as exc:  # ArrowInvalid on a truncated file
        raise InputError(f"{data_path}: not a readable parquet file ({first_line(exc)})") from None
    length = int(row["length"])
    if table.num_rows != length:
        raise InputError(f"{data_path}: episode {ep} has {table.num_rows} frames, its metadata says {length}")
    columns = table.column_names
    order = np.argsort(np.asarray(table.column("frame_index"))) if "frame_index" in columns else np.arange(length)
    if "timestamp" not in columns:
        raise InputError(f"{data_path}: no timestamp column")
    stamps = check_timestamps(np.asarray(table.column("timestamp"), dtype=np.float64)[order],
                              f"{data_path}: episode {ep} timestamps")
    frames: dict[str, np.ndarray] = {"timestamp": stamps}
    done = 0
    kdil_cameras = []
    for name, keys in cameras.items():
        images = {}
        for kind, key in keys.items():
            feature = info["features"][key]
            if feature["dtype"] == "image":
                if key not in columns:
                    raise InputError(f"{data_path}: no column {key!r}")
                cells = table.column(key).to_pylist()
                images[kind] = [_decode_cell(cells[i], kind, f"{data_path}: {key}, frame {i}") for i in order]
            else:
                images[kind] = _decode_video(source, info, row, key, feature, kind, length, fps)
            done += length // 2
            progress(min(done, length))
        rgb = np.stack(images["rgb"])
        depth = np.stack(images["depth"])
        check_same_size(rgb[0], depth[0], keys["rgb"], f"{source}: {keys['depth']}")
        kdil_cameras.append(calibration[name].camera(size=(rgb.shape[2], rgb.shape[1]), where=str(options.calibration)))
        frames[f"{name}/rgb"], frames[f"{name}/depth"] = rgb, depth
    if state is not None:
        frames["state"] = _robot(np.stack(table.column(state["key"]).to_numpy(zero_copy_only=False))[order],
                                 state, str(data_path))
        frames["action"] = (next_actions(frames["state"]) if action is None else _robot(
            np.stack(table.column(action["key"]).to_numpy(zero_copy_only=False))[order], action, str(data_path)))
    return Episode(cameras=kdil_cameras, frames=frames, objects=list(options.objects),
                   source={"format": "lerobot", "path": str(source.resolve()), "id": sid, "episode": ep})


def _decode_cell(cell: Any, kind: str, where: str) -> np.ndarray:
    """An image feature's cell (``{"bytes", "path"}``) decoded: colour (H, W, 3) uint8 or depth uint16 mm."""
    data = cell.get("bytes") if isinstance(cell, dict) else None
    if not data:
        raise InputError(f"{where}: no image bytes")
    if kind == "rgb":
        return decode_rgb(data, where)
    raw = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
    if raw is None or raw.ndim != 2:
        raise InputError(f"{where}: not a single-channel depth image")
    if raw.dtype == np.uint16:
        return depth_to_mm(raw, 1000.0, where)
    if np.issubdtype(raw.dtype, np.floating):
        return depth_to_mm(raw, 1.0, where)
    raise InputError(f"{where}: depth in unknown units ({raw.dtype}; lerobot writes uint16 mm or float metres)")


def dequantize_depth(codes: np.ndarray, depth_min: float, depth_max: float, shift: float, use_log: bool) -> np.ndarray:
    """uint16 millimetres of lerobot's 12-bit depth codes (module docstring); code 0 → 0 (invalid)."""
    q = np.asarray(codes, dtype=np.float64)
    if use_log:
        lo, hi = math.log(depth_min + shift), math.log(depth_max + shift)
        metres = np.exp(lo + q * (hi - lo) / DEPTH_QMAX) - shift
    else:
        metres = depth_min + q * (depth_max - depth_min) / DEPTH_QMAX
    mm = np.clip(np.rint(np.clip(metres, depth_min, depth_max) * 1000.0), 0, 65535)
    mm[q <= 0] = 0
    return mm.astype(np.uint16)


def _decode_video(source: Path, info: dict, row: dict, key: str, feature: dict, kind: str, length: int,
                  fps: float) -> list[np.ndarray]:
    import av

    try:
        chunk, file = row[f"videos/{key}/chunk_index"], row[f"videos/{key}/file_index"]
        start = float(row.get(f"videos/{key}/from_timestamp") or 0.0)
    except KeyError as exc:
        raise InputError(f"{source / 'meta/episodes'}: episode {row['episode_index']} lacks {exc.args[0]!r}") from None
    path = source / str(info.get("video_path", "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4")
                        ).format(video_key=key, chunk_index=chunk, file_index=file)
    finfo = {**(feature.get("info") or {}), **(feature.get("video_info") or {})}
    params = {k: finfo.get(f"video.{k}", v) for k, v in DEPTH_DEFAULTS.items()}
    out: list[np.ndarray | None] = [None] * length
    try:
        with av.open(str(path)) as container:
            stream = container.streams.video[0]
            container.seek(max(0, int((start - 1.0) / stream.time_base)) if start > 1.0 else 0, stream=stream)
            for frame in container.decode(stream):
                i = round((float(frame.pts * stream.time_base) - start) * fps)
                if i < 0:
                    continue
                if i >= length:
                    break
                if kind == "rgb":
                    out[i] = frame.to_ndarray(format="rgb24")
                else:
                    codes = frame.to_ndarray(format="gray12le") if frame.format.name == "gray12le" else \
                        frame.reformat(format="gray16le").to_ndarray() >> 4
                    out[i] = dequantize_depth(codes, float(params["depth_min"]), float(params["depth_max"]),
                                              float(params["shift"]), bool(params["use_log"]))
    except FileNotFoundError:
        raise InputError(f"{path}: missing (video of {key})") from None
    except av.error.FFmpegError as exc:
        raise InputError(f"{path}: not a readable video ({first_line(exc)})") from None
    missing = [i for i, f in enumerate(out) if f is None]
    if missing:
        raise InputError(f"{path}: episode {row['episode_index']} frame {missing[0]} of {key} is not in the video "
                         f"(truncated?)")
    if kind == "depth" and not any(np.any(f) for f in out):
        raise InputError(f"{path}: depth is all zero (no valid pixel)")
    return out
