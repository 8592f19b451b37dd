"""Scan keypoint labels: the geometry rules on shapes with a known answer, and the stored file."""

from __future__ import annotations

import numpy as np
import pytest

from kdil_studio.bench import scan_labels as sl
from kdil_studio.bench import scans


def _mug(handle_azimuth: float, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Surface points of a 4 cm radius, 9 cm tall mug (axis at (0.01, -0.02)) with a handle arc, and its handle mask."""
    axis = np.array([0.01, -0.02])
    a, z = rng.uniform(0, 2 * np.pi, 20000), rng.uniform(0, 0.09, 20000)
    wall = np.c_[axis + 0.04 * np.c_[np.cos(a), np.sin(a)], z]
    r, base_a = 0.04 * np.sqrt(rng.random(3000)), rng.uniform(0, 2 * np.pi, 3000)
    base = np.c_[axis + r[:, None] * np.c_[np.cos(base_a), np.sin(base_a)], np.zeros(3000)]
    t = rng.uniform(-np.pi / 2, np.pi / 2, 3000)
    d = np.array([np.cos(handle_azimuth), np.sin(handle_azimuth)])
    out = 0.04 + 0.028 * np.cos(t)
    handle = np.c_[axis + out[:, None] * d + rng.normal(0, 0.002, (3000, 1)) * np.array([-d[1], d[0]]),
                   0.047 + 0.03 * np.sin(t)]
    pts = np.concatenate([wall, base, handle]).astype(np.float32)
    return pts, np.r_[np.zeros(23000, bool), np.ones(3000, bool)]


@pytest.mark.parametrize("azimuth", [0.7, -2.0])
def test_mug_labels_follow_the_handle(azimuth):
    pts, truth = _mug(azimuth, np.random.default_rng(1))
    mask = sl.mug_handle_mask(pts)
    assert np.mean(mask[truth]) > 0.8 and np.mean(mask[~truth]) < 0.01  # its roots (< 6 mm out) count as wall
    lab = sl.label_mug(pts)
    axis = np.array([0.01, -0.02])

    def az(p):
        return np.arctan2(p[1] - axis[1], p[0] - axis[0])

    for name, offset in (("rim_handle", 0), ("rim_left", np.pi / 2), ("rim_opposite", np.pi), ("rim_right", -np.pi / 2)):
        gap = np.angle(np.exp(1j * (az(lab[name]) - azimuth - offset)))
        assert abs(gap) < np.radians(6), name
        assert lab[name][2] > 0.085
    assert lab["handle_top"][2] > 0.07 and lab["handle_bottom"][2] < 0.025
    assert np.linalg.norm(lab["handle_outer"][:2] - axis) > 0.065
    assert abs(np.angle(np.exp(1j * (az(lab["handle_outer"]) - azimuth)))) < np.radians(10)


def test_tool_labels_run_from_handle_to_the_wide_head():
    rng = np.random.default_rng(2)
    x = rng.uniform(-0.10, 0.10, 30000)
    half_width = np.where(x < -0.04, 0.03, 0.008)  # the head (wide) at -x
    y = rng.uniform(-1, 1, x.size) * half_width
    pts = np.c_[x, y, rng.uniform(0, 0.01, x.size)].astype(np.float32)
    lab = sl.label_tool(pts)
    assert lab["handle_end"][0] > 0.095 and lab["head_tip"][0] < -0.095
    assert abs(lab["centre"][0] - (0.10 - 0.52 * 0.2)) < 0.006
    # left = counter-clockwise of the handle-to-head direction (-x) seen from above: -y
    assert lab["head_left"][1] < -0.025 and lab["head_right"][1] > 0.025


@pytest.mark.skipif(scans.meshes_root() is None, reason=f"no meshes at {scans.MESHES_DIR}")
def test_stored_labels_are_the_rules_on_the_scans():
    stored = sl.load_labels()
    fresh = sl.compute_labels(scans.labelled_surfaces())["scans"]
    assert set(stored) == set(fresh) == {s.folder for s in scans.SCANS if s.kind in ("mug", "tool")}
    for folder, names in fresh.items():
        for name, p in names.items():
            assert np.allclose(stored[folder][name], p, atol=1e-4), (folder, name)
