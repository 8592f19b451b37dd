"""Surface normals from depth images: the geometry input of kdil-dense (``DenseConfig.normals``).

Normals are computed on every :data:`STEP`-th pixel of each row and column (a quarter of
the pixels: the network's first convolution has stride 2 anyway; 640x480 costs about 5 ms
instead of 16). A normal is the cross product of the back-projected surface's differences
``radius`` (sub-sampled) pixels to either side, after the depth has been box-smoothed over
the same (2 radius + 1)² window (valid pixels only), so per-pixel sensor noise (about 2 mm
at 0.6 m, :func:`kdil_studio.sim.cameras.noise_std`) averages out before it is
differentiated. Normals are unit vectors in the camera frame (x right, y down, z
forward) turned to face the camera; they are 0 where the depth is invalid, where a
difference has no valid end, or where the window's depth has a standard deviation over
:data:`EDGE_STD` of it (an occluding edge, where smoothing would blend two surfaces).
"""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F

from kdil_studio.errors import InputError

STEP = 2
"""Normals are computed at pixels (STEP i, STEP j): a (ceil(H / STEP), ceil(W / STEP)) map."""
RADIUS = 2
"""Sub-sampled pixels to either side of the differences and half-width of the smoothing window
(a 10x10-pixel window and differences over 8 pixels of the full image)."""
EDGE_STD = 0.015
"""Standard deviation of the depth inside a window, as a share of the depth, beyond which the
pixel is treated as an occluding edge (9 mm at 0.6 m, where the sensor noise is about 2 mm and
two surfaces 3 cm apart give up to 15 mm; the noise grows as z², to 7 mm at 1.6 m)."""


def _box(x: torch.Tensor, radius: int) -> torch.Tensor:
    """(N, H, W) sums over the (2 radius + 1)² window of every pixel (zero outside), by cumulative sums."""
    k = 2 * radius + 1
    c = F.pad(x, (radius + 1, radius)).cumsum(2)
    x = c[..., k:] - c[..., :-k]
    c = F.pad(x.transpose(1, 2), (radius + 1, radius)).cumsum(2)
    return (c[..., k:] - c[..., :-k]).transpose(1, 2)


def normals_from_depth(depth: torch.Tensor, intrinsics: torch.Tensor, radius: int = RADIUS,
                       step: int = STEP) -> torch.Tensor:
    """(B, H, W) float depth in metres (0 or NaN = invalid) and (B, 4) float (fx, fy, cx, cy)
    in pixels -> (B, 3, ceil(H / step), ceil(W / step)) float32 unit camera-frame normals
    facing the camera at pixels (step i, step j), 0 where undefined (module docstring)."""
    if depth.ndim != 3 or intrinsics.shape != (depth.shape[0], 4):
        raise InputError(f"normals need (B, H, W) depth and (B, 4) intrinsics, got {tuple(depth.shape)} and "
                         f"{tuple(intrinsics.shape)}")
    depth, intrinsics = depth[:, ::step, ::step], intrinsics.double() / step  # pixel step i is u = step i
    valid = torch.isfinite(depth) & (depth > 0)
    z = torch.where(valid, depth.double(), torch.zeros((), dtype=torch.float64))  # float64: the sums of z²
    b, h, w = z.shape
    count, total, squares = _box(torch.cat([valid.double(), z, z * z]), radius).view(3, b, h, w)
    mean = total / count.clamp_min(1.0)
    ok = valid & (squares / count.clamp_min(1.0) - mean * mean < (EDGE_STD * mean) ** 2)
    fx, fy, cx, cy = (intrinsics[:, i].view(b, 1, 1) for i in range(4))
    u = torch.arange(w, dtype=torch.float64, device=z.device).view(1, 1, w)
    v = torch.arange(h, dtype=torch.float64, device=z.device).view(1, h, 1)
    # the smoothed surface (x, y, z) and where it is defined, read radius to either side
    surface = F.pad(torch.stack([(u - cx) / fx * mean, (v - cy) / fy * mean, mean, ok.double()], 1), (radius,) * 4)
    r = radius
    right, left = surface[:, :, r:r + h, 2 * r:], surface[:, :, r:r + h, :w]
    down, up = surface[:, :, 2 * r:, r:r + w], surface[:, :, :h, r:r + w]
    ends = (right[:, 3] * left[:, 3] * down[:, 3] * up[:, 3]) > 0
    (ax, ay, az), (bx, by, bz) = (right[:, :3] - left[:, :3]).unbind(1), (down[:, :3] - up[:, :3]).unbind(1)
    nx, ny, nz = ay * bz - az * by, az * bx - ax * bz, ax * by - ay * bx  # along u x along v
    length = torch.sqrt(nx * nx + ny * ny + nz * nz)
    x, y = surface[:, 0, r:r + h, r:r + w], surface[:, 1, r:r + h, r:r + w]
    sign = torch.where(nx * x + ny * y + nz * mean > 0, -1.0, 1.0).double()  # face the camera
    scale = torch.where(ok & ends & (length > 0), sign / length.clamp_min(1e-30), torch.zeros((), dtype=torch.float64))
    return torch.stack([nx * scale, ny * scale, nz * scale], 1).float()


def depth_normals(depth_m: np.ndarray, intrinsics: tuple[float, float, float, float]) -> np.ndarray:
    """(H, W) depth in metres (0 or NaN = invalid) and (fx, fy, cx, cy) -> (ceil(H / STEP),
    ceil(W / STEP), 3) float32 unit camera-frame normals (:func:`normals_from_depth`)."""
    z = torch.from_numpy(np.ascontiguousarray(depth_m, dtype=np.float32))[None]
    with torch.inference_mode():
        n = normals_from_depth(z, torch.tensor([intrinsics], dtype=torch.float32))
    return n[0].permute(1, 2, 0).contiguous().numpy()
