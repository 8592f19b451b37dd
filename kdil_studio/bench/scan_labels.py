"""Semantic keypoints of the shipped templates labelled on the scanned mugs and tools, by geometry.

The labels are the ground truth of the shipped ``templates/mug.json`` and ``tool.json``
(made on the simulated seen instances) matched on real scans: a cross-instance test.
They are computed from each scan's surface (:func:`kdil_studio.bench.scans.surface_points`,
the body frame: footprint centred, bottom at z = 0, metres) by the rules below, and stored
in :data:`LABELS_PATH` (``kdil-studio bench scan-labels`` rewrites it from the meshes, via
:func:`kdil_studio.bench.scans.labelled_surfaces`; a test checks the file against the rules).

Mug (names as in ``mug.json``):
  - axis: the xy centre of the base (points below 8 mm: the handle does not reach the
    table); the body radius ``r``: the 80th percentile distance from it at mid height;
  - handle: surface points farther than ``r + 6 mm`` from the axis (:func:`mug_handle_mask`);
    its azimuth ``a`` is that of their mean;
  - ``rim_*``: points of the top 5 mm of the wall nearest to azimuth ``a`` (rim_handle),
    ``a + 90°`` (rim_left: counter-clockwise seen from above, as in the shipped template),
    ``a + 180°`` (rim_opposite) and ``a - 90°`` (rim_right);
  - ``handle_top`` / ``handle_bottom``: the highest / lowest handle points within 1 cm of the
    handle's vertical mid-plane; ``handle_outer``: the handle point farthest from the axis.

Tool (names as in ``tool.json``): the long axis is the principal direction of the xy
footprint; the head is the end whose last third is wider. Along it, from the handle end
(0) to the head tip (1): ``handle_end`` (0.0), ``handle_mid`` (0.30), ``centre`` (0.52),
``neck`` (0.65), ``head_centre`` (0.84), ``head_tip`` (1.0), each the top surface point
nearest the axis at that fraction (the shipped template's fractions on its spatula);
``head_left`` / ``head_right``: the widest points of the head's slab at 0.78-0.84, left
= counter-clockwise of the handle-to-head direction seen from above. The fractions fit the
spatula's parts; on the fork and the spoon "neck" and "handle_mid" are only positions
along the handle, so the tool rows are reported but the handle-on-handle check is the mugs'.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from kdil_studio.io import atomic_write_json, read_json

LABELS_PATH = Path(__file__).with_name("scan_labels.json")
"""The stored labels: ``{"method": ..., "scans": {folder: {name: [x, y, z]}}}`` (body frame, metres)."""
MUG_NAMES = ("rim_handle", "rim_left", "rim_opposite", "rim_right", "handle_top", "handle_outer", "handle_bottom")
TOOL_NAMES = ("handle_end", "handle_mid", "centre", "neck", "head_centre", "head_tip", "head_left", "head_right")
HANDLE_MARGIN_M = 0.006
"""A mug surface point is on the handle when farther than the body radius plus this from the axis."""
_TOOL_FRACTIONS = {"handle_end": 0.0, "handle_mid": 0.30, "centre": 0.52, "neck": 0.65, "head_centre": 0.84,
                   "head_tip": 1.0}


def _mug_axis(points: np.ndarray) -> tuple[np.ndarray, float]:
    """(2,) xy of the mug's axis and its body radius, metres (see the module docstring)."""
    z = points[:, 2]
    base = points[z < 0.008, :2]  # the handle never reaches the table: the base is the wall's alone
    centre = 0.5 * (base.min(axis=0) + base.max(axis=0))
    ring = np.linalg.norm(points[np.abs(z - 0.5 * z.max()) < 0.01, :2] - centre, axis=1)
    return centre, float(np.percentile(ring, 80))


def mug_handle_mask(points: np.ndarray) -> np.ndarray:
    """(M,) bool: the mug surface points (M, 3) that belong to its handle (body frame)."""
    centre, radius = _mug_axis(points)
    return np.linalg.norm(points[:, :2] - centre, axis=1) > radius + HANDLE_MARGIN_M


