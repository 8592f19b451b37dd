"""Training data for kdil-dense: randomised renders with per-cell ground-truth part coordinates.

Each *scene* holds one freshly randomised instance of a category (never a named
seen/unseen instance), with randomised part colors, table texture, floor color,
lighting and 0-3 distractor primitives; a drawer's tray is randomly opened. Several
random cameras (distance, elevation, azimuth, focal length, roll) look at it; every view
is rendered at 640x480 (the rig's size and focal range, so object scale matches
deployment) and cropped around the object.

Labels live on the network's stride-4 grid: cell (i, j) of a crop is the pixel
(4 j + 2, 4 i + 2) (crop offsets are multiples of 4, so cells line up with the full
frame's feature cells). Per cell: the part index (-1 = not the object), the three
normalised within-part coordinates of :meth:`ObjectInstance.part_coordinates` computed
from the depth-unprojected surface point expressed in the frame of the body its geom
belongs to (for a drawer's tray geoms: the tray frame, which is what part coordinates
expect), and the base-frame point (NaN where nothing was hit).

Everything is a pure function of the seed (MuJoCo software rendering is deterministic).
"""

from __future__ import annotations

import colorsys
from dataclasses import dataclass

import mujoco
import numpy as np

from kdil_studio.errors import InputError
from kdil_studio.geometry.camera import Camera
from kdil_studio.sim.cameras import Renderer, camera_mjcf
from kdil_studio.sim.objects.base import ObjectInstance, fmt, quat_about_z
from kdil_studio.sim.objects.drawer import make_drawer, random_drawer_params
from kdil_studio.sim.objects.mug import make_mug, random_mug_params
from kdil_studio.sim.objects.tool import make_tool, random_tool_params
from kdil_studio.sim.raycast import APPEARANCES, Appearance, RaycastRenderer

CATEGORIES = ("mug", "tool", "drawer")
"""Categories kdil-dense trains on."""
FRAME_W, FRAME_H = 640, 480
"""Rendered frame size (the simulated rig's)."""
STRIDE = 4
"""Label grid stride == DenseNet output stride."""
CELL_OFFSET = 2
"""Pixel offset of a cell's label sample inside its 4x4 block."""

PART_SCALES: dict[str, np.ndarray] = {
    # metres per normalised unit of each part coordinate, for a typical instance: turns
    # part-coordinate differences into roughly metric distances (part order as part_names)
    "mug": np.array([[0.041, 0.041, 0.049], [0.040, 0.0065, 0.0065]]),
    "tool": np.array([[0.060, 0.010, 0.0078], [0.034, 0.024, 0.004]]),
    "drawer": np.array([[0.14, 0.15, 0.085], [0.015, 0.14, 0.07], [0.055, 0.016, 0.022]]),
}
_MAKERS = {"mug": (random_mug_params, make_mug), "tool": (random_tool_params, make_tool),
           "drawer": (random_drawer_params, make_drawer)}
_COLOR_KEYS = {"mug": ("rgba", "handle_rgba"), "tool": ("rgba", "head_rgba"),
               "drawer": ("rgba", "front_rgba", "handle_rgba")}


@dataclass
class ViewSet:
    """N rendered views of one category (arrays stacked over views)."""

    category: str
    rgb: np.ndarray
    """(N, S_h, S_w, 3) uint8 crops."""
    part: np.ndarray
    """(N, S_h/4, S_w/4) int8 part index per cell, -1 = not the object."""
    coords: np.ndarray
    """(N, S_h/4, S_w/4, 3) float32 normalised within-part coordinates (0 off the object)."""
    xyz: np.ndarray
    """(N, S_h/4, S_w/4, 3) float32 base-frame surface point per cell, NaN where nothing was hit."""
    depth: np.ndarray
    """(N, S_h, S_w) float32 exact depth of the crops, metres (0 = nothing hit)."""
    intrinsics: np.ndarray
    """(N, 4) float32 (fx, fy, cx, cy) of each crop, pixels (principal point relative to the crop)."""
    instance: np.ndarray
    """(N,) int64 scene (= instance) index of each view."""
    keypoints: np.ndarray
    """(N, K, 3) float32 ground-truth keypoints, base frame."""
    kp_pixels: np.ndarray
    """(N, K, 2) float32 keypoint pixels (u, v) in the crop."""
    kp_visible: np.ndarray
    """(N, K) bool: keypoint inside the crop and not occluded (depth within 1.5 cm)."""
    keypoint_names: list[str]

    def __len__(self) -> int:
        return int(self.rgb.shape[0])

    @staticmethod
    def concat(sets: list[ViewSet]) -> ViewSet:
        first = sets[0]
        offsets = np.cumsum([0] + [int(s.instance.max()) + 1 for s in sets[:-1]])
        return ViewSet(
            first.category,
            *(np.concatenate([getattr(s, f) for s in sets]) for f in _VIEW_KEYS),
            np.concatenate([s.instance + o for s, o in zip(sets, offsets)]),
            *(np.concatenate([getattr(s, f) for s in sets]) for f in _KEYPOINT_KEYS),
            first.keypoint_names,
        )


