"""Procedural mugs (wall ring of boxes + cylinder base + capsule handle) and the coaster.

Mug frame: origin at the base centre on the table, z up, handle in the +x half plane
(the handle lies in the xz plane). The handle centre line runs from the top attachment
(s = 0) to the bottom attachment (s = 1); it is built from capsules, so the opening
between handle and wall stays open for collisions (no convex hull).
"""

from __future__ import annotations

import colorsys

import numpy as np

from kdil_studio.sim.objects.base import (
    ObjectInstance,
    capsule_between,
    one_hot,
    rgba_str,
    ring_of_boxes,
)

MUG_DENSITY = 1500.0  # kg/m^3: a 0.25 kg mug for the classic size
HANDLE_SHAPES = ("arc", "square", "ear")
N_WALL_BOXES = 20


def handle_centerline(params: dict, n: int = 65) -> np.ndarray:
    """(n, 3) points of the handle centre line from the top (s=0) to the bottom (s=1)."""
    r = params["radius"]
    reach = params["handle_reach"]
    hh = params["handle_height"]
    zc = params["handle_z"]
    embed = params["wall"] * 0.5  # attachments sink into the wall: no gap
    shape = params["handle_shape"]
    t = np.linspace(0.0, 1.0, n)
    if shape == "arc":
        a = np.pi * t
        x = r - embed + (reach + embed) * np.sin(a)
        z = zc + hh / 2 * np.cos(a)
    elif shape == "ear":
        a = np.pi * t
        # outer point high, bottom tucked in: an "ear" / D-shape leaning up
        x = r - embed + (reach + embed) * np.sin(a) * (1.0 - 0.35 * t)
        z = zc + hh / 2 * np.cos(a) + 0.15 * hh * np.sin(a)
    elif shape == "square":
        corner = [
            (r - embed, zc + hh / 2),
            (r + reach, zc + hh / 2),
            (r + reach, zc - hh / 2),
            (r - embed, zc - hh / 2),
        ]
        seg = np.array(corner)
        lengths = np.linalg.norm(np.diff(seg, axis=0), axis=1)
        cum = np.concatenate([[0.0], np.cumsum(lengths)]) / lengths.sum()
        x = np.interp(t, cum, seg[:, 0])
        z = np.interp(t, cum, seg[:, 1])
    else:
        raise ValueError(f"unknown handle shape {shape!r}")
    return np.stack([x, np.zeros_like(x), z], axis=1)


def _resample_arclength(line: np.ndarray, n: int) -> np.ndarray:
    seg = np.linalg.norm(np.diff(line, axis=0), axis=1)
    cum = np.concatenate([[0.0], np.cumsum(seg)]) / seg.sum()
    t = np.linspace(0, 1, n)
    return np.stack([np.interp(t, cum, line[:, k]) for k in range(3)], axis=1)


def _capsule_points(params: dict) -> np.ndarray:
    if params["handle_shape"] == "square":
        r, reach, hh, zc = (params[k] for k in ("radius", "handle_reach", "handle_height", "handle_z"))
        e = params["wall"] * 0.5
        return np.array(
            [[r - e, 0, zc + hh / 2], [r + reach, 0, zc + hh / 2],
             [r + reach, 0, zc - hh / 2], [r - e, 0, zc - hh / 2]]
        )
    return _resample_arclength(handle_centerline(params, 129), 8)


def _project_polyline(points: np.ndarray, line: np.ndarray):
    """Closest point on a polyline: (s in [0,1] by arclength, foot (N,3), tangent (N,3))."""
    a, b = line[:-1], line[1:]
    ab = b - a
    seg_len = np.linalg.norm(ab, axis=1)
    cum = np.concatenate([[0.0], np.cumsum(seg_len)])
    ap = points[:, None, :] - a[None]
    u = np.clip(np.einsum("nsk,sk->ns", ap, ab) / np.maximum(seg_len**2, 1e-12), 0, 1)
    foot = a[None] + u[..., None] * ab[None]
    d = np.linalg.norm(points[:, None, :] - foot, axis=2)
    j = np.argmin(d, axis=1)
    idx = np.arange(points.shape[0])
    s = (cum[j] + u[idx, j] * seg_len[j]) / cum[-1]
    tangent = ab[j] / np.maximum(seg_len[j, None], 1e-12)
    return s, foot[idx, j], tangent, d[idx, j]


