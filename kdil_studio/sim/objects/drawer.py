"""Procedural drawers: a fixed cabinet of boxes with one sliding drawer and a handle.

Drawer frame: origin at the cabinet's front-bottom centre, +x out of the front (the
drawer opens along +x), z up; the cabinet occupies x in [-depth, 0]. The sliding part is
the child body ``<name>/tray`` with slide joint ``<name>/slide`` (0 = closed). Keypoints
on the drawer front and handle move with the tray (``keypoint_bodies[name] == "tray"``);
they and :meth:`part_coordinates` use the closed configuration, i.e. tray points must be
expressed in the tray frame, which equals the object frame when closed.
"""

from __future__ import annotations

import numpy as np

from kdil_studio.sim.objects.base import ObjectInstance, box_geom, capsule_between, one_hot, rgba_str

HANDLE_TYPES = ("bar", "square_bar", "knob")
WOOD_DENSITY = 500.0
PANEL = 0.012  # cabinet panel thickness
GAP = 0.003  # clearance between drawer and cabinet


def make_drawer(name: str, params: dict) -> ObjectInstance:
    """A drawer instance; params: width, height, depth (cabinet), drawer_depth, handle_type,
    handle_length, handle_thickness (radius / half size), handle_standoff, rgba, front_rgba,
    handle_rgba."""
    p = dict(params)
    W, H, D, dd = p["width"], p["height"], p["depth"], p["drawer_depth"]
    kind = p["handle_type"]
    hlen, hth, so = p["handle_length"], p["handle_thickness"], p["handle_standoff"]
    rgba = tuple(p["rgba"])
    front_rgba = tuple(p.get("front_rgba", rgba))
    handle_rgba = tuple(p.get("handle_rgba", [0.7, 0.7, 0.72, 1.0]))
    t = PANEL
    # inner opening of the cabinet
    y_in, z_lo, z_hi = W / 2 - t, t, H - t
    fy = y_in - GAP  # half width of the drawer front
    fz0, fz1 = z_lo + GAP, z_hi - GAP
    hz = (fz0 + fz1) / 2  # handle height
    ft = 0.015  # front panel thickness

    def body_xml(prefix: str) -> str:
        g = [
            box_geom(f"{prefix}bottom", [-D / 2, 0, t / 2], [D / 2, W / 2, t / 2], rgba),
            box_geom(f"{prefix}top", [-D / 2, 0, H - t / 2], [D / 2, W / 2, t / 2], rgba),
            box_geom(f"{prefix}left", [-D / 2, W / 2 - t / 2, H / 2], [D / 2, t / 2, H / 2 - t], rgba),
            box_geom(f"{prefix}right", [-D / 2, -W / 2 + t / 2, H / 2], [D / 2, t / 2, H / 2 - t], rgba),
            box_geom(f"{prefix}back", [-D + t / 2, 0, H / 2], [t / 2, W / 2 - t, H / 2 - t], rgba),
        ]
        dens = f'density="{WOOD_DENSITY}"'
        wall = 0.006
        tray_h = (fz1 - fz0) * 0.7
        tr = [
            box_geom(f"{prefix}front", [-ft / 2, 0, (fz0 + fz1) / 2], [ft / 2, fy, (fz1 - fz0) / 2], front_rgba, extra=dens),
            box_geom(f"{prefix}tray_bottom", [-ft - dd / 2, 0, fz0 + wall / 2], [dd / 2, fy - 0.004, wall / 2], front_rgba, extra=dens),
            box_geom(f"{prefix}tray_left", [-ft - dd / 2, fy - 0.004 - wall / 2, fz0 + tray_h / 2], [dd / 2, wall / 2, tray_h / 2], front_rgba, extra=dens),
            box_geom(f"{prefix}tray_right", [-ft - dd / 2, -fy + 0.004 + wall / 2, fz0 + tray_h / 2], [dd / 2, wall / 2, tray_h / 2], front_rgba, extra=dens),
            box_geom(f"{prefix}tray_back", [-ft - dd + wall / 2, 0, fz0 + tray_h / 2], [wall / 2, fy - 0.004, tray_h / 2], front_rgba, extra=dens),
        ]
        hx = so  # handle grip axis position in front of the front panel
        hdens = 'density="2000"'
        if kind == "bar":
            for i, sy in enumerate((-1, 1)):
                tr.append(capsule_between(f"{prefix}handle_post{i}", [0, sy * hlen / 2 * 0.85, hz], [hx, sy * hlen / 2 * 0.85, hz],
                                          0.005, handle_rgba, hdens))
            tr.append(capsule_between(f"{prefix}handle_bar", [hx, -hlen / 2, hz], [hx, hlen / 2, hz], hth, handle_rgba, hdens))
        elif kind == "square_bar":
            for i, sy in enumerate((-1, 1)):
                tr.append(box_geom(f"{prefix}handle_post{i}", [hx / 2, sy * hlen / 2 * 0.85, hz], [hx / 2, 0.005, 0.005],
                                   handle_rgba, extra=hdens))
            tr.append(box_geom(f"{prefix}handle_bar", [hx, 0, hz], [hth, hlen / 2, hth], handle_rgba, extra=hdens))
        elif kind == "knob":
            tr.append(capsule_between(f"{prefix}handle_stem", [0, 0, hz], [hx, 0, hz], 0.006, handle_rgba, hdens))
            tr.append(f'<geom name="{prefix}handle_knob" type="sphere" pos="{hx:.5f} 0 {hz:.5f}" size="{hth:.5f}" '
                      f'rgba="{rgba_str(handle_rgba)}" {hdens}/>')
        else:
            raise ValueError(f"unknown handle type {kind!r}")
        travel = 0.8 * dd
        tray = (
            f'<body name="{prefix}tray"><joint name="{prefix}slide" type="slide" axis="1 0 0" '
            f'range="0 {travel:.5f}" damping="3" frictionloss="0.3" armature="0.05"/>' + "".join(tr) + "</body>"
        )
        return "".join(g) + tray

    half_len = 0.0 if kind == "knob" else hlen / 2
    kp = {
        "handle_centre": (np.array([so + hth, 0, hz]), "tray"),
        "handle_left": (np.array([so + hth, half_len, hz]), "tray"),
        "handle_right": (np.array([so + hth, -half_len, hz]), "tray"),
        "front_top_left": (np.array([0, fy, fz1]), "tray"),
        "front_top_right": (np.array([0, -fy, fz1]), "tray"),
        "front_bottom_left": (np.array([0, fy, fz0]), "tray"),
        "front_bottom_right": (np.array([0, -fy, fz0]), "tray"),
        "cabinet_top_left": (np.array([0, W / 2, H]), ""),
        "cabinet_top_right": (np.array([0, -W / 2, H]), ""),
    }
    p["travel"] = 0.8 * dd
    p["handle_z"] = hz

    def part_fn(pts: np.ndarray) -> np.ndarray:
        x, y, z = pts[:, 0], pts[:, 1], pts[:, 2]
        is_handle = x > 0.004
        is_front = (~is_handle) & (x > -ft - 0.002) & (np.abs(y) < fy + 0.001) & (z > fz0 - 0.001) & (z < fz1 + 0.001)
        part = np.where(is_handle, 2, np.where(is_front, 1, 0))
        cab = np.stack([2 * (x + D) / D - 1, y / (W / 2), 2 * z / H - 1], 1)
        front = np.stack([x / ft, y / fy, 2 * (z - fz0) / (fz1 - fz0) - 1], 1)
        hl = max(hlen / 2, hth)
        handle = np.stack([y / hl, (z - hz) / (hth * 2), x / (so + hth) * 2 - 1], 1)
        coords = np.where((part == 2)[:, None], handle, np.where((part == 1)[:, None], front, cab))
        return np.concatenate([one_hot(part, 3), coords], axis=1)

    return ObjectInstance(
        name=name, category="drawer", params=p, rgba=rgba, body_xml=body_xml,
        keypoints={k: v[0].astype(np.float32) for k, v in kp.items()},
        keypoint_bodies={k: v[1] for k, v in kp.items()},
        part_names=("cabinet", "front", "handle"), part_fn=part_fn, free=False,
    )