_VIEW_KEYS = ("rgb", "part", "coords", "xyz", "depth", "intrinsics")
_KEYPOINT_KEYS = ("keypoints", "kp_pixels", "kp_visible")


def _random_color(rng: np.random.Generator) -> list[float]:
    """Any color: saturated, pastel, grey, white or black."""
    kind = rng.uniform()
    if kind < 0.2:
        v = rng.uniform(0.05, 0.95)
        return [v, v, v, 1.0]
    rgb = colorsys.hsv_to_rgb(rng.uniform(), rng.uniform(0.15, 1.0), rng.uniform(0.15, 1.0))
    return [*map(float, rgb), 1.0]


def random_training_instance(category: str, rng: np.random.Generator, name: str = "train") -> ObjectInstance:
    """A fresh random instance of ``category`` with randomised per-part colors.

    Parts get independent random colors, or (probability 0.35) all one color, so color
    never tells parts or instances apart.
    """
    if category not in _MAKERS:
        raise InputError(f"unknown category {category!r}; choose one of {', '.join(CATEGORIES)}")
    sample, make = _MAKERS[category]
    params = sample(rng)
    keys = _COLOR_KEYS[category]
    base = _random_color(rng)
    same = rng.uniform() < 0.35
    for key in keys:
        params[key] = base if same or key == keys[0] else _random_color(rng)
    return make(f"{category}_{name}", params)


def _distractor_xml(rng: np.random.Generator, centre: np.ndarray, i: int) -> str:
    kind = str(rng.choice(["box", "sphere", "cylinder", "capsule"]))
    size = rng.uniform(0.012, 0.05, size=3)
    ang = rng.uniform(-np.pi, np.pi)
    dist = rng.uniform(0.12, 0.35)
    xy = centre[:2] + dist * np.array([np.cos(ang), np.sin(ang)])
    floating = rng.uniform() < 0.25
    z = rng.uniform(0.1, 0.35) if floating else size[2]
    if kind == "sphere":
        sz, z = fmt(size[:1]), (z if floating else size[0])
    elif kind in ("cylinder", "capsule"):
        sz = fmt(size[:2])
        z = z if floating else size[1] + (size[0] if kind == "capsule" else 0)
    else:
        sz = fmt(size)
    return (f'<geom name="distractor{i}" type="{kind}" pos="{fmt([*xy, z])}" size="{sz}" '
            f'quat="{fmt(quat_about_z(rng.uniform(-np.pi, np.pi)))}" rgba="{fmt(_random_color(rng))}"/>')


