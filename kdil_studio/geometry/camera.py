"""A pinhole RGB-D camera: intrinsics, extrinsics, depth decoding, project/unproject.

Conventions:

- The camera frame is OpenCV's: x right, y down, z forward (along the optical axis).
- ``T_base_cam`` maps camera-frame points into the robot base frame:
  ``p_base = R @ p_cam + t`` with ``R, t = T[:3, :3], T[:3, 3]``.
- Pixel centres sit at integer coordinates: ``u = fx * x / z + cx`` is the column and
  ``v = fy * y / z + cy`` the row, and pixel ``(u, v)`` (``image[v, u]``) is the one
  whose centre is exactly there. A pixel covers ``[u - 0.5, u + 0.5)`` in columns.
- Depth is metres along the optical axis (z), not along the ray.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from kdil_studio.errors import FormatError, InputError

_ROTATION_TOLERANCE = 1e-3
"""Max deviation of ``R.T @ R`` from identity (and of det R from 1) accepted in T_base_cam."""


@dataclass(frozen=True, eq=False)
class Camera:
    """A calibrated pinhole camera (no distortion) with its pose in the robot base frame.

    Compared by identity (``eq=False``): it holds an array; compare ``to_dict()`` outputs.
    """

    name: str
    """Unique name, e.g. ``"front"``; used in entity paths and file attributes."""
    width: int
    """Image width W, pixels."""
    height: int
    """Image height H, pixels."""
    fx: float
    """Focal length along x, pixels."""
    fy: float
    """Focal length along y, pixels."""
    cx: float
    """Principal point column, pixels (pixel-centre convention, see module docstring)."""
    cy: float
    """Principal point row, pixels."""
    T_base_cam: np.ndarray
    """(4, 4) float32 rigid transform camera → base, metres; stored read-only."""
    depth_min: float = 0.1
    """Smallest valid depth, metres (inclusive)."""
    depth_max: float = 3.0
    """Largest valid depth, metres (inclusive)."""

    def __post_init__(self) -> None:
        where = f"camera {self.name!r}"
        if not isinstance(self.name, str) or not self.name:
            raise InputError(f"camera name must be a non-empty string, got {self.name!r}")
        for field in ("width", "height"):
            value = getattr(self, field)
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value <= 0:
                raise InputError(f"{where}: {field} must be a positive integer, got {value!r}")
            object.__setattr__(self, field, int(value))
        for field in ("fx", "fy", "cx", "cy", "depth_min", "depth_max"):
            value = getattr(self, field)
            if isinstance(value, bool) or not isinstance(value, (int, float, np.number)) or not math.isfinite(value):
                raise InputError(f"{where}: {field} must be a finite number, got {value!r}")
            object.__setattr__(self, field, float(value))
        if self.fx <= 0 or self.fy <= 0:
            raise InputError(f"{where}: fx and fy must be > 0, got fx={self.fx}, fy={self.fy}")
        if not 0 <= self.depth_min < self.depth_max:
            raise InputError(
                f"{where}: need 0 <= depth_min < depth_max, got depth_min={self.depth_min}, depth_max={self.depth_max}"
            )
        t = np.array(self.T_base_cam, dtype=np.float32)
        if t.shape != (4, 4) or not np.all(np.isfinite(t)):
            raise InputError(f"{where}: T_base_cam must be a finite (4, 4) matrix, got shape {t.shape}")
        r = t[:3, :3].astype(np.float64)
        if (
            not np.allclose(t[3], [0, 0, 0, 1])
            or np.abs(r.T @ r - np.eye(3)).max() > _ROTATION_TOLERANCE
            or abs(np.linalg.det(r) - 1.0) > _ROTATION_TOLERANCE
        ):
            raise InputError(f"{where}: T_base_cam must be rigid (proper rotation, last row 0 0 0 1)")
        t.setflags(write=False)
        object.__setattr__(self, "T_base_cam", t)

    def K(self) -> np.ndarray:
        """(3, 3) float32 intrinsic matrix ``[[fx, 0, cx], [0, fy, cy], [0, 0, 1]]``."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]], dtype=np.float32)

    def depth_metres(self, depth: np.ndarray) -> np.ndarray:
        """Decode a depth image to metres, NaN where invalid.

        Args:
            depth: (H, W) uint16 millimetres, or float32/float64 metres.

        Returns:
            (H, W) float32 metres; NaN for 0, NaN, ±inf and values outside
            ``[depth_min, depth_max]``.
        """
        depth = np.asarray(depth)
        if depth.shape != (self.height, self.width):
            raise InputError(
                f"camera {self.name!r}: depth has shape {depth.shape}, expected ({self.height}, {self.width})"
            )
        if depth.dtype == np.uint16:
            metres = depth.astype(np.float32) / np.float32(1000.0)  # correctly rounded: 3000 mm -> 3.0 m exactly
        elif depth.dtype in (np.float32, np.float64):
            metres = depth.astype(np.float32)
        else:
            raise InputError(
                f"camera {self.name!r}: depth must be uint16 millimetres or float metres, got dtype {depth.dtype}"
            )
        with np.errstate(invalid="ignore"):
            valid = (metres > 0) & (metres >= self.depth_min) & (metres <= self.depth_max)
        metres[~valid] = np.nan
        return metres

    def unproject(self, pixels: np.ndarray, z: np.ndarray) -> np.ndarray:
        """Back-project pixels with known depth into the robot base frame.

        Args:
            pixels: (N, 2) float (u = column, v = row), pixel-centre convention.
            z: (N,) depth along the optical axis, metres.

        Returns:
            (N, 3) float32 points in the base frame, metres.
        """
        pixels = np.asarray(pixels, dtype=np.float32)
        z = np.asarray(z, dtype=np.float32)
        if pixels.ndim != 2 or pixels.shape[1] != 2 or z.shape != (pixels.shape[0],):
            raise InputError(f"unproject needs pixels (N, 2) and z (N,), got {pixels.shape} and {z.shape}")
        cam = np.empty((pixels.shape[0], 3), dtype=np.float32)
        cam[:, 0] = (pixels[:, 0] - np.float32(self.cx)) / np.float32(self.fx) * z
        cam[:, 1] = (pixels[:, 1] - np.float32(self.cy)) / np.float32(self.fy) * z
        cam[:, 2] = z
        return cam @ self.T_base_cam[:3, :3].T + self.T_base_cam[:3, 3]

    def project(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Project base-frame points into the image.

        Args:
            points: (N, 3) base-frame points, metres.

        Returns:
            uv: (N, 2) float32 (u = column, v = row), pixel-centre convention; NaN where
                z <= 0 (behind the camera). Points outside the image are not filtered.
            z: (N,) float32 depth along the optical axis, metres.
        """
        points = np.asarray(points, dtype=np.float32)
        if points.ndim != 2 or points.shape[1] != 3:
            raise InputError(f"project needs points of shape (N, 3), got {points.shape}")
        rot, trans = self.T_base_cam[:3, :3], self.T_base_cam[:3, 3]
        cam = (points - trans) @ rot
        z = cam[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            inv_z = np.where(z > 0, np.float32(1.0) / z, np.float32(np.nan)).astype(np.float32)
        uv = np.stack(
            [np.float32(self.fx) * cam[:, 0] * inv_z + np.float32(self.cx),
             np.float32(self.fy) * cam[:, 1] * inv_z + np.float32(self.cy)],
            axis=1,
        )
        return uv.astype(np.float32), z.astype(np.float32)

    def to_dict(self) -> dict[str, Any]:
        """JSON-able dict; :meth:`from_dict` inverts it exactly."""
        return {
            "name": self.name,
            "width": self.width,
            "height": self.height,
            "fx": self.fx,
            "fy": self.fy,
            "cx": self.cx,
            "cy": self.cy,
            "T_base_cam": self.T_base_cam.tolist(),
            "depth_min": self.depth_min,
            "depth_max": self.depth_max,
        }

    @staticmethod
    def from_dict(data: dict[str, Any]) -> Camera:
        """Inverse of :meth:`to_dict`; raises :class:`FormatError` naming the bad field."""
        if not isinstance(data, dict):
            raise FormatError(f"camera must be a JSON object, got {type(data).__name__}")
        for field in ("name", "width", "height", "fx", "fy", "cx", "cy", "T_base_cam"):
            if field not in data:
                raise FormatError(f"camera field {field!r} is missing")
        try:
            t = np.asarray(data["T_base_cam"], dtype=np.float32)
        except (TypeError, ValueError) as exc:
            raise FormatError(f"camera field 'T_base_cam' must be a 4x4 list of numbers ({exc})") from exc
        fields = {k: data[k] for k in ("name", "width", "height", "fx", "fy", "cx", "cy")}
        fields.update({k: data[k] for k in ("depth_min", "depth_max") if k in data})
        try:
            return Camera(T_base_cam=t, **fields)
        except InputError as exc:
            raise FormatError(f"bad camera field: {exc}") from exc

    @staticmethod
    def from_K(K: np.ndarray, size: tuple[int, int], T_base_cam: np.ndarray, name: str = "camera",
               depth_min: float = 0.1, depth_max: float = 3.0) -> Camera:
        """A camera from a (3, 3) intrinsic matrix, an image ``size`` ``(W, H)`` in pixels and the
        (4, 4) rigid ``T_base_cam`` (camera → base, metres), as calibration tools write them.

        ``K`` follows the pixel-centre convention of this module (OpenCV's: the centre of the
        top-left pixel is (0, 0)); a K whose principal point assumes pixel corners at integer
        coordinates needs ``cx - 0.5, cy - 0.5``.

        Raises:
            InputError: K is not ``[[fx, 0, cx], [0, fy, cy], [0, 0, 1]]`` with finite entries,
                ``size`` is not two positive integers, or ``T_base_cam`` is not rigid.
        """
        k = np.asarray(K, dtype=np.float64)
        where = f"camera {name!r}"
        if k.shape != (3, 3) or not np.all(np.isfinite(k)):
            raise InputError(f"{where}: K must be a finite 3x3 matrix, got shape {k.shape}")
        if abs(k[0, 1]) > 1e-9 * abs(k[0, 0]) or k[1, 0] != 0 or not np.allclose(k[2], [0, 0, 1]):
            raise InputError(f"{where}: K must be [[fx, 0, cx], [0, fy, cy], [0, 0, 1]] (no skew), got {k.tolist()}")
        try:
            width, height = size
        except (TypeError, ValueError):
            raise InputError(f"{where}: size must be (width, height) in pixels, got {size!r}") from None
        return Camera(name=name, width=width, height=height, fx=float(k[0, 0]), fy=float(k[1, 1]),
                      cx=float(k[0, 2]), cy=float(k[1, 2]), T_base_cam=np.asarray(T_base_cam),
                      depth_min=depth_min, depth_max=depth_max)

    @staticmethod
    def look_at(
        name: str,
        eye: np.ndarray,
        target: np.ndarray,
        up: tuple[float, float, float] | np.ndarray = (0.0, 0.0, 1.0),
        width: int = 640,
        height: int = 480,
        fx: float = 615.0,
        fy: float = 615.0,
        cx: float | None = None,
        cy: float | None = None,
    ) -> Camera:
        """A camera at ``eye`` (3,) looking at ``target`` (3,) (base frame, metres).

        The image's up direction (-y) is ``up`` projected onto the image plane; ``cx`` and
        ``cy`` default to the image centre ``((W - 1) / 2, (H - 1) / 2)`` under the
        pixel-centre convention.
        """
        eye = np.asarray(eye, dtype=np.float64).reshape(3)
        forward = np.asarray(target, dtype=np.float64).reshape(3) - eye
        up = np.asarray(up, dtype=np.float64).reshape(3)
        right = np.cross(forward, up)
        if np.linalg.norm(forward) < 1e-9 or np.linalg.norm(right) < 1e-9 * np.linalg.norm(forward) * np.linalg.norm(up):
            raise InputError(f"camera {name!r}: eye must differ from target and the view must not be parallel to up")
        z = forward / np.linalg.norm(forward)
        x = right / np.linalg.norm(right)
        y = np.cross(z, x)
        t = np.eye(4, dtype=np.float32)
        t[:3, :3] = np.stack([x, y, z], axis=1)
        t[:3, 3] = eye
        return Camera(
            name=name,
            width=width,
            height=height,
            fx=fx,
            fy=fy,
            cx=(width - 1) / 2.0 if cx is None else cx,
            cy=(height - 1) / 2.0 if cy is None else cy,
            T_base_cam=t,
        )
