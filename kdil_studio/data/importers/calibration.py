"""The calibration YAML: each camera's intrinsics, pose in the robot base frame and depth unit.

::

    cameras:
      front:                          # the camera's name in the dataset
        K: [[525.0, 0, 319.5],        # 3x3 intrinsics, pixels, pixel-centre convention
            [0, 525.0, 239.5],        #   (or fx, fy, cx, cy as four fields)
            [0, 0, 1]]
        size: [640, 480]              # width, height (optional where the images tell)
        T_base_cam: [[1, 0, 0, 0],    # 4x4 rigid transform camera -> robot base, metres
                     [0, 1, 0, 0],    #   (optional where the recording carries it, e.g. a bag's /tf)
                     [0, 0, 1, 0],
                     [0, 0, 0, 1]]
        depth_scale: 1000             # depth units per metre: 1000 mm, 5000 TUM, 1 float metres
        depth_min: 0.1                # valid depth range, metres (optional; Camera's defaults)
        depth_max: 3.0

Read with PyYAML's ``safe_load``; every refusal names the file and the field.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from kdil_studio.errors import InputError
from kdil_studio.geometry.camera import Camera

_FIELDS = {"K", "fx", "fy", "cx", "cy", "size", "T_base_cam", "depth_scale", "depth_min", "depth_max"}


@dataclass(frozen=True, eq=False)
class CameraCalibration:
    """One camera's entry of the calibration file; None where the file leaves a field out."""

    name: str
    K: np.ndarray | None
    """(3, 3) float64 intrinsics."""
    size: tuple[int, int] | None
    """(W, H) pixels."""
    T_base_cam: np.ndarray | None
    """(4, 4) float64 camera -> base."""
    depth_scale: float | None
    """Depth units per metre."""
    depth_range: tuple[float, float] | None
    """(depth_min, depth_max) metres."""

    def camera(self, size: tuple[int, int] | None = None, T_base_cam: np.ndarray | None = None,
               K: np.ndarray | None = None, where: str = "calibration") -> Camera:
        """The :class:`Camera`, with ``size`` / ``T_base_cam`` / ``K`` from the recording where the file has none.

        Raises:
            InputError: a field is missing from both, the sizes disagree, or the transform is not rigid.
        """
        k = self.K if self.K is not None else K
        t = self.T_base_cam if self.T_base_cam is not None else T_base_cam
        wh = self.size if self.size is not None else size
        for value, field in ((k, "K"), (t, "T_base_cam"), (wh, "size")):
            if value is None:
                raise InputError(f"{where}: camera {self.name!r} has no calibration field {field}")
        if size is not None and tuple(size) != tuple(wh):
            raise InputError(f"{where}: camera {self.name!r} size is {wh[0]}x{wh[1]} but its images are "
                             f"{size[0]}x{size[1]}")
        extra = {} if self.depth_range is None else {"depth_min": self.depth_range[0], "depth_max": self.depth_range[1]}
        try:
            return Camera.from_K(k, wh, t, name=self.name, **extra)
        except InputError as exc:
            raise InputError(f"{where}: {exc}") from None


def load_calibration(path: str | Path) -> dict[str, CameraCalibration]:
    """Every camera of the calibration file at ``path``, by name, in file order."""
    import yaml

    path = Path(path)
    try:
        data = yaml.safe_load(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise InputError(f"calibration {path} does not exist") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise InputError(f"calibration {path}: cannot read ({exc})") from None
    except yaml.YAMLError as exc:
        raise InputError(f"calibration {path}: not valid YAML ({str(exc).splitlines()[0]})") from None
    if not isinstance(data, dict) or not isinstance(data.get("cameras"), dict) or not data["cameras"]:
        raise InputError(f"calibration {path}: expected a mapping 'cameras: {{<name>: {{K, T_base_cam, ...}}}}'")
    return {str(name): _camera(str(name), entry, f"calibration {path}: cameras.{name}")
            for name, entry in data["cameras"].items()}


def _camera(name: str, entry: Any, where: str) -> CameraCalibration:
    if not isinstance(entry, dict):
        raise InputError(f"{where}: expected a mapping of K, size, T_base_cam, depth_scale")
    unknown = sorted(set(map(str, entry)) - _FIELDS)
    if unknown:
        raise InputError(f"{where}.{unknown[0]}: unknown field (fields: {', '.join(sorted(_FIELDS))})")
    k = None
    if "K" in entry:
        k = _matrix(entry["K"], (3, 3), f"{where}.K")
    elif any(f in entry for f in ("fx", "fy", "cx", "cy")):
        fx, fy, cx, cy = (_number(entry.get(f), f"{where}.{f}") for f in ("fx", "fy", "cx", "cy"))
        k = np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1]], dtype=np.float64)
    size = None
    if "size" in entry:
        s = entry["size"]
        if not (isinstance(s, list) and len(s) == 2 and all(isinstance(v, int) and not isinstance(v, bool) and v > 0
                                                            for v in s)):
            raise InputError(f"{where}.size: expected [width, height] in pixels, got {s!r}")
        size = (s[0], s[1])
    t = check_rigid(entry["T_base_cam"], f"{where}.T_base_cam") if "T_base_cam" in entry else None
    scale = None
    if "depth_scale" in entry:
        scale = _number(entry["depth_scale"], f"{where}.depth_scale")
        if scale <= 0:
            raise InputError(f"{where}.depth_scale: must be > 0 units per metre, got {scale}")
    rng = None
    if "depth_min" in entry or "depth_max" in entry:
        rng = (_number(entry.get("depth_min", 0.1), f"{where}.depth_min"),
               _number(entry.get("depth_max", 3.0), f"{where}.depth_max"))
    return CameraCalibration(name, k, size, t, scale, rng)


def _number(v: Any, where: str) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        raise InputError(f"{where}: expected a finite number, got {v!r}")
    return float(v)


def _matrix(v: Any, shape: tuple[int, int], where: str) -> np.ndarray:
    try:
        m = np.asarray(v, dtype=np.float64)
    except (TypeError, ValueError):
        raise InputError(f"{where}: expected a {shape[0]}x{shape[1]} list of numbers") from None
    if m.shape != shape or not np.all(np.isfinite(m)):
        raise InputError(f"{where}: expected a {shape[0]}x{shape[1]} list of finite numbers, got shape {m.shape}")
    return m


def check_rigid(t: np.ndarray, where: str) -> np.ndarray:
    """``t`` as a (4, 4) float64 after checking it is a rigid transform (the calibration files' rule)."""
    m = _matrix(t, (4, 4), where)
    rot = m[:3, :3]
    if not np.allclose(m[3], [0, 0, 0, 1]) or np.abs(rot.T @ rot - np.eye(3)).max() > 1e-3 \
            or abs(np.linalg.det(rot) - 1) > 1e-3:
        raise InputError(f"{where}: not a rigid transform (a proper rotation and last row 0 0 0 1)")
    return m