def _scene_xml(instance: ObjectInstance, rng: np.random.Generator, pos: np.ndarray, yaw: float,
               cameras: list[Camera]) -> str:
    c1 = rng.uniform(0.1, 0.95, size=3)
    c2 = np.clip(c1 + rng.uniform(-0.15, 0.15, size=3), 0, 1)
    builtin = str(rng.choice(["checker", "flat", "gradient"]))
    amb = rng.uniform(0.15, 0.5)
    dif = rng.uniform(0.25, 0.7)
    light_dir = np.array([rng.uniform(-0.6, 0.6), rng.uniform(-0.6, 0.6), -1.0])
    light_pos = pos + np.array([0, 0, 1.5]) - light_dir * 0.5
    ldif = rng.uniform(0.2, 0.7)
    n_distract = int(rng.integers(0, 4))
    distract = "".join(_distractor_xml(rng, pos, i) for i in range(n_distract))
    floor = _random_color(rng)
    return f"""
<mujoco model="kdil_dense_train">
  <compiler angle="radian" autolimits="true"/>
  <visual><global offwidth="{FRAME_W}" offheight="{FRAME_H}"/>
    <headlight ambient="{fmt([amb] * 3)}" diffuse="{fmt([dif] * 3)}" specular="0.1 0.1 0.1"/></visual>
  <asset>
    <texture name="tabletex" type="2d" builtin="{builtin}" rgb1="{fmt(c1)}" rgb2="{fmt(c2)}" width="256" height="256"/>
    <material name="tablemat" texture="tabletex" texrepeat="{fmt([rng.uniform(2, 12)] * 2)}"/>
  </asset>
  <worldbody>
    <light name="key" pos="{fmt(light_pos)}" dir="{fmt(light_dir)}" diffuse="{fmt([ldif] * 3)}" castshadow="false"/>
    <geom name="floor" type="plane" pos="0 0 -0.75" size="4 4 0.1" rgba="{fmt(floor)}"/>
    <geom name="table" type="box" pos="{fmt([pos[0], pos[1], -0.02])}" size="0.7 0.8 0.02" material="tablemat"/>
    {''.join(camera_mjcf(c) for c in cameras)}
    {instance.mjcf("obj", pos=pos, quat=quat_about_z(yaw))}
    {distract}
  </worldbody>
</mujoco>"""


def _object_centre_local(instance: ObjectInstance) -> np.ndarray:
    kp, _ = instance.keypoint_array()
    return 0.5 * (kp.min(0) + kp.max(0))


def _random_camera(rng: np.random.Generator, name: str, target: np.ndarray, yaw: float, category: str) -> Camera:
    dist = rng.uniform(0.65, 1.4) if category == "drawer" else rng.uniform(0.45, 1.3)
    elev = np.radians(rng.uniform(15, 75))
    if category == "drawer":  # the drawer opens along its +x: look at its front
        azim = yaw + np.radians(rng.uniform(-70, 70))
    else:
        azim = rng.uniform(-np.pi, np.pi)
    eye = target + dist * np.array([np.cos(elev) * np.cos(azim), np.cos(elev) * np.sin(azim), np.sin(elev)])
    f = rng.uniform(520, 700)
    cam = Camera.look_at(name, eye=eye, target=target, fx=f, fy=f)
    roll = np.radians(rng.uniform(-10, 10))
    c, s = np.cos(roll), np.sin(roll)
    t = cam.T_base_cam.astype(np.float64).copy()
    t[:3, :3] = t[:3, :3] @ np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
    return Camera(name, cam.width, cam.height, cam.fx, cam.fy, cam.cx, cam.cy, t)


def _crop_origin(mask: np.ndarray, size: tuple[int, int] | None, rng: np.random.Generator) -> tuple[int, int]:
    """Top-left (x0, y0), multiples of STRIDE, of a crop of ``size`` (w, h) around ``mask``."""
    if size is None:
        return 0, 0
    w, h = size
    ys, xs = np.nonzero(mask)
    if xs.size == 0:
        cx, cy = FRAME_W / 2, FRAME_H / 2
    else:
        cx, cy = 0.5 * (xs.min() + xs.max()), 0.5 * (ys.min() + ys.max())
    cx += rng.uniform(-0.15, 0.15) * w
    cy += rng.uniform(-0.15, 0.15) * h
    x0 = int(np.clip(round((cx - w / 2) / STRIDE) * STRIDE, 0, FRAME_W - w))
    y0 = int(np.clip(round((cy - h / 2) / STRIDE) * STRIDE, 0, FRAME_H - h))
    return x0, y0


