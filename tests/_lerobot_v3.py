"""A LeRobot v3 dataset writer for the import tests (pyarrow + PyAV), following lerobot's own layout.

The ``lerobot`` package cannot be installed beside this project's torch (every release pins
torch < 2.13), so this writes what its ``LeRobotDataset`` writes, read off lerobot main
(``dataset_metadata.py``, ``dataset_writer.py``, ``video_utils.py``, ``depth_utils.py``):
``meta/info.json``, ``meta/episodes/chunk-000/file-000.parquet``, ``data/chunk-000/file-000.parquet``
and for video features ``videos/<key>/chunk-000/file-000.mp4`` with the episodes one after
another; depth as lerobot's 12-bit log-quantised ``gray12le`` HEVC video (lossless x265 here,
so the only loss is the quantiser's) or as 16-bit PNG images.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import cv2
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

DEPTH = {"depth_min": 0.01, "depth_max": 10.0, "shift": 3.5, "use_log": True}


def quantize(depth_mm: np.ndarray) -> np.ndarray:
    """lerobot's ``quantize_depth`` (log, 12 bit) of uint16 millimetres."""
    d = depth_mm.astype(np.float32)
    mn, mx, sh = DEPTH["depth_min"] * 1000, DEPTH["depth_max"] * 1000, DEPTH["shift"] * 1000
    lo, hi = math.log(mn + sh), math.log(mx + sh)
    norm = (np.log(d + sh) - lo) / (hi - lo)
    return np.rint(norm * 4095).clip(0, 4095).astype(np.uint16)


def _video(path: Path, frames: list[np.ndarray], fps: int, depth: bool) -> None:
    import av

    path.parent.mkdir(parents=True, exist_ok=True)
    with av.open(str(path), "w") as c:
        s = c.add_stream("libx265" if depth else "libx264", rate=fps)
        s.height, s.width = frames[0].shape[:2]
        s.pix_fmt = "gray12le" if depth else "yuv444p"
        s.options = {"x265-params": "lossless=1:log-level=none"} if depth else {"qp": "0"}
        for i, f in enumerate(frames):
            vf = av.VideoFrame.from_ndarray(quantize(f), format="gray12le") if depth else \
                av.VideoFrame.from_ndarray(f, format="rgb24")
            vf.pts = i
            for p in s.encode(vf):
                c.mux(p)
        for p in s.encode():
            c.mux(p)


def write_dataset(root: Path, episodes: list[dict], fps: int = 10, video: bool = True) -> Path:
    """``episodes``: dicts of ``rgb`` (T, H, W, 3) uint8, ``depth`` (T, H, W) uint16 mm, ``state`` /
    ``action`` (T, n) float32. Camera features ``observation.images.front`` and ``observation.depth.front``."""
    h, w = episodes[0]["rgb"].shape[1:3]
    n = episodes[0]["state"].shape[1]
    vis = "video" if video else "image"
    features = {
        "observation.images.front": {"dtype": vis, "shape": [h, w, 3], "names": ["height", "width", "channels"]},
        "observation.depth.front": {"dtype": vis, "shape": [h, w, 1], "names": ["height", "width", "channels"],
                                    "info": {"is_depth_map": True, **{f"video.{k}": v for k, v in DEPTH.items()}}},
        "observation.state": {"dtype": "float32", "shape": [n], "names": None},
        "action": {"dtype": "float32", "shape": [n], "names": None},
        "timestamp": {"dtype": "float32", "shape": [1], "names": None},
        "frame_index": {"dtype": "int64", "shape": [1], "names": None},
        "episode_index": {"dtype": "int64", "shape": [1], "names": None},
        "index": {"dtype": "int64", "shape": [1], "names": None},
        "task_index": {"dtype": "int64", "shape": [1], "names": None},
    }
    info = {"codebase_version": "v3.0", "robot_type": "kdil_sim", "fps": fps, "total_episodes": len(episodes),
            "total_frames": sum(len(e["state"]) for e in episodes), "chunks_size": 1000,
            "data_path": "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet",
            "video_path": "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4" if video else None,
            "features": features}
    (root / "meta").mkdir(parents=True, exist_ok=True)
    (root / "meta" / "info.json").write_text(json.dumps(info, indent=2))
    rows: dict[str, list] = {k: [] for k in ("observation.state", "action", "timestamp", "frame_index",
                                             "episode_index", "index", "task_index")}
    if not video:
        rows["observation.images.front"], rows["observation.depth.front"] = [], []
    ep_rows, index, t0 = [], 0, 0.0
    for e, ep in enumerate(episodes):
        T = len(ep["state"])
        for t in range(T):
            rows["observation.state"].append(ep["state"][t].tolist())
            rows["action"].append(ep["action"][t].tolist())
            rows["timestamp"].append(t / fps)
            rows["frame_index"].append(t)
            rows["episode_index"].append(e)
            rows["index"].append(index + t)
            rows["task_index"].append(0)
            if not video:
                rows["observation.images.front"].append(
                    {"bytes": cv2.imencode(".png", ep["rgb"][t][..., ::-1])[1].tobytes(), "path": f"frame-{t:06d}.png"})
                rows["observation.depth.front"].append(
                    {"bytes": cv2.imencode(".png", ep["depth"][t])[1].tobytes(), "path": f"frame-{t:06d}.png"})
        row = {"episode_index": e, "tasks": ["task"], "length": T, "data/chunk_index": 0, "data/file_index": 0,
               "dataset_from_index": index, "dataset_to_index": index + T,
               "meta/episodes/chunk_index": 0, "meta/episodes/file_index": 0}
        if video:
            for key in ("observation.images.front", "observation.depth.front"):
                row.update({f"videos/{key}/chunk_index": 0, f"videos/{key}/file_index": 0,
                            f"videos/{key}/from_timestamp": t0, f"videos/{key}/to_timestamp": t0 + T / fps})
        ep_rows.append(row)
        index += T
        t0 += T / fps
    if video:
        _video(root / "videos/observation.images.front/chunk-000/file-000.mp4",
               [f for ep in episodes for f in ep["rgb"]], fps, depth=False)
        _video(root / "videos/observation.depth.front/chunk-000/file-000.mp4",
               [f for ep in episodes for f in ep["depth"]], fps, depth=True)
    (root / "data/chunk-000").mkdir(parents=True, exist_ok=True)
    pq.write_table(pa.table(rows), root / "data/chunk-000/file-000.parquet")
    (root / "meta/episodes/chunk-000").mkdir(parents=True, exist_ok=True)
    pq.write_table(pa.Table.from_pylist(ep_rows), root / "meta/episodes/chunk-000/file-000.parquet")
    pq.write_table(pa.table({"task_index": [0], "task": ["task"]}), root / "meta/tasks.parquet")
    return root
