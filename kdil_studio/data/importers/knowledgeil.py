"""``knowledgeil``: the real-robot layout of the paper's own code (RH20T style).

::

    <root>/<split>/<demo>/
      cam_<serial>/color/<frame>.png     RGB, 8-bit
      cam_<serial>/depth/<frame>.png     uint16 depth, millimetres
      tcp/<frame>.npy                    TCP: xyz (m, base frame) + quaternion (--quat; default wxyz,
                                         the order of that code's xyz_rot_transform: pytorch3d's)
      gripper_command/<frame>.npy        gripper width command (x --gripper-scale = metres)
      metadata.json                      "finish_time": frames after it are dropped
      timestamp.txt                      first line: the calibration id
    <root>/calib/<id>/cam_<serial>_intr.npy      3x3 intrinsics
    <root>/calib/<id>/cam_<serial>_to_base.npy   4x4 camera -> base

``source`` is the root, a split or one demo. ``<frame>`` is the frame's time in
milliseconds; every stream of a demo has the same frames (those of the first camera's
``color/``). The action of a frame is the next frame's state (the last repeats).
Each demo keeps its own calibration (per-episode cameras).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from kdil_studio.data.episode import Episode
from kdil_studio.data.importers import ImportOptions
from kdil_studio.data.importers.calibration import check_rigid, load_calibration
from kdil_studio.data.importers.frames import (BATCH_FRAMES, check_same_size, check_timestamps, depth_to_mm,
                                               load_all, next_actions, pose_state, prefetched, quat_rotations,
                                               read_depth_raw, read_rgb)
from kdil_studio.data.importers.writer import EpisodeSource
from kdil_studio.errors import InputError
from kdil_studio.geometry.camera import Camera

DEFAULT_QUAT = "wxyz"
"""The quaternion order of that code's ``xyz_rot_transform`` (pytorch3d's ``quaternion_to_matrix``: real part first)."""
DEFAULT_GRIPPER_SCALE = 0.095 / 1000.0
"""Metres per gripper command unit: RISE's ``decode_gripper_width`` (``w / 1000 * 0.095``), which that code copies."""
_MM_PER_M = 1000.0


def plan(source: Path, options: ImportOptions) -> list[EpisodeSource]:
    """One :class:`EpisodeSource` per demo under ``source`` (module docstring)."""
    demos = _demos(source)
    root = next((p for p in (source, source.parent, source.parent.parent) if (p / "calib").is_dir()), None)
    if root is None:
        raise InputError(f"{source}: no calib/ folder in it or above it (<root>/calib/<id>/cam_<serial>_intr.npy)")
    extra = load_calibration(options.calibration) if options.calibration is not None else {}
    return [_plan_demo(d, root, extra, options) for d in demos]


def _is_demo(p: Path) -> bool:
    return (p / "tcp").is_dir() or (p / "timestamp.txt").is_file() or any(p.glob("cam_*"))


def _demos(source: Path) -> list[Path]:
    if _is_demo(source):
        return [source]
    found = sorted(p for p in source.iterdir() if p.is_dir() and _is_demo(p))
    if not found:  # the root: demos one level further down, under the splits
        found = sorted(d for split in source.iterdir() if split.is_dir() and split.name != "calib"
                       for d in split.iterdir() if d.is_dir() and _is_demo(d))
    if not found:
        raise InputError(f"{source}: no demos (a demo folder holds cam_<serial>/, tcp/, metadata.json, timestamp.txt)")
    return found