def render_scene(category: str, rng: np.random.Generator, n_views: int,
                 crop: tuple[int, int] | None = (256, 256), raycast_fraction: float = 0.0) -> dict[str, np.ndarray]:
    """Render ``n_views`` random views of one random scene of ``category``.

    Returns a dict of the :class:`ViewSet` arrays (without ``instance``) for these views.
    ``crop`` (w, h) multiples of 32, or None for the full 640x480 frame. With
    ``raycast_fraction`` > 0 that share of the scenes (drawn from ``rng``; at 0 nothing is
    drawn, so RGB-only MuJoCo data stays as it was) is rendered by
    :class:`~kdil_studio.sim.raycast.RaycastRenderer` in a random appearance of
    :data:`~kdil_studio.sim.raycast.APPEARANCES` (random procedural seed) instead of MuJoCo.
    """
    instance = random_training_instance(category, rng)
    pos = np.array([rng.uniform(0.35, 0.7), rng.uniform(-0.25, 0.25), 0.0005 if category == "tool" else 0.0])
    yaw = float(rng.uniform(-np.pi, np.pi))
    rot = np.array([[np.cos(yaw), -np.sin(yaw), 0], [np.sin(yaw), np.cos(yaw), 0], [0, 0, 1]])
    centre = pos + rot @ _object_centre_local(instance)
    cameras = [_random_camera(rng, f"cam{i}", centre + rng.normal(0, 0.02, 3), yaw, category)
               for i in range(n_views)]
    model = mujoco.MjModel.from_xml_string(_scene_xml(instance, rng, pos, yaw, cameras))
    data = mujoco.MjData(model)
    if category == "drawer":
        jid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, "obj/slide")
        opening = rng.uniform(0, instance.params["travel"]) if rng.uniform() < 0.6 else 0.0
        data.qpos[model.jnt_qposadr[jid]] = opening
    mujoco.mj_forward(model, data)
    root = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, "obj")
    geom_body = model.geom_bodyid
    is_obj_geom = model.body_rootid[geom_body] == root
    # keypoints in the base frame, each moving with its own body
    kp_local, names = instance.keypoint_array()
    kp_world = np.empty_like(kp_local)
    for k, nm in enumerate(names):
        suffix = instance.keypoint_bodies.get(nm, "")
        b = root if not suffix else mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, f"obj/{suffix}")
        kp_world[k] = data.xmat[b].reshape(3, 3) @ kp_local[k] + data.xpos[b]

    if raycast_fraction > 0 and rng.uniform() < raycast_fraction:
        appearance = Appearance(str(rng.choice(APPEARANCES)), seed=int(rng.integers(1 << 30)))
        renderer = RaycastRenderer(model, cameras, appearance, object_geoms=np.flatnonzero(is_obj_geom))
    else:
        renderer = Renderer(model, cameras)
    try:
        views = renderer.render(data)
    finally:
        renderer.close()
    out = {k: [] for k in (*_VIEW_KEYS, *_KEYPOINT_KEYS)}
    n_parts = len(instance.part_names)
    for cam in cameras:
        view = views[cam.name]
        gid = view.geom_id
        obj_mask = (gid >= 0) & is_obj_geom[np.maximum(gid, 0)] & (view.depth_m > 0)
        x0, y0 = _crop_origin(obj_mask, crop, rng)
        w, h = crop if crop is not None else (FRAME_W, FRAME_H)
        rows = np.arange(y0 + CELL_OFFSET, y0 + h, STRIDE)
        cols = np.arange(x0 + CELL_OFFSET, x0 + w, STRIDE)
        vv, uu = np.meshgrid(rows, cols, indexing="ij")
        z = view.depth_m[vv, uu]
        g = gid[vv, uu]
        valid = z > 0
        pix = np.stack([uu, vv], -1).reshape(-1, 2).astype(np.float32)
        pts = cam.unproject(pix, z.reshape(-1)).astype(np.float64)
        xyz = np.where(valid.reshape(-1, 1), pts, np.nan).reshape(*z.shape, 3).astype(np.float32)
        part = np.full(z.shape, -1, dtype=np.int8)
        coords = np.zeros((*z.shape, 3), dtype=np.float32)
        cell_obj = obj_mask[vv, uu]
        if cell_obj.any():
            idx = np.flatnonzero(cell_obj.reshape(-1))
            bodies = geom_body[g.reshape(-1)[idx]]
            p = pts[idx]
            local = np.einsum("nji,nj->ni", data.xmat[bodies].reshape(-1, 3, 3), p - data.xpos[bodies])
            pc = instance.part_coordinates(local)
            part.reshape(-1)[idx] = np.argmax(pc[:, :n_parts], 1)
            coords.reshape(-1, 3)[idx] = np.clip(pc[:, n_parts:], -1.5, 1.5)
        # keypoint pixels and visibility
        T = cam.T_base_cam.astype(np.float64)
        kc = (kp_world - T[:3, 3]) @ T[:3, :3]
        zc = np.maximum(kc[:, 2], 1e-6)
        u = cam.fx * kc[:, 0] / zc + cam.cx
        v = cam.fy * kc[:, 1] / zc + cam.cy
        ui, vi = np.round(u).astype(int), np.round(v).astype(int)
        inside = (kc[:, 2] > 0.05) & (ui >= x0) & (ui < x0 + w) & (vi >= y0) & (vi < y0 + h)
        d = view.depth_m[np.clip(vi, 0, FRAME_H - 1), np.clip(ui, 0, FRAME_W - 1)]
        visible = inside & (d > 0) & (np.abs(d - kc[:, 2]) < 0.015)
        out["rgb"].append(view.rgb[y0:y0 + h, x0:x0 + w])
        out["part"].append(part)
        out["coords"].append(coords)
        out["xyz"].append(xyz)
        out["depth"].append(view.depth_m[y0:y0 + h, x0:x0 + w].astype(np.float32))
        out["intrinsics"].append(np.array([cam.fx, cam.fy, cam.cx - x0, cam.cy - y0], np.float32))
        out["keypoints"].append(kp_world.astype(np.float32))
        out["kp_pixels"].append(np.stack([u - x0, v - y0], 1).astype(np.float32))
        out["kp_visible"].append(visible)
    result = {k: np.stack(v) for k, v in out.items()}
    result["keypoint_names"] = names
    return result


