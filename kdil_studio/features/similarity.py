"""Similarity heatmaps: how much each cloud point looks like one feature, and colors for it.

The similarity of feature f to g is ``s = 1 - ||f^ - g^|| / 2`` with f^ = f / ||f||:
the L2 distance between unit vectors (the paper's ``dis`` in top-1 and template
matching) mapped from [0, 2] to [1, 0]. So s = 1 for the same direction, 0.5 for
orthogonal, 0 for opposite, and sorting by s is sorting by matching distance. (It
equals ``1 - sqrt((1 - cos) / 2)``; the distance is computed from differences, not
from cos, so s is exact to ~1e-7 near 1.)
"""

from __future__ import annotations

import cv2
import numpy as np

from kdil_studio.errors import InputError
from kdil_studio.geometry.cloud import SemanticCloud, unit_rows

CHUNK = 16384
"""Rows per block of the distance computation (bounds temporaries to CHUNK x D floats)."""
COLORMAPS = {"turbo": cv2.COLORMAP_TURBO, "viridis": cv2.COLORMAP_VIRIDIS}
"""Colormap name -> OpenCV's 256-entry LUT id."""


def similarity(feature: np.ndarray, cloud_or_features: SemanticCloud | np.ndarray) -> np.ndarray:
    """(N,) float32 in [0, 1]: ``1 - ||f^ - g_i^|| / 2`` for every point i.

    Args:
        feature: (D,) query feature (e.g. a template keypoint's), any nonzero length.
        cloud_or_features: a cloud with (N, D) features, or the (N, D) features.
            A zero row has no direction; it scores 0.5 (distance 1).
    """
    if isinstance(cloud_or_features, SemanticCloud):
        if cloud_or_features.features is None:
            raise InputError("the cloud has no features; lift it with a feature map first")
        cloud_or_features = cloud_or_features.features
    g = np.asarray(cloud_or_features, dtype=np.float32)
    f = np.asarray(feature, dtype=np.float32)
    if f.ndim != 1 or g.ndim != 2 or g.shape[1] != f.shape[0]:
        raise InputError(f"need feature (D,) and features (N, D) of one D, got {f.shape} and {g.shape}")
    if not np.all(np.isfinite(f)) or not np.any(f):
        raise InputError("the query feature must be finite and nonzero")
    f_unit = unit_rows(f[None])[0]
    out = np.empty(len(g), dtype=np.float32)
    for start in range(0, len(g), CHUNK):
        diff = unit_rows(g[start : start + CHUNK]) - f_unit
        out[start : start + CHUNK] = np.sqrt(np.einsum("nd,nd->n", diff, diff))
    return np.clip(1 - out / 2, 0, 1, out=out)


def colormap(values: np.ndarray, name: str = "turbo") -> np.ndarray:
    """(N, 3) uint8 RGB colors of (N,) values in [0, 1] (clipped; 256 levels, round half up).

    ``"turbo"``: 0 -> dark blue (48, 18, 59), 1 -> dark red (122, 4, 3);
    ``"viridis"``: 0 -> purple (68, 1, 84), 1 -> yellow (253, 231, 37).
    """
    if name not in COLORMAPS:
        raise InputError(f"unknown colormap {name!r}; known: {', '.join(sorted(COLORMAPS))}")
    values = np.asarray(values)
    if values.ndim != 1 or not np.all(np.isfinite(values)):
        raise InputError(f"values must be a finite (N,) array, got shape {values.shape}")
    if len(values) == 0:
        return np.zeros((0, 3), dtype=np.uint8)
    levels = np.floor(np.clip(values.astype(np.float32), 0, 1) * 255 + 0.5).astype(np.uint8)
    return cv2.applyColorMap(levels[:, None], COLORMAPS[name])[:, 0, ::-1].copy()