def label_mug(points: np.ndarray) -> dict[str, np.ndarray]:
    """:data:`MUG_NAMES` -> (3,) float32 body-frame positions on a mug's surface points (M, 3)."""
    centre, radius = _mug_axis(points)
    rel = points[:, :2] - centre
    dist = np.linalg.norm(rel, axis=1)
    handle = dist > radius + HANDLE_MARGIN_M
    hv = rel[handle].mean(axis=0)
    a = np.arctan2(hv[1], hv[0])
    top = points[:, 2].max()
    rim = np.flatnonzero(~handle & (points[:, 2] > top - 0.005) & (dist > 0.8 * radius))
    out = {}
    for name, da in (("rim_handle", 0.0), ("rim_left", np.pi / 2), ("rim_opposite", np.pi), ("rim_right", -np.pi / 2)):
        want = np.array([np.cos(a + da), np.sin(a + da)])
        out[name] = points[rim[np.argmax(rel[rim] @ want)]]
    hidx = np.flatnonzero(handle)
    side = np.array([-np.sin(a), np.cos(a)])
    mid = hidx[np.abs(rel[hidx] @ side) < 0.01]
    out["handle_top"] = points[mid[np.argmax(points[mid, 2])]]
    out["handle_bottom"] = points[mid[np.argmin(points[mid, 2])]]
    out["handle_outer"] = points[hidx[np.argmax(dist[hidx])]]
    return {k: np.asarray(out[k], dtype=np.float32) for k in MUG_NAMES}


def label_tool(points: np.ndarray) -> dict[str, np.ndarray]:
    """:data:`TOOL_NAMES` -> (3,) float32 body-frame positions on a tool's surface points (M, 3)."""
    xy = points[:, :2] - points[:, :2].mean(axis=0)
    _, _, vt = np.linalg.svd(xy, full_matrices=False)
    axis = vt[0]
    s = xy @ axis
    lateral = xy @ np.array([-axis[1], axis[0]])
    lo, hi = s.min(), s.max()
    third = (hi - lo) / 3
    width_lo = np.ptp(lateral[s < lo + third])
    width_hi = np.ptp(lateral[s > hi - third])
    if width_lo > width_hi:  # the head is at the low end: flip so the handle is at 0
        axis, s, lateral, lo, hi = -axis, -s, -lateral, -hi, -lo
    frac = (s - lo) / (hi - lo)
    out = {}
    for name, f in _TOOL_FRACTIONS.items():
        near = np.flatnonzero(np.abs(frac - f) < 0.02) if 0 < f < 1 else np.flatnonzero(np.abs(frac - f) < 0.01)
        # the top surface point closest to the axis line at that fraction
        cost = np.abs(lateral[near]) - 0.5 * points[near, 2]
        out[name] = points[near[np.argmin(cost)]]
    slab = np.flatnonzero((frac > 0.78) & (frac < 0.84))
    out["head_left"] = points[slab[np.argmax(lateral[slab])]]  # lateral = counter-clockwise of the axis
    out["head_right"] = points[slab[np.argmin(lateral[slab])]]
    return {k: np.asarray(out[k], dtype=np.float32) for k in TOOL_NAMES}


def compute_labels(surfaces: dict[str, tuple[str, np.ndarray]]) -> dict:
    """The stored form of the labels of ``surfaces`` (folder -> (kind "mug" or "tool", (M, 3)
    body-frame surface points)); see the module docstring."""
    scans = {}
    for folder, (kind, pts) in surfaces.items():
        labels = label_mug(pts) if kind == "mug" else label_tool(pts)
        scans[folder] = {k: [round(float(x), 5) for x in v] for k, v in labels.items()}
    return {"method": "kdil_studio/bench/scan_labels.py (geometry rules in its docstring)", "scans": scans}


def write_labels(surfaces: dict[str, tuple[str, np.ndarray]], path: Path = LABELS_PATH) -> dict:
    """:func:`compute_labels` written to ``path`` atomically; returns them."""
    labels = compute_labels(surfaces)
    atomic_write_json(path, labels)
    return labels


def load_labels(path: Path = LABELS_PATH) -> dict[str, dict[str, np.ndarray]]:
    """folder -> keypoint name -> (3,) float32 body-frame label, from ``path``."""
    data = read_json(path, "scan labels")
    return {folder: {k: np.asarray(v, dtype=np.float32) for k, v in names.items()}
            for folder, names in data["scans"].items()}
