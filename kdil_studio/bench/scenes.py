"""Evaluation scenes for the matching benchmarks: fused semantic clouds with per-point ground truth.

A scene is one reset of a :class:`~kdil_studio.sim.world.SimEnv` rendered by both cameras:
depth noise on (D435-like, :func:`~kdil_studio.sim.cameras.add_depth_noise`), features from
one extractor, both views lifted into the :data:`WORKSPACE` box, fused and voxel-downsampled
by :func:`~kdil_studio.geometry.cloud.lift_views`, the studio's and the policy's own cloud
build (each voxel's feature is the mean over its pixels).
Every point keeps its source pixel, so its ground truth is read at that pixel from the
noise-free render: the geom it hit, the object it belongs to, and the exact surface point,
in world and in its body's frame (the closed-drawer frame for the drawer's tray, which is
what :meth:`ObjectInstance.part_coordinates` expects).

**Table removal** (the paper's "manually removed the point cloud corresponding to the
desktop"): points whose source pixel hit the ``table`` geom are dropped (GT segmentation).
A height cut (z < 5 mm) was not used: it would also remove the tools, which lie flat and are
4-18 mm thick, and the bottom rows of every object.

**Surface atlas** (ground truth for template keypoints on another instance): the instance is
rendered alone, noise-free, at the workspace centre in :data:`ATLAS_YAWS` (and, for the
drawer, closed and 5 cm open) by both cameras; every object pixel gives a body-frame surface
point and its part coordinates. The ground truth of a template keypoint with part coordinate
q on an instance is the atlas point whose part coordinate is nearest to q (one-hot part
first, so it never leaves the part), moved by the scene's pose of its body.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import mujoco
import numpy as np
from scipy.spatial import cKDTree

from kdil_studio.errors import InputError
from kdil_studio.features.base import FeatureExtractor
from kdil_studio.geometry.cloud import Box, SemanticCloud, View, lift_views
from kdil_studio.geometry.scene import view_normals
from kdil_studio.sim.cameras import add_depth_noise
from kdil_studio.sim.objects.base import quat_about_z
from kdil_studio.sim.world import SimEnv

WORKSPACE = Box(np.array([0.25, -0.36, -0.01], dtype=np.float32), np.array([0.95, 0.36, 0.28], dtype=np.float32))
"""Base-frame box of the evaluation clouds, metres: the spawn region (x 0.35-0.70, y ±0.25)
grown by the objects' reach (mug handle, tool half length, the drawer's cabinet up to
0.32 m deep behind its front and 0.20 m tall); z stops below the gripper's fingertips at
its home pose (z ≥ 0.294)."""
VOXEL_M = 0.004
"""Voxel edge of the evaluation clouds, metres: 2.5 pixel footprints at 1 m (1.6 mm), so
the two cameras' points merge; ~30-40k points with the table (3 mm gave ~140k table
points and 3-5x slower coarse matching on a shared 2-core machine)."""
ATLAS_YAWS = tuple(np.linspace(0.0, 2 * np.pi, 8, endpoint=False))
"""Yaws (rad) at which an instance is rendered for its surface atlas."""
ATLAS_CENTRE = np.array([0.52, 0.0])
"""Where the instance stands for its atlas renders (the cameras' target)."""
DRAWER_MAX_OPEN_M = 0.05
"""Evaluation scenes open the drawer uniformly in [0, 5 cm] (issue)."""
_AWAY = np.array([0.0, 0.0, -5.0])
"""Where other objects go during atlas renders: below the floor, out of every view."""


@dataclass(frozen=True)
class EvalScene:
    """One rendered scene: the cloud and the ground truth of each of its points.

    Arrays with N rows are parallel to ``cloud``'s points.
    """

    cloud: SemanticCloud
    """Fused, voxel-downsampled cloud (table in); features from the extractor, or None."""
    geom: np.ndarray
    """(N,) int32 geom id hit at each point's source pixel (-1 none)."""
    object_index: np.ndarray
    """(N,) int16 task object (index into ``SimEnv.roles``) of each point, -1 for none."""
    table: np.ndarray
    """(N,) bool: the point's source pixel hit the table."""
    exact_points: np.ndarray
    """(N, 3) float32 noise-free surface point at the source pixel, base frame, metres."""
    body: np.ndarray
    """(N,) int32 body id of ``geom`` (-1 none)."""
    body_poses: np.ndarray
    """(nbody, 4, 4) float64 world poses of the model's bodies when rendered."""
    views: dict = field(repr=False)
    """Camera index -> (exact depth (H, W) float32 m, geom id (H, W) int32) of the render."""
    seed: int = 0
    """The reset seed of the scene."""

    def select(self, index: np.ndarray) -> EvalScene:
        """The sub-scene at ``index`` (bool mask or indices)."""
        return EvalScene(
            cloud=self.cloud.select(index), geom=self.geom[index], object_index=self.object_index[index],
            table=self.table[index], exact_points=self.exact_points[index], body=self.body[index],
            body_poses=self.body_poses, views=self.views, seed=self.seed,
        )

    def without_table(self) -> EvalScene:
        """The scene with the table's points dropped (by GT segmentation, see the module docstring)."""
        return self.select(~self.table)

    def with_features(self, features: np.ndarray) -> EvalScene:
        """The same scene with the cloud's features replaced by ``features`` (N, D)."""
        c = self.cloud
        cloud = SemanticCloud(points=c.points, colors=c.colors, features=np.asarray(features, dtype=np.float32),
                              pixels=c.pixels, camera_index=c.camera_index)
        return EvalScene(cloud=cloud, geom=self.geom, object_index=self.object_index, table=self.table,
                         exact_points=self.exact_points, body=self.body, body_poses=self.body_poses,
                         views=self.views, seed=self.seed)

    def body_frame_points(self) -> np.ndarray:
        """(N, 3) float32 exact points in the frame of their own body (NaN where no body)."""
        out = np.full_like(self.exact_points, np.nan)
        ok = self.body >= 0
        T = self.body_poses[self.body[ok]]
        d = self.exact_points[ok].astype(np.float64) - T[:, :3, 3]
        out[ok] = np.einsum("nji,nj->ni", T[:, :3, :3], d)
        return out

    def exact_at(self, camera: int, pixel: tuple[int, int]) -> tuple[np.ndarray, int]:
        """Noise-free base-frame point and geom id at ``pixel`` (u, v) of camera ``camera``."""
        depth, geom, cam = self.views[camera]
        u, v = int(pixel[0]), int(pixel[1])
        z = float(depth[v, u])
        if not z > 0:
            raise InputError(f"pixel {pixel} of camera {camera} hit nothing in the noise-free render")
        return cam.unproject(np.array([[u, v]], dtype=np.float32), np.array([z], dtype=np.float32))[0], int(geom[v, u])


def part_coordinates(env: SimEnv, scene: EvalScene, role_index: int) -> np.ndarray:
    """(N, C) float32 part coordinates of the scene's points of object ``role_index``; NaN rows elsewhere."""
    obj = env.objects[role_index]
    out = np.full((len(scene.cloud), obj.n_part_channels), np.nan, dtype=np.float32)
    mask = scene.object_index == role_index
    if mask.any():
        out[mask] = obj.part_coordinates(scene.body_frame_points()[mask])
    return out


def oracle_features(env: SimEnv, scene: EvalScene, role_index: int) -> np.ndarray:
    """(N, C + 1) float32 oracle features: part coordinates of object ``role_index`` as features.

    Layout ``[background, one-hot part, 3 coordinates]``: points of the object get
    background 0; every other point (table, other objects) is ``[1, 0, ...]``, at feature
    distance ≈ √2 from every object point, i.e. beyond the candidate threshold δ_f = 1.2.
    The pipeline normalises features; the one-hot channel (1) keeps the map from
    coordinates to unit features injective.
    """
    q = part_coordinates(env, scene, role_index)
    out = np.zeros((len(q), q.shape[1] + 1), dtype=np.float32)
    ok = ~np.isnan(q[:, 0])
    out[ok, 1:] = q[ok]
    out[~ok, 0] = 1.0
    return out


def _body_poses(env: SimEnv) -> np.ndarray:
    d = env.data
    T = np.tile(np.eye(4), (env.model.nbody, 1, 1))
    T[:, :3, :3] = d.xmat.reshape(-1, 3, 3)
    T[:, :3, 3] = d.xpos
    return T


def _table_geom(env: SimEnv) -> int:
    return int(mujoco.mj_name2id(env.model, mujoco.mjtObj.mjOBJ_GEOM, "table"))


def render_scene(
    env: SimEnv,
    extractor: FeatureExtractor | None,
    rng: np.random.Generator,
    depth_noise: bool = True,
    voxel: float | None = VOXEL_M,
    workspace: Box = WORKSPACE,
    seed: int = 0,
) -> EvalScene:
    """Render ``env``'s current state by its cameras and lift it into an :class:`EvalScene`.

    Args:
        env: a world built with ``render=True``; its kinematics must be current.
        extractor: the feature backend (both views in one batch), or None for no features.
        rng: source of the depth noise.
        depth_noise: add D435-like noise (the exact depth is kept for the ground truth).
        voxel: voxel edge in metres, or None to keep every pixel.
        workspace: the crop box.
        seed: recorded in the scene.
    """
    mujoco.mj_forward(env.model, env.data)
    views = env.render_views()
    names = [c.name for c in env.cameras]
    depths = [add_depth_noise(views[n].depth_m, rng, enabled=depth_noise) for n in names]
    fmap = None
    if extractor is not None:
        rgb = np.stack([views[n].rgb for n in names])
        normals = None if not extractor.uses_normals else np.stack(
            [view_normals(z, c) for z, c in zip(depths, env.cameras)])
        fmap = extractor.extract(rgb, normals=normals).features
    inputs, raw = [], {}
    for i, (name, cam) in enumerate(zip(names, env.cameras)):
        v = views[name]
        raw[i] = (v.depth_m, v.geom_id, cam)
        inputs.append(View(v.rgb, depths[i], cam, i, features=None if fmap is None else fmap[i]))
    cloud = lift_views(inputs, workspace, voxel)
    n = len(cloud)
    geom = np.full(n, -1, dtype=np.int32)
    exact = np.zeros((n, 3), dtype=np.float32)
    for i, (depth, gid, cam) in raw.items():
        sel = np.flatnonzero(cloud.camera_index == i)
        u, v = cloud.pixels[sel, 0], cloud.pixels[sel, 1]
        z = depth[v, u]
        geom[sel] = gid[v, u]
        # add_depth_noise keeps pixels invalid where the exact depth is, so z > 0 at every point
        exact[sel] = cam.unproject(cloud.pixels[sel].astype(np.float32), z.astype(np.float32))
    obj = np.full(n, -1, dtype=np.int16)
    ok = geom >= 0
    obj[ok] = env.geom_object[geom[ok]]
    body = np.full(n, -1, dtype=np.int32)
    body[ok] = env.model.geom_bodyid[geom[ok]]
    return EvalScene(cloud=cloud, geom=geom, object_index=obj, table=geom == _table_geom(env), exact_points=exact,
                     body=body, body_poses=_body_poses(env), views=raw, seed=seed)


def reset_scene(env: SimEnv, seed: int) -> None:
    """Reset ``env`` to the random layout of ``seed``; the drawer opens uniformly in [0, 5 cm].

    The layouts are the task's own (full yaw for the mug and tool, drawer facing the robot
    ±20°); the drawer's opening is drawn from a second stream of the same seed.
    """
    env.reset(seed)
    if env._slide_qadr is not None:
        env.data.qpos[env._slide_qadr] = np.random.default_rng([seed, 7]).uniform(0.0, DRAWER_MAX_OPEN_M)
        env.data.qvel[:] = 0.0
    mujoco.mj_forward(env.model, env.data)


@dataclass(frozen=True)
class SurfaceAtlas:
    """A dense noise-free surface sample of one instance: body-frame points and part coordinates."""

    points: np.ndarray
    """(M, 3) float32 points in their body's frame (closed-drawer frame for the tray)."""
    body: np.ndarray
    """(M,) int32 body id (in the task's model) of each point."""
    part: np.ndarray
    """(M, C) float32 part coordinates."""
    tree: cKDTree = field(repr=False)

    def locate(self, part: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Nearest atlas points to part coordinates (K, C): (K, 3) body-frame points, (K,) bodies, (K,) distance."""
        dist, idx = self.tree.query(np.asarray(part, dtype=np.float64))
        return self.points[idx], self.body[idx], dist.astype(np.float32)

    def world(self, part: np.ndarray, body_poses: np.ndarray) -> np.ndarray:
        """(K, 3) float32 base-frame ground truth of part coordinates (K, C) under ``body_poses``."""
        pts, body, _ = self.locate(part)
        T = body_poses[body]
        return (np.einsum("kij,kj->ki", T[:, :3, :3], pts) + T[:, :3, 3]).astype(np.float32)


def _place(env: SimEnv, role: str, pos: np.ndarray, yaw: float) -> None:
    m, d = env.model, env.data
    bid = env._bid[role]
    q = quat_about_z(yaw)
    if env.objects[env.roles.index(role)].free:
        adr = m.jnt_qposadr[m.body_jntadr[bid]]
        d.qpos[adr:adr + 3] = pos
        d.qpos[adr + 3:adr + 7] = q
    else:
        m.body_pos[bid] = pos
        m.body_quat[bid] = q


def build_atlas(env: SimEnv, role_index: int) -> SurfaceAtlas:
    """The :class:`SurfaceAtlas` of ``env.objects[role_index]`` (see the module docstring).

    ``env``'s state is changed (call :func:`reset_scene` afterwards); fixed bodies are
    moved through ``model.body_pos`` and put back by the next ``reset``.
    """
    role = env.roles[role_index]
    obj = env.objects[role_index]
    saved = (env.model.body_pos.copy(), env.model.body_quat.copy())
    pts, bodies = [], []
    openings = (0.0, DRAWER_MAX_OPEN_M) if env._slide_qadr is not None else (0.0,)
    z = 0.0005 if obj.free else 0.0
    try:
        for other in env.roles:
            if other != role:
                _place(env, other, _AWAY, 0.0)
        for opening in openings:
            for yaw in ATLAS_YAWS:
                _place(env, role, np.array([*ATLAS_CENTRE, z]), float(yaw))
                if env._slide_qadr is not None:
                    env.data.qpos[env._slide_qadr] = opening
                scene = render_scene(env, None, np.random.default_rng(0), depth_noise=False, voxel=None,
                                     workspace=Box(np.full(3, -10, np.float32), np.full(3, 10, np.float32)))
                sel = scene.object_index == role_index
                pts.append(scene.select(sel).body_frame_points())
                bodies.append(scene.body[sel])
    finally:
        env.model.body_pos[:], env.model.body_quat[:] = saved
    points = np.concatenate(pts).astype(np.float32)
    body = np.concatenate(bodies).astype(np.int32)
    part = obj.part_coordinates(points)
    return SurfaceAtlas(points=points, body=body, part=part, tree=cKDTree(part.astype(np.float64)))