def render_views(category: str, n_scenes: int, views_per_scene: int, seed: int,
                 crop: tuple[int, int] | None = (256, 256), progress=None, raycast_fraction: float = 0.0) -> ViewSet:
    """A :class:`ViewSet` of ``n_scenes`` random scenes x ``views_per_scene`` views.

    Deterministic for (category, n_scenes, views_per_scene, seed, crop, raycast_fraction).
    ``progress``, if given, is called with the number of scenes done; ``raycast_fraction``
    as in :func:`render_scene`.
    """
    if category not in CATEGORIES:
        raise InputError(f"unknown category {category!r}; choose one of {', '.join(CATEGORIES)}")
    if not 0.0 <= raycast_fraction <= 1.0:
        raise InputError(f"raycast_fraction must be in [0, 1], got {raycast_fraction}")
    if crop is not None and (crop[0] % 32 or crop[1] % 32 or crop[0] > FRAME_W or crop[1] > FRAME_H):
        raise InputError(f"crop must be multiples of 32 within {FRAME_W}x{FRAME_H}, got {crop}")
    seeds = np.random.SeedSequence([seed, CATEGORIES.index(category)]).spawn(n_scenes)
    scenes = []
    for i, ss in enumerate(seeds):
        scenes.append(render_scene(category, np.random.default_rng(ss), views_per_scene, crop, raycast_fraction))
        if progress is not None:
            progress(i + 1)
    return ViewSet(
        category,
        *(np.concatenate([s[k] for s in scenes]) for k in _VIEW_KEYS),
        np.repeat(np.arange(n_scenes), views_per_scene),
        *(np.concatenate([s[k] for s in scenes]) for k in _KEYPOINT_KEYS),
        scenes[0]["keypoint_names"],
    )


def metric_coords(category: str, part: np.ndarray, coords: np.ndarray) -> np.ndarray:
    """(..., 3) roughly metric part coordinates: ``coords`` times the part's :data:`PART_SCALES`.

    Off-object cells (part -1) get +inf so they match nothing.
    """
    scales = PART_SCALES[category]
    out = coords * scales[np.maximum(part, 0)]
    return np.where((part >= 0)[..., None], out, np.inf).astype(np.float32)
