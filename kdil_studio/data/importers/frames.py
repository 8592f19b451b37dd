"""What every importer shares for single frames: image and depth files, depth units, timestamps, robot poses.

Every check names the file (or topic) and field it refuses, as a one-line :class:`InputError`.
Depth is converted to uint16 millimetres (0 = invalid), the dataset's unit.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from kdil_studio.errors import InputError
from kdil_studio.geometry.transforms import quat_to_matrix, rotation_to_6d

DEPTH_PLAUSIBLE_M = (0.02, 30.0)
"""Median valid depth, metres, beyond which the depth's unit is taken to be wrong."""
QUAT_ORDERS = ("xyzw", "wxyz")
"""Quaternion component orders an importer accepts."""
_QUAT_NORM_TOLERANCE = 0.05
"""Largest deviation of a quaternion's norm from 1 accepted (it is then normalised)."""
BATCH_FRAMES = 32
"""Frames an importer decodes and writes at a time (a long episode is never in memory whole)."""
_PNG_END = b"IEND\xaeB`\x82"
_JPEG_END = b"\xff\xd9"


def read_file_bytes(path: Path) -> bytes:
    """The bytes of an image file, refusing empty and truncated PNG / JPEG files."""
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        raise InputError(f"{path}: file is missing") from None
    except OSError as exc:
        raise InputError(f"{path}: cannot read ({exc.strerror or exc})") from None
    if not data:
        raise InputError(f"{path}: file is empty")
    suffix = path.suffix.lower()
    if suffix == ".png" and not data.rstrip(b"\0").endswith(_PNG_END):
        raise InputError(f"{path}: truncated PNG (no IEND chunk at the end)")
    if suffix in (".jpg", ".jpeg") and _JPEG_END not in data[-64:]:
        raise InputError(f"{path}: truncated JPEG (no end-of-image marker)")
    return data


def decode_rgb(data: bytes, where: str) -> np.ndarray:
    """(H, W, 3) uint8 RGB of an encoded colour image (PNG, JPEG...); 8-bit grey is expanded."""
    image = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
    if image is None:
        raise InputError(f"{where}: not a readable image")
    if image.dtype != np.uint8:
        raise InputError(f"{where}: colour must be 8-bit, got {image.dtype}")
    if image.ndim == 2:
        return np.repeat(image[..., None], 3, axis=2)
    if image.shape[2] == 4:
        return cv2.cvtColor(image, cv2.COLOR_BGRA2RGB)
    return cv2.cvtColor(image, cv2.COLOR_BGR2RGB)


def read_rgb(path: Path) -> np.ndarray:
    """(H, W, 3) uint8 RGB of a PNG / JPEG file."""
    return decode_rgb(read_file_bytes(path), str(path))


def read_depth_raw(path: Path) -> np.ndarray:
    """(H, W) raw depth of a 16-bit PNG / TIFF or a 2-D ``.npy`` (any numeric dtype, units not applied)."""
    if path.suffix.lower() == ".npy":
        try:
            raw = np.load(path, allow_pickle=False)
        except FileNotFoundError:
            raise InputError(f"{path}: file is missing") from None
        except (ValueError, OSError, EOFError) as exc:
            raise InputError(f"{path}: not a readable .npy depth ({exc})") from None
        if raw.ndim == 3 and raw.shape[2] == 1:
            raw = raw[..., 0]
        if raw.ndim != 2 or not (np.issubdtype(raw.dtype, np.integer) or np.issubdtype(raw.dtype, np.floating)):
            raise InputError(f"{path}: depth must be a 2-D numeric array, got {raw.dtype} {raw.shape}")
        return raw
    image = cv2.imdecode(np.frombuffer(read_file_bytes(path), np.uint8), cv2.IMREAD_UNCHANGED)
    if image is None:
        raise InputError(f"{path}: not a readable image")
    if image.ndim != 2:
        raise InputError(f"{path}: depth must be a single-channel image, got {image.shape[2]} channels")
    if image.dtype == np.uint8:
        raise InputError(f"{path}: depth in unknown units (an 8-bit image; depth is 16-bit millimetres or a "
                         "scaled 16-bit / float image)")
    return image