def random_drawer_params(rng: np.random.Generator) -> dict:
    import colorsys

    kind = str(rng.choice(HANDLE_TYPES))
    depth = rng.uniform(0.24, 0.32)
    p = {
        "width": rng.uniform(0.24, 0.36),
        "height": rng.uniform(0.14, 0.20),
        "depth": depth,
        "drawer_depth": depth - rng.uniform(0.03, 0.06),
        "handle_type": kind,
        "handle_length": rng.uniform(0.08, 0.14),
        "handle_thickness": rng.uniform(0.012, 0.016) if kind == "knob" else rng.uniform(0.006, 0.009),
        "handle_standoff": rng.uniform(0.030, 0.040),
        "rgba": [*colorsys.hsv_to_rgb(rng.uniform(), rng.uniform(0.1, 0.6), rng.uniform(0.4, 0.9)), 1.0],
        "front_rgba": [*colorsys.hsv_to_rgb(rng.uniform(), rng.uniform(0.1, 0.6), rng.uniform(0.4, 0.9)), 1.0],
    }
    return {k: (float(v) if isinstance(v, (np.floating, float)) else v) for k, v in p.items()}


DRAWER_PRESETS: dict[str, dict] = {
    "drawer_oak_bar": dict(width=0.30, height=0.16, depth=0.28, drawer_depth=0.24, handle_type="bar",
                           handle_length=0.11, handle_thickness=0.007, handle_standoff=0.035,
                           rgba=[0.62, 0.45, 0.28, 1.0], front_rgba=[0.70, 0.52, 0.33, 1.0]),
    "drawer_white_knob": dict(width=0.26, height=0.15, depth=0.26, drawer_depth=0.22, handle_type="knob",
                              handle_length=0.0, handle_thickness=0.014, handle_standoff=0.032,
                              rgba=[0.92, 0.92, 0.90, 1.0], front_rgba=[0.85, 0.88, 0.92, 1.0],
                              handle_rgba=[0.20, 0.20, 0.22, 1.0]),
    "drawer_blue_square": dict(width=0.36, height=0.19, depth=0.31, drawer_depth=0.27, handle_type="square_bar",
                               handle_length=0.14, handle_thickness=0.0075, handle_standoff=0.038,
                               rgba=[0.25, 0.35, 0.60, 1.0], front_rgba=[0.30, 0.45, 0.75, 1.0],
                               handle_rgba=[0.85, 0.75, 0.30, 1.0]),
}