def make_mug(name: str, params: dict) -> ObjectInstance:
    """A mug instance from a parameter dict (see :func:`random_mug_params` for ranges)."""
    p = dict(params)
    p.setdefault("handle_z", p["height"] * 0.55)
    r, h, wall, base = p["radius"], p["height"], p["wall"], p["base"]
    rgba = tuple(p["rgba"])
    handle_rgba = tuple(p.get("handle_rgba", rgba))
    thick = p["handle_thickness"]

    def body_xml(prefix: str) -> str:
        dens = f'density="{MUG_DENSITY}"'
        geoms = [
            f'<geom name="{prefix}base" type="cylinder" pos="0 0 {base / 2:.5f}" '
            f'size="{r:.5f} {base / 2:.5f}" rgba="{rgba_str(rgba)}" {dens}/>'
        ]
        geoms += ring_of_boxes(f"{prefix}wall", r, wall, base * 0.5, h, N_WALL_BOXES, rgba, dens)
        pts = _capsule_points(p)
        for i in range(len(pts) - 1):
            geoms.append(capsule_between(f"{prefix}handle{i}", pts[i], pts[i + 1], thick, handle_rgba, dens))
        return "".join(geoms)

    line = handle_centerline(p)
    rim_r = r - wall / 2

    def at_s(s: float) -> np.ndarray:
        return _resample_arclength(line, 201)[int(round(s * 200))]

    keypoints = {
        "base_centre": np.array([0.0, 0.0, 0.0]),
        "rim_handle": np.array([rim_r, 0.0, h]),
        "rim_left": np.array([0.0, rim_r, h]),
        "rim_opposite": np.array([-rim_r, 0.0, h]),
        "rim_right": np.array([0.0, -rim_r, h]),
        "handle_top": at_s(0.15),
        "handle_outer": at_s(0.5),
        "handle_bottom": at_s(0.85),
    }
    keypoints = {k: v.astype(np.float32) for k, v in keypoints.items()}

    def part_fn(pts: np.ndarray) -> np.ndarray:
        s, foot, tangent, dist = _project_polyline(pts, line)
        d_handle = dist - thick
        rho = np.linalg.norm(pts[:, :2], axis=1)
        d_body = np.sqrt(
            np.maximum(rho - r, 0) ** 2 + np.maximum(np.maximum(-pts[:, 2], pts[:, 2] - h), 0) ** 2
        )
        is_handle = d_handle < d_body - 1e-4
        y = np.array([0.0, 1.0, 0.0])
        normal = np.cross(tangent, y)
        off = pts - foot
        handle_c = np.stack(
            [2 * s - 1, np.einsum("nk,nk->n", off, normal) / thick, off[:, 1] / thick], axis=1
        )
        body_c = np.stack([pts[:, 0] / r, pts[:, 1] / r, 2 * pts[:, 2] / h - 1], axis=1)
        coords = np.where(is_handle[:, None], handle_c, body_c)
        return np.concatenate([one_hot(is_handle.astype(int), 2), coords], axis=1)

    return ObjectInstance(
        name=name,
        category="mug",
        params={k: (list(v) if isinstance(v, tuple) else v) for k, v in p.items()},
        rgba=rgba,
        body_xml=body_xml,
        keypoints=keypoints,
        keypoint_bodies={k: "" for k in keypoints},
        part_names=("body", "handle"),
        part_fn=part_fn,
        free=True,
    )


def _rgba_hsv(h: float, s: float, v: float) -> list:
    return [*colorsys.hsv_to_rgb(h % 1.0, s, v), 1.0]