def depth_to_mm(raw: np.ndarray, scale: float | None, where: str) -> np.ndarray:
    """(H, W) uint16 millimetres (0 = invalid) of raw depth in ``scale`` units per metre.

    Args:
        raw: (H, W) integer or float depth.
        scale: units per metre (1000: millimetres, 5000: TUM, 1: float metres); None refuses.
        where: the file or topic, for errors.

    Raises:
        InputError: no scale (unknown units), no valid pixel, or a median depth outside
            :data:`DEPTH_PLAUSIBLE_M` (the scale does not fit the data).
    """
    if scale is None:
        raise InputError(f"{where}: depth in unknown units; give depth_scale (units per metre: 1000 for "
                         "millimetres, 5000 for TUM, 1 for metres) in the calibration")
    sample = raw[::4, ::4].astype(np.float64) / float(scale)  # every 16th pixel decides the unit
    if not np.any(raw):
        raise InputError(f"{where}: depth is all zero (no valid pixel)")
    valid = np.isfinite(sample) & (sample > 0)
    median = float(np.median(sample[valid])) if valid.any() else float(np.nanmax(raw) / float(scale))
    lo, hi = DEPTH_PLAUSIBLE_M
    if not lo <= median <= hi:
        raise InputError(f"{where}: depth in unknown units: its median is {median:.4g} m with depth_scale "
                         f"{scale:g} units per metre (expected {lo}-{hi} m)")
    if raw.dtype == np.uint16 and float(scale) == 1000.0:  # already millimetres
        return raw.copy()
    mm = raw.astype(np.float32) * np.float32(1000.0 / float(scale))
    mm[~np.isfinite(mm) | (mm <= 0) | (mm > 65535)] = 0  # beyond the uint16 range: invalid, not wrapped
    return np.rint(mm).astype(np.uint16)


def check_same_size(rgb: np.ndarray, depth: np.ndarray, rgb_where: str, depth_where: str) -> None:
    """Refuse colour and depth of different sizes (they must be registered pixel to pixel)."""
    if rgb.shape[:2] != depth.shape[:2]:
        raise InputError(f"{depth_where}: depth is {depth.shape[1]}x{depth.shape[0]} but colour {rgb_where} is "
                         f"{rgb.shape[1]}x{rgb.shape[0]}; register depth to colour first")


def check_timestamps(stamps: np.ndarray, where: str) -> np.ndarray:
    """``stamps`` as (T,) float64 seconds after checking they are finite and strictly increasing."""
    stamps = np.asarray(stamps, dtype=np.float64)
    if not np.all(np.isfinite(stamps)):
        raise InputError(f"{where}: timestamps must be finite numbers")
    steps = np.diff(stamps)
    bad = np.flatnonzero(steps <= 0)
    if bad.size:
        i = int(bad[0])
        kind = "duplicate" if steps[i] == 0 else "non-monotonic"
        raise InputError(f"{where}: {kind} timestamps: frame {i + 1} at {stamps[i + 1]!r} s follows {stamps[i]!r} s")
    return stamps


def pose_state(position: np.ndarray, rotation: np.ndarray, gripper: np.ndarray) -> np.ndarray:
    """(T, 10) float32 robot states (position m, 6D rotation, gripper m) from (T, 3), (T, 3, 3), (T,)."""
    t = len(position)
    return np.concatenate([np.asarray(position, np.float64).reshape(t, 3),
                           rotation_to_6d(np.asarray(rotation, np.float64)).reshape(t, 6),
                           np.asarray(gripper, np.float64).reshape(t, 1)], axis=1).astype(np.float32)


def quat_rotations(quats: np.ndarray, order: str, where: str) -> np.ndarray:
    """(T, 3, 3) rotations of (T, 4) quaternions in ``order`` ("xyzw" or "wxyz")."""
    if order not in QUAT_ORDERS:
        raise InputError(f"quaternion order must be one of {', '.join(QUAT_ORDERS)}, got {order!r}")
    q = np.asarray(quats, dtype=np.float64).reshape(-1, 4)
    if order == "xyzw":
        q = q[:, [3, 0, 1, 2]]
    norms = np.linalg.norm(q, axis=1)
    bad = np.flatnonzero(~np.isfinite(norms) | (np.abs(norms - 1) > _QUAT_NORM_TOLERANCE))
    if bad.size:
        raise InputError(f"{where}: frame {int(bad[0])}: quaternion {q[bad[0]].round(4).tolist()} (w, x, y, z) is "
                         "not a unit quaternion")
    return np.stack([quat_to_matrix(row / n) for row, n in zip(q, norms)])


def next_actions(states: np.ndarray) -> np.ndarray:
    """(T, 10) actions of recorded states: the next frame's state (the last repeats), as the policy reads them."""
    return np.concatenate([states[1:], states[-1:]], axis=0)


def load_all(items: list, read: Callable[[Any], Any], progress: Callable[[int], None] | None = None,
             workers: int = 2) -> list:
    """``[read(item) for item in items]`` on ``workers`` threads (OpenCV and zlib decode without the
    GIL), in order; ``progress(n)`` after each item; the first error is raised."""
    if workers <= 1 or len(items) <= 1:
        out = []
        for n, item in enumerate(items):
            out.append(read(item))
            if progress is not None:
                progress(n + 1)
        return out
    with ThreadPoolExecutor(max_workers=workers) as pool:
        out = []
        for n, value in enumerate(pool.map(read, items)):
            out.append(value)
            if progress is not None:
                progress(n + 1)
        return out


def prefetched(batches: Iterator[Any]) -> Iterator[Any]:
    """``batches`` with each next batch computed in a background thread while the caller writes the
    previous one (decoding overlaps compression); errors are raised where the batch is taken."""
    with ThreadPoolExecutor(max_workers=1) as pool:
        future = pool.submit(next, batches, None)
        while True:
            item = future.result()
            if item is None:
                return
            future = pool.submit(next, batches, None)
            yield item