def _plan_demo(demo: Path, root: Path, extra: dict, options: ImportOptions) -> EpisodeSource:
    quat = options.quat or DEFAULT_QUAT
    scale = options.gripper_scale if options.gripper_scale is not None else DEFAULT_GRIPPER_SCALE
    cams = sorted(p.name for p in demo.glob("cam_*") if p.is_dir())
    names = list(options.cameras) or cams
    unknown = [c for c in names if c not in cams]
    if not cams or unknown:
        raise InputError(f"{demo}: no camera folder {unknown[0] if unknown else 'cam_<serial>'} "
                         f"(cameras: {', '.join(cams) or 'none'})")
    stamp_file = demo / "timestamp.txt"
    try:
        calib_id = stamp_file.read_text(encoding="utf-8").splitlines()[0].strip()
    except FileNotFoundError:
        raise InputError(f"{stamp_file}: missing (its first line names the calibration)") from None
    except (IndexError, UnicodeDecodeError):
        raise InputError(f"{stamp_file}: empty or not text (its first line names the calibration)") from None
    meta_file = demo / "metadata.json"
    try:
        finish = json.loads(meta_file.read_text(encoding="utf-8")).get("finish_time")
    except FileNotFoundError:
        finish = None
    except (ValueError, UnicodeDecodeError, AttributeError) as exc:
        raise InputError(f"{meta_file}: not a JSON object ({exc})") from None
    if finish is not None and (isinstance(finish, bool) or not isinstance(finish, (int, float))):
        raise InputError(f"{meta_file}: finish_time must be a number (milliseconds), got {finish!r}")
    color = demo / names[0] / "color"
    frames = sorted((p.stem for p in color.glob("*.png")), key=lambda s: (_ms(s, color), s))
    if finish is not None:
        frames = [f for f in frames if _ms(f, color) <= finish]
    if not frames:
        raise InputError(f"{color}: no frames" + (f" up to finish_time {finish}" if finish is not None else ""))
    stamps = check_timestamps(np.array([_ms(f, color) for f in frames]) / _MM_PER_M, f"{color}: frame names")
    for f in frames:
        for cam in names:
            for kind in ("color", "depth"):
                if not (demo / cam / kind / f"{f}.png").is_file():
                    what = "missing depth" if kind == "depth" else "missing colour"
                    raise InputError(f"{demo / cam / kind / (f + '.png')}: {what} for frame {f}")
        for stream in ("tcp", "gripper_command"):
            if not (demo / stream / f"{f}.npy").is_file():
                raise InputError(f"{demo / stream / (f + '.npy')}: missing (frame {f})")
    calib_dir = root / "calib" / calib_id
    size_of = {cam: read_rgb(demo / cam / "color" / f"{frames[0]}.png").shape[1::-1] for cam in names}
    cameras = [_camera(cam, calib_dir, size_of[cam], extra) for cam in names]
    sid = f"knowledgeil:{demo.resolve()}"

    def load(progress) -> tuple[Episode, object]:
        tcp = np.stack([_vector(demo / "tcp" / f"{f}.npy", 7)[:7] for f in frames])
        grip = np.array([_vector(demo / "gripper_command" / f"{f}.npy", 1)[0] for f in frames])
        state = pose_state(tcp[:, :3], quat_rotations(tcp[:, 3:7], quat, f"{demo / 'tcp'}"), grip * scale)
        action = next_actions(state)

        def read(f: str) -> list:
            out = []
            for cam in cameras:
                rgb_path, depth_path = demo / cam.name / "color" / f"{f}.png", demo / cam.name / "depth" / f"{f}.png"
                rgb = read_rgb(rgb_path)
                depth = depth_to_mm(read_depth_raw(depth_path), _MM_PER_M, str(depth_path))
                check_same_size(rgb, depth, str(rgb_path), str(depth_path))
                if rgb.shape[:2] != (cam.height, cam.width):
                    raise InputError(f"{rgb_path}: frame is {rgb.shape[1]}x{rgb.shape[0]}, camera {cam.name} is "
                                     f"{cam.width}x{cam.height}")
                out += [rgb, depth]
            return out

        def batches():
            for i in range(0, len(frames), BATCH_FRAMES):
                rows = load_all(frames[i:i + BATCH_FRAMES], read, lambda n, i=i: progress(i + n),
                                workers=options.workers)
                part = slice(i, i + BATCH_FRAMES)
                data = {"state": state[part], "action": action[part], "timestamp": stamps[part]}
                for j, cam in enumerate(cameras):
                    data[f"{cam.name}/rgb"] = np.stack([r[2 * j] for r in rows])
                    data[f"{cam.name}/depth"] = np.stack([r[2 * j + 1] for r in rows])
                yield data

        rest = prefetched(batches())
        return Episode(cameras=cameras, frames=next(rest), objects=list(options.objects),
                       source={"format": "knowledgeil", "path": str(demo.resolve()), "id": sid,
                               "calibration": calib_id}), rest

    return EpisodeSource(sid, len(frames), load)


def _ms(stem: str, folder: Path) -> float:
    try:
        return float(stem)
    except ValueError:
        raise InputError(f"{folder / (stem + '.png')}: frame names must be times in milliseconds") from None


def _vector(path: Path, n: int) -> np.ndarray:
    try:
        v = np.asarray(np.load(path, allow_pickle=False), dtype=np.float64).reshape(-1)
    except (ValueError, OSError, EOFError) as exc:
        raise InputError(f"{path}: not a readable .npy ({exc})") from None
    if v.size < n or not np.all(np.isfinite(v[:n])):
        raise InputError(f"{path}: expected at least {n} finite numbers, got {v.size}")
    return v


def _camera(name: str, calib_dir: Path, size: tuple[int, int], extra: dict) -> Camera:
    intr, to_base = calib_dir / f"{name}_intr.npy", calib_dir / f"{name}_to_base.npy"
    if intr.is_file() and to_base.is_file():
        try:
            k, t = np.load(intr, allow_pickle=False), np.load(to_base, allow_pickle=False)
        except (ValueError, OSError, EOFError) as exc:
            raise InputError(f"{calib_dir}: {name}'s calibration is not readable ({exc})") from None
        t = check_rigid(t, str(to_base))
        try:
            return Camera.from_K(k, size, t, name=name)
        except InputError as exc:
            raise InputError(f"{intr}: {exc}") from None
    if name in extra:
        return extra[name].camera(size=size, where="--calibration")
    missing = intr if not intr.is_file() else to_base
    raise InputError(f"{missing}: camera {name} has no calibration (missing; or give --calibration)")