def random_mug_params(rng: np.random.Generator) -> dict:
    """Fresh mug parameters drawn from the category's ranges."""
    radius = rng.uniform(0.032, 0.050)
    height = rng.uniform(0.075, 0.120)
    hue = rng.uniform()
    p = {
        "radius": radius,
        "height": height,
        "wall": rng.uniform(0.004, 0.008),
        "base": rng.uniform(0.006, 0.010),
        "handle_shape": str(rng.choice(HANDLE_SHAPES)),
        "handle_reach": rng.uniform(0.022, 0.034),
        "handle_height": rng.uniform(0.45, 0.65) * height,
        "handle_thickness": rng.uniform(0.005, 0.008),
        "rgba": _rgba_hsv(hue, rng.uniform(0.2, 0.9), rng.uniform(0.4, 0.95)),
    }
    p["handle_z"] = height * rng.uniform(0.5, 0.6)
    if rng.uniform() < 0.3:
        p["handle_rgba"] = _rgba_hsv(hue + 0.5, 0.7, 0.8)
    return {k: (float(v) if isinstance(v, (np.floating, float)) else v) for k, v in p.items()}


MUG_PRESETS: dict[str, dict] = {
    # the one training ("seen") mug
    "mug_classic": dict(radius=0.040, height=0.095, wall=0.005, base=0.008, handle_shape="arc",
                        handle_reach=0.028, handle_height=0.055, handle_thickness=0.0065,
                        rgba=[0.92, 0.92, 0.88, 1.0]),
    "mug_tall_red": dict(radius=0.035, height=0.118, wall=0.0045, base=0.008, handle_shape="square",
                         handle_reach=0.026, handle_height=0.065, handle_thickness=0.0060,
                         rgba=[0.80, 0.12, 0.10, 1.0]),
    "mug_wide_green": dict(radius=0.048, height=0.080, wall=0.006, base=0.009, handle_shape="ear",
                           handle_reach=0.030, handle_height=0.045, handle_thickness=0.0070,
                           rgba=[0.20, 0.60, 0.25, 1.0]),
    "mug_small_yellow": dict(radius=0.033, height=0.076, wall=0.004, base=0.007, handle_shape="arc",
                             handle_reach=0.023, handle_height=0.040, handle_thickness=0.0055,
                             rgba=[0.95, 0.80, 0.15, 1.0]),
    "mug_thick_black": dict(radius=0.043, height=0.100, wall=0.008, base=0.010, handle_shape="square",
                            handle_reach=0.030, handle_height=0.058, handle_thickness=0.0080,
                            rgba=[0.12, 0.12, 0.14, 1.0], handle_rgba=[0.85, 0.45, 0.10, 1.0]),
    "mug_ear_purple": dict(radius=0.038, height=0.108, wall=0.005, base=0.008, handle_shape="ear",
                           handle_reach=0.032, handle_height=0.060, handle_thickness=0.0065,
                           rgba=[0.50, 0.25, 0.70, 1.0]),
}


COASTER_PARAMS = dict(radius=0.062, height=0.006, rgba=[0.55, 0.38, 0.22, 1.0])


def make_coaster(name: str = "coaster", params: dict | None = None) -> ObjectInstance:
    """The coaster: a fixed cork disc (radius 6.2 cm, 6 mm thick) the mug must stand on."""
    p = dict(COASTER_PARAMS if params is None else params)
    R, H = p["radius"], p["height"]

    def body_xml(prefix: str) -> str:
        return (
            f'<geom name="{prefix}disc" type="cylinder" pos="0 0 {H / 2:.5f}" size="{R:.5f} {H / 2:.5f}" '
            f'rgba="{rgba_str(p["rgba"])}" friction="1.0 0.01 0.0001"/>'
        )

    keypoints = {
        "centre": np.array([0, 0, H]),
        "edge_px": np.array([R, 0, H]),
        "edge_py": np.array([0, R, H]),
        "edge_nx": np.array([-R, 0, H]),
        "edge_ny": np.array([0, -R, H]),
    }

    def part_fn(pts):
        coords = np.stack([pts[:, 0] / R, pts[:, 1] / R, 2 * pts[:, 2] / H - 1], axis=1)
        return np.concatenate([np.ones((len(pts), 1)), coords], axis=1)

    return ObjectInstance(
        name=name, category="coaster", params=p, rgba=tuple(p["rgba"]), body_xml=body_xml,
        keypoints={k: v.astype(np.float32) for k, v in keypoints.items()},
        keypoint_bodies={k: "" for k in keypoints}, part_names=("coaster",), part_fn=part_fn,
        free=False,
    )


