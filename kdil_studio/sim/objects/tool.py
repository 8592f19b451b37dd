"""Procedural kitchen tools (spoon, fork, scraper, spatula) and the utensil holder.

Tool frame: origin at the middle of the tool's length on the table, x along the tool
from the handle end (x = -L/2) to the head tip (x = +L/2), z up; the tool lies flat.
The handle is a box, the head is built from boxes (fork, scraper, spatula) or a flat
ellipsoid (spoon).
"""

from __future__ import annotations

import colorsys

import numpy as np

from kdil_studio.sim.objects.base import ObjectInstance, box_geom, one_hot, rgba_str, ring_of_boxes

TOOL_DENSITY = 900.0
HEAD_TYPES = ("spoon", "fork", "scraper", "spatula")


def tool_length(p: dict) -> float:
    return p["handle_length"] + p["head_length"]


def make_tool(name: str, params: dict) -> ObjectInstance:
    """A tool instance; ``params``: handle_length/width/thickness, head_type, head_length/width/thickness, rgba, head_rgba."""
    p = dict(params)
    L = tool_length(p)
    lh, wh, th = p["handle_length"], p["handle_width"], p["handle_thickness"]
    hl, hw, ht = p["head_length"], p["head_width"], p["head_thickness"]
    x_end = -L / 2
    neck = x_end + lh
    rgba = tuple(p["rgba"])
    head_rgba = tuple(p.get("head_rgba", [0.75, 0.75, 0.78, 1.0]))
    kind = p["head_type"]

    def body_xml(prefix: str) -> str:
        dens = f'density="{TOOL_DENSITY}"'
        g = [box_geom(f"{prefix}handle", [x_end + lh / 2, 0, th / 2], [lh / 2, wh / 2, th / 2], rgba, extra=dens)]
        if kind == "spoon":
            g.append(
                f'<geom name="{prefix}head" type="ellipsoid" pos="{neck + hl / 2:.5f} 0 {ht / 2:.5f}" '
                f'size="{hl / 2:.5f} {hw / 2:.5f} {ht / 2:.5f}" rgba="{rgba_str(head_rgba)}" {dens}/>'
            )
            # a short neck so the bowl is attached to the handle
            g.append(box_geom(f"{prefix}neck", [neck + 0.01, 0, ht / 2], [0.012, wh / 4, ht / 2], head_rgba, extra=dens))
        elif kind == "fork":
            root = 0.35 * hl
            g.append(box_geom(f"{prefix}head", [neck + root / 2, 0, ht / 2], [root / 2, hw / 2, ht / 2], head_rgba, extra=dens))
            n_t = 4
            tine_w = hw / (2 * n_t - 1)
            for i in range(n_t):
                y = -hw / 2 + tine_w / 2 + i * 2 * tine_w
                g.append(box_geom(f"{prefix}tine{i}", [neck + root + (hl - root) / 2, y, ht / 2],
                                  [(hl - root) / 2, tine_w / 2, ht / 2], head_rgba, extra=dens))
        elif kind == "scraper":
            g.append(box_geom(f"{prefix}head", [neck + hl / 2, 0, ht / 2], [hl / 2, hw / 2, ht / 2], head_rgba, extra=dens))
        elif kind == "spatula":
            nl = 0.3 * hl
            g.append(box_geom(f"{prefix}neck", [neck + nl / 2, 0, ht / 2], [nl / 2, wh / 3, ht / 2], head_rgba, extra=dens))
            g.append(box_geom(f"{prefix}head", [neck + nl + (hl - nl) / 2, 0, ht / 2],
                              [(hl - nl) / 2, hw / 2, ht / 2], head_rgba, extra=dens))
        else:
            raise ValueError(f"unknown head type {kind!r}")
        return "".join(g)

    keypoints = {
        "handle_end": np.array([x_end, 0, th / 2]),
        "handle_mid": np.array([x_end + lh / 2, 0, th]),
        "centre": np.array([0.0, 0, th if 0.0 < neck else ht / 2]),
        "neck": np.array([neck, 0, th / 2]),
        "head_centre": np.array([neck + hl / 2, 0, ht / 2]),
        "head_tip": np.array([L / 2, 0, ht / 2]),
        "head_left": np.array([neck + hl / 2, hw / 2, ht / 2]),
        "head_right": np.array([neck + hl / 2, -hw / 2, ht / 2]),
    }

    def part_fn(pts: np.ndarray) -> np.ndarray:
        is_head = pts[:, 0] > neck + 1e-6
        handle_c = np.stack([2 * (pts[:, 0] - x_end) / lh - 1, pts[:, 1] / (wh / 2), 2 * pts[:, 2] / th - 1], 1)
        head_c = np.stack([2 * (pts[:, 0] - neck) / hl - 1, pts[:, 1] / (hw / 2), 2 * pts[:, 2] / ht - 1], 1)
        coords = np.where(is_head[:, None], head_c, handle_c)
        return np.concatenate([one_hot(is_head.astype(int), 2), coords], axis=1)

    return ObjectInstance(
        name=name, category="tool", params=p, rgba=rgba, body_xml=body_xml,
        keypoints={k: v.astype(np.float32) for k, v in keypoints.items()},
        keypoint_bodies={k: "" for k in keypoints}, part_names=("handle", "head"), part_fn=part_fn,
        free=True,
    )


