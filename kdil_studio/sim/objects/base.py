"""What every procedural object instance provides: MJCF, keypoints, part coordinates.

An :class:`ObjectInstance` is a frozen description of one object (a parameter dict plus
colors). Its *object frame* has z up and the origin at the centre of its footprint on
the table (mug: base centre; tool: centre of its length, on the table; drawer: cabinet
front-bottom centre). All lengths are metres.

Ground-truth keypoints and part coordinates exist for evaluation and the oracle baseline
only; no method input may use them.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from kdil_studio.errors import InputError


def fmt(values) -> str:
    """Space-separated MJCF number list with 5 decimals."""
    return " ".join(f"{float(v):.5f}" for v in np.ravel(values))


def rgba_str(rgba) -> str:
    return fmt(rgba)


def quat_about_z(angle: float) -> np.ndarray:
    """(4,) wxyz quaternion of a rotation by ``angle`` rad about +z."""
    return np.array([np.cos(angle / 2), 0.0, 0.0, np.sin(angle / 2)])


def quat_from_axis_angle(axis, angle: float) -> np.ndarray:
    """(4,) wxyz quaternion of a rotation by ``angle`` rad about unit ``axis``."""
    axis = np.asarray(axis, dtype=np.float64)
    axis = axis / np.linalg.norm(axis)
    return np.concatenate([[np.cos(angle / 2)], np.sin(angle / 2) * axis])


def quat_from_matrix(rot: np.ndarray) -> np.ndarray:
    """(4,) wxyz quaternion of a (3, 3) rotation matrix."""
    m = np.asarray(rot, dtype=np.float64)
    t = np.trace(m)
    if t > 0:
        s = np.sqrt(t + 1.0) * 2
        q = [0.25 * s, (m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s]
    elif m[0, 0] > m[1, 1] and m[0, 0] > m[2, 2]:
        s = np.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2]) * 2
        q = [(m[2, 1] - m[1, 2]) / s, 0.25 * s, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s]
    elif m[1, 1] > m[2, 2]:
        s = np.sqrt(1.0 + m[1, 1] - m[0, 0] - m[2, 2]) * 2
        q = [(m[0, 2] - m[2, 0]) / s, (m[0, 1] + m[1, 0]) / s, 0.25 * s, (m[1, 2] + m[2, 1]) / s]
    else:
        s = np.sqrt(1.0 + m[2, 2] - m[0, 0] - m[1, 1]) * 2
        q = [(m[1, 0] - m[0, 1]) / s, (m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, 0.25 * s]
    q = np.asarray(q)
    return q / np.linalg.norm(q)


def capsule_between(name: str, a, b, radius: float, rgba, extra: str = "") -> str:
    """A capsule geom from point ``a`` to point ``b`` (body frame)."""
    return (
        f'<geom name="{name}" type="capsule" fromto="{fmt(a)} {fmt(b)}" '
        f'size="{radius:.5f}" rgba="{rgba_str(rgba)}" {extra}/>'
    )


def box_geom(name: str, pos, half, rgba, quat=None, extra: str = "") -> str:
    q = f' quat="{fmt(quat)}"' if quat is not None else ""
    return (
        f'<geom name="{name}" type="box" pos="{fmt(pos)}" size="{fmt(half)}"{q} '
        f'rgba="{rgba_str(rgba)}" {extra}/>'
    )


def ring_of_boxes(
    prefix: str, radius_out: float, thickness: float, z0: float, z1: float, n: int, rgba,
    extra: str = "",
) -> list[str]:
    """A cylindrical wall (outer radius, thickness, from z0 to z1) as ``n`` boxes.

    Boxes overlap slightly at the outer surface so the wall has no gaps.
    """
    geoms = []
    half_t = thickness / 2
    r_mid = radius_out - half_t
    half_chord = radius_out * np.tan(np.pi / n) * 1.02
    for i in range(n):
        phi = 2 * np.pi * i / n
        pos = [r_mid * np.cos(phi), r_mid * np.sin(phi), (z0 + z1) / 2]
        geoms.append(
            box_geom(
                f"{prefix}{i}", pos, [half_t, half_chord, (z1 - z0) / 2], rgba,
                quat=quat_about_z(phi), extra=extra,
            )
        )
    return geoms


def one_hot(idx: np.ndarray, n: int) -> np.ndarray:
    out = np.zeros((idx.shape[0], n), dtype=np.float32)
    out[np.arange(idx.shape[0]), idx] = 1.0
    return out


@dataclass(frozen=True)
class ObjectInstance:
    """One procedural object: parameters, colors, MJCF, keypoints and part coordinates."""

    name: str
    """Unique instance name, e.g. ``"mug_classic"``."""
    category: str
    """``"mug"``, ``"tool"``, ``"drawer"``, ``"coaster"`` or ``"holder"``."""
    params: dict
    """Shape parameters (JSON-serialisable floats and strings), metres."""
    rgba: tuple
    """Main color (4,) in [0, 1]."""
    body_xml: Callable[[str], str] = field(repr=False, compare=False, default=None)
    """``body_xml(prefix) -> str``: the geoms/child bodies of the object's root body."""
    keypoints: dict = field(default_factory=dict, repr=False, compare=False)
    """Name -> (3,) float32 keypoint in the object frame (closed drawer for drawers)."""
    keypoint_bodies: dict = field(default_factory=dict, repr=False, compare=False)
    """Name -> child-body suffix the keypoint moves with ("" = the root body)."""
    part_names: tuple = ()
    """Names of the parts, in one-hot order of :meth:`part_coordinates`."""
    part_fn: Callable[[np.ndarray], np.ndarray] = field(repr=False, compare=False, default=None)
    free: bool = True
    """Whether the root body gets a free joint (mug, tool) or is fixed (coaster, holder, drawer)."""

    def mjcf(self, body_name: str, pos=(0.0, 0.0, 0.0), quat=(1.0, 0.0, 0.0, 0.0)) -> str:
        """The ``<body>`` element of this object, named ``body_name``.

        Geoms are named ``<body_name>/<part><i>``; free objects carry a free joint named
        ``<body_name>/free``; child bodies are named ``<body_name>/<suffix>``.
        """
        joint = f'<freejoint name="{body_name}/free"/>' if self.free else ""
        return (
            f'<body name="{body_name}" pos="{fmt(pos)}" quat="{fmt(quat)}">{joint}'
            f"{self.body_xml(body_name + '/')}</body>"
        )

    @property
    def n_part_channels(self) -> int:
        """C of :meth:`part_coordinates`: one-hot over parts + 3 normalised coordinates."""
        return len(self.part_names) + 3

    def part_coordinates(self, points_obj: np.ndarray) -> np.ndarray:
        """Normalised part coordinates of surface points.

        Args:
            points_obj: (N, 3) points in the object frame (metres), on or near the surface.

        Returns:
            (N, C) float32: a one-hot over :attr:`part_names` followed by three coordinates
            normalised within the part (roughly in [-1, 1]) such that corresponding points
            of two instances of a category get (nearly) equal values.
        """
        pts = np.asarray(points_obj, dtype=np.float64)
        if pts.ndim != 2 or pts.shape[1] != 3:
            raise InputError(f"points_obj must have shape (N, 3), got {pts.shape}")
        return self.part_fn(pts).astype(np.float32)

    def keypoint_array(self) -> tuple[np.ndarray, list[str]]:
        """(K, 3) float32 keypoints in the object frame and their names."""
        names = list(self.keypoints)
        return np.stack([self.keypoints[n] for n in names]).astype(np.float32), names
