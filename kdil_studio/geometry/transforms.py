"""Rotations and similarity transforms: 6D rotation, :class:`Sim3` and Umeyama.

Conventions: points are row vectors, shape (N, 3), float32, metres. A Sim3 maps
``x -> s * R @ x + t``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from kdil_studio.errors import InputError


def rotation_to_6d(rotation: np.ndarray) -> np.ndarray:
    """Continuous 6D representation (Zhou et al. 2019) of rotation matrices.

    Args:
        rotation: (..., 3, 3) rotation matrices.

    Returns:
        (..., 6): the first column followed by the second column.
    """
    rotation = np.asarray(rotation)
    return np.concatenate([rotation[..., :, 0], rotation[..., :, 1]], axis=-1)


def rotation_from_6d(d6: np.ndarray) -> np.ndarray:
    """Rotation matrices from 6D vectors by Gram-Schmidt (inverse of :func:`rotation_to_6d`).

    Args:
        d6: (..., 6); need not be normalised, the two halves must not be parallel.

    Returns:
        (..., 3, 3) proper rotation matrices.
    """
    d6 = np.asarray(d6)
    a, b = d6[..., :3], d6[..., 3:]
    x = a / np.linalg.norm(a, axis=-1, keepdims=True)
    b = b - np.sum(x * b, axis=-1, keepdims=True) * x
    y = b / np.linalg.norm(b, axis=-1, keepdims=True)
    z = np.cross(x, y)
    return np.stack([x, y, z], axis=-1)


def rotation_about_z(angle: float) -> np.ndarray:
    """(3, 3) float32 rotation by ``angle`` radians about +z."""
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]], dtype=np.float32)


def quat_to_matrix(q: np.ndarray) -> np.ndarray:
    """(3, 3) float64 rotation of the unit quaternion ``q`` = (w, x, y, z) (MuJoCo's order)."""
    w, x, y, z = q
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def quat_slerp(q0: np.ndarray, q1: np.ndarray, t: float) -> np.ndarray:
    """(4,) unit quaternion a fraction ``t`` in [0, 1] along the shortest arc from ``q0`` to ``q1``."""
    d = float(np.dot(q0, q1))
    if d < 0:
        q1, d = -q1, -d
    if d > 0.9995:  # nearly parallel: normalised lerp avoids dividing by sin(~0)
        q = q0 + t * (q1 - q0)
        return q / np.linalg.norm(q)
    angle = np.arccos(d)
    return (np.sin((1 - t) * angle) * q0 + np.sin(t * angle) * q1) / np.sin(angle)


def random_rotation(rng: np.random.Generator) -> np.ndarray:
    """(3, 3) float32 rotation drawn uniformly from SO(3)."""
    q = rng.normal(size=4)
    return quat_to_matrix(q / np.linalg.norm(q)).astype(np.float32)


@dataclass(frozen=True)
class Sim3:
    """A similarity transform ``x -> scale * rotation @ x + translation``."""

    scale: float
    """Isotropic scale, > 0."""
    rotation: np.ndarray
    """(3, 3) float32 proper rotation."""
    translation: np.ndarray
    """(3,) float32, metres."""

    @staticmethod
    def identity() -> Sim3:
        return Sim3(1.0, np.eye(3, dtype=np.float32), np.zeros(3, dtype=np.float32))

    @staticmethod
    def from_matrix(matrix: np.ndarray) -> Sim3:
        """From a (4, 4) matrix whose upper-left block is ``s * R``."""
        m = np.asarray(matrix, dtype=np.float64)
        scale = float(np.cbrt(np.linalg.det(m[:3, :3])))
        if not scale > 0:
            raise InputError("Sim3 matrix has a non-positive determinant")
        return Sim3(scale, (m[:3, :3] / scale).astype(np.float32), m[:3, 3].astype(np.float32))

    def matrix(self) -> np.ndarray:
        """(4, 4) float32 homogeneous matrix."""
        m = np.eye(4, dtype=np.float32)
        m[:3, :3] = self.scale * self.rotation
        m[:3, 3] = self.translation
        return m

    def apply(self, points: np.ndarray) -> np.ndarray:
        """Transform (N, 3) points; returns (N, 3) float32."""
        points = np.asarray(points, dtype=np.float32)
        return (self.scale * points @ self.rotation.T + self.translation).astype(np.float32)

    def inverse(self) -> Sim3:
        inv_r = self.rotation.T
        return Sim3(1.0 / self.scale, inv_r, (-(inv_r @ self.translation) / self.scale).astype(np.float32))

    def compose(self, other: Sim3) -> Sim3:
        """``self ∘ other``: apply ``other`` first, then ``self``."""
        return Sim3(
            self.scale * other.scale,
            (self.rotation @ other.rotation).astype(np.float32),
            (self.scale * self.rotation @ other.translation + self.translation).astype(np.float32),
        )

    def to_dict(self) -> dict:
        return {
            "scale": float(self.scale),
            "rotation": self.rotation.tolist(),
            "translation": self.translation.tolist(),
        }

    @staticmethod
    def from_dict(data: dict) -> Sim3:
        return Sim3(
            float(data["scale"]),
            np.asarray(data["rotation"], dtype=np.float32).reshape(3, 3),
            np.asarray(data["translation"], dtype=np.float32).reshape(3),
        )


def umeyama(
    src: np.ndarray,
    dst: np.ndarray,
    with_scale: bool = True,
    weights: np.ndarray | None = None,
) -> Sim3:
    """Least-squares similarity ``dst ≈ s R src + t`` (Umeyama 1991), reflection-corrected.

    Args:
        src: (N, 3) source points, N ≥ 3 and not collinear for a unique answer.
        dst: (N, 3) corresponding target points.
        with_scale: estimate the scale; otherwise s = 1 (rigid).
        weights: (N,) non-negative weights, or None for uniform.

    Returns:
        The :class:`Sim3` mapping ``src`` onto ``dst``.
    """
    src = np.asarray(src, dtype=np.float64)
    dst = np.asarray(dst, dtype=np.float64)
    if src.shape != dst.shape or src.ndim != 2 or src.shape[1] != 3:
        raise InputError(f"umeyama needs two (N, 3) arrays of one shape, got {src.shape} and {dst.shape}")
    if src.shape[0] < 3:
        raise InputError(f"umeyama needs at least 3 correspondences, got {src.shape[0]}")
    s, r, t = umeyama_batched(
        torch.from_numpy(src)[None],
        torch.from_numpy(dst)[None],
        None if weights is None else torch.from_numpy(np.asarray(weights, dtype=np.float64))[None],
        with_scale=with_scale,
    )
    return Sim3(float(s[0]), r[0].numpy().astype(np.float32), t[0].numpy().astype(np.float32))


def umeyama_batched(
    src: torch.Tensor,
    dst: torch.Tensor,
    weights: torch.Tensor | None = None,
    with_scale: bool = True,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Batched Umeyama for RANSAC: B independent similarity fits at once.

    Args:
        src: (B, M, 3) source points.
        dst: (B, M, 3) target points.
        weights: (B, M) non-negative weights (zero drops a pair), or None.
        with_scale: estimate the scale; otherwise s = 1.

    Returns:
        scale (B,), rotation (B, 3, 3), translation (B, 3), in the dtype of ``src``.
        Degenerate samples (collinear or all-zero weight) give scale 0 or NaN; callers
        filter them with a scale-bounds test.
    """
    # written for few dispatched ops (RANSAC refits call it on tiny batches): bmm for the
    # weighted sums, one det of U Vh (= det U · det Vh, ±1) for the reflection fix
    if weights is None:
        w = torch.full(src.shape[:2], 1.0 / src.shape[1], dtype=src.dtype, device=src.device)
    else:
        w = weights / weights.sum(dim=1, keepdim=True).clamp_min(1e-12)
    mu_s = torch.bmm(w[:, None], src)
    mu_d = torch.bmm(w[:, None], dst)
    xs = src - mu_s
    xd = dst - mu_d
    cov = torch.bmm((xd * w[..., None]).transpose(1, 2), xs)
    u, sig, vh = torch.linalg.svd(cov)
    rot = torch.bmm(u, vh)
    det = (torch.linalg.cross(rot[:, 0], rot[:, 1], dim=1) * rot[:, 2]).sum(dim=1)
    flip = torch.where(det < 0, -2.0, 0.0).to(src.dtype)  # d - 1 for d = sign(det), d = 1 at det 0
    rot = rot + flip[:, None, None] * (u[:, :, 2:] * vh[:, 2:, :])
    if with_scale:
        var_s = (w * (xs * xs).sum(dim=2)).sum(dim=1)
        scale = (sig.sum(dim=1) + flip * sig[:, 2]) / var_s.clamp_min(1e-12)
    else:
        scale = torch.ones_like(w[:, 0])
    trans = mu_d[:, 0] - scale[:, None] * torch.bmm(mu_s, rot.transpose(1, 2))[:, 0]
    return scale, rot, trans