def random_tool_params(rng: np.random.Generator) -> dict:
    kind = str(rng.choice(HEAD_TYPES))
    hue = rng.uniform()
    head_w = {"spoon": (0.035, 0.045), "fork": (0.025, 0.032), "scraper": (0.045, 0.060),
              "spatula": (0.050, 0.065)}[kind]
    p = {
        "head_type": kind,
        "handle_length": rng.uniform(0.105, 0.135),
        "handle_width": rng.uniform(0.016, 0.024),
        "handle_thickness": rng.uniform(0.013, 0.018),
        "head_length": rng.uniform(0.055, 0.080),
        "head_width": rng.uniform(*head_w),
        "head_thickness": rng.uniform(0.004, 0.008) if kind != "spoon" else rng.uniform(0.010, 0.014),
        "rgba": [*colorsys.hsv_to_rgb(hue, rng.uniform(0.4, 0.9), rng.uniform(0.4, 0.9)), 1.0],
        "head_rgba": [*colorsys.hsv_to_rgb(rng.uniform(), rng.uniform(0.0, 0.5), rng.uniform(0.5, 0.9)), 1.0],
    }
    return {k: (float(v) if isinstance(v, (np.floating, float)) else v) for k, v in p.items()}


TOOL_PRESETS: dict[str, dict] = {
    "tool_spatula_black": dict(head_type="spatula", handle_length=0.120, handle_width=0.020,
                               handle_thickness=0.015, head_length=0.070, head_width=0.055,
                               head_thickness=0.005, rgba=[0.10, 0.10, 0.10, 1.0],
                               head_rgba=[0.15, 0.15, 0.15, 1.0]),
    "tool_spoon_wood": dict(head_type="spoon", handle_length=0.125, handle_width=0.018,
                            handle_thickness=0.014, head_length=0.065, head_width=0.040,
                            head_thickness=0.012, rgba=[0.70, 0.50, 0.28, 1.0],
                            head_rgba=[0.72, 0.52, 0.30, 1.0]),
    "tool_fork_blue": dict(head_type="fork", handle_length=0.115, handle_width=0.021,
                           handle_thickness=0.016, head_length=0.060, head_width=0.028,
                           head_thickness=0.004, rgba=[0.15, 0.30, 0.80, 1.0],
                           head_rgba=[0.80, 0.80, 0.82, 1.0]),
    "tool_scraper_red": dict(head_type="scraper", handle_length=0.110, handle_width=0.023,
                             handle_thickness=0.017, head_length=0.055, head_width=0.058,
                             head_thickness=0.006, rgba=[0.85, 0.15, 0.12, 1.0],
                             head_rgba=[0.95, 0.95, 0.95, 1.0]),
    "tool_spatula_green": dict(head_type="spatula", handle_length=0.132, handle_width=0.017,
                               handle_thickness=0.013, head_length=0.078, head_width=0.064,
                               head_thickness=0.004, rgba=[0.20, 0.65, 0.30, 1.0],
                               head_rgba=[0.90, 0.90, 0.30, 1.0]),
}


HOLDER_PARAMS = dict(radius=0.045, wall=0.005, height=0.090, base=0.008, rgba=[0.30, 0.50, 0.65, 1.0])


def make_holder(name: str = "holder", params: dict | None = None) -> ObjectInstance:
    """The utensil holder: a fixed open cylinder (outer radius 4.5 cm, 9 cm tall)."""
    p = dict(HOLDER_PARAMS if params is None else params)
    R, wall, H, base = p["radius"], p["wall"], p["height"], p["base"]

    def body_xml(prefix: str) -> str:
        g = [f'<geom name="{prefix}base" type="cylinder" pos="0 0 {base / 2:.5f}" size="{R:.5f} {base / 2:.5f}" '
             f'rgba="{rgba_str(p["rgba"])}"/>']
        g += ring_of_boxes(f"{prefix}wall", R, wall, base / 2, H, 16, p["rgba"])
        return "".join(g)

    rr = R - wall / 2
    keypoints = {
        "rim_centre": np.array([0, 0, H]),
        "base_centre": np.array([0, 0, base]),
        "rim_px": np.array([rr, 0, H]),
        "rim_py": np.array([0, rr, H]),
        "rim_nx": np.array([-rr, 0, H]),
        "rim_ny": np.array([0, -rr, H]),
    }

    def part_fn(pts):
        coords = np.stack([pts[:, 0] / R, pts[:, 1] / R, 2 * pts[:, 2] / H - 1], axis=1)
        return np.concatenate([np.ones((len(pts), 1)), coords], axis=1)

    return ObjectInstance(
        name=name, category="holder", params=p, rgba=tuple(p["rgba"]), body_xml=body_xml,
        keypoints={k: v.astype(np.float32) for k, v in keypoints.items()},
        keypoint_bodies={k: "" for k in keypoints}, part_names=("holder",), part_fn=part_fn,
        free=False,
    )
