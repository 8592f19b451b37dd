"""A second renderer, independent of MuJoCo's OpenGL one: ray casting with open3d, with appearance modes.

:class:`RaycastRenderer` images the geoms of a compiled MuJoCo model (planes, boxes,
spheres, capsules, cylinders, ellipsoids and meshes, posed from ``MjData``) through
:class:`~kdil_studio.geometry.camera.Camera` s by casting one ray per pixel centre into an
``open3d.t.geometry.RaycastingScene``. The hit gives the depth (along the optical axis),
the geom, the triangle and its barycentric coordinates; the colour is the geom's albedo
there (its texture sampled at the interpolated texture coordinate, nearest texel, no
mip-maps; else its material or geom RGBA) shaded by the :class:`Appearance`:

- ``flat``: the albedo itself (unlit texture colours);
- ``lambert``: ambient + diffuse from a headlight and a light above (both not MuJoCo's
  values: this renderer is meant to look different);
- ``specular``: ``lambert`` plus Blinn-Phong highlights;
- ``untextured``: the object's texture removed (uniform grey albedo), ``lambert``;
- ``noise``, ``stripes``, ``speckle``, ``decals``: procedural albedos painted on the
  object geoms in their own frame (so they move with the object, and a seed fixes them),
  ``lambert`` shaded.

Outputs are :class:`~kdil_studio.sim.cameras.RenderedView` s, as from
:class:`~kdil_studio.sim.cameras.Renderer`, so every caller of one takes the other.
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np
import open3d as o3d

from kdil_studio.errors import InputError
from kdil_studio.geometry.camera import Camera
from kdil_studio.sim.cameras import RenderedView

APPEARANCES = ("flat", "lambert", "specular", "untextured", "noise", "stripes", "speckle", "decals")
"""Valid :attr:`Appearance.mode` values (see the module docstring)."""
PROCEDURAL = ("noise", "stripes", "speckle", "decals")
"""The modes that paint a procedural albedo on the object geoms."""
UNTEXTURED_RGB = np.array([0.6, 0.6, 0.6], dtype=np.float32)
"""Albedo of the object geoms with the texture removed."""
_SEGMENTS = 24
"""Segments around a sphere, capsule or cylinder (rings: half as many)."""
_PLANE_HALF = 10.0
"""Metres: half size of a plane whose size is 0 (infinite in MuJoCo)."""


@dataclass(frozen=True)
class Appearance:
    """How :class:`RaycastRenderer` shades and paints (see the module docstring)."""

    mode: str = "flat"
    """One of :data:`APPEARANCES`."""
    seed: int = 0
    """Seed of the procedural albedos (colours, directions, decal places)."""
    ambient: float = 0.30
    """Ambient light, fraction of the albedo."""
    headlight: float = 0.55
    """Diffuse light from the camera's eye, fraction of the albedo at normal incidence."""
    toplight: float = 0.35
    """Diffuse light from straight above."""
    specular: float = 0.6
    """Blinn-Phong highlight strength (``specular`` mode), of white."""
    shininess: float = 40.0
    """Blinn-Phong exponent."""
    scale_m: float = 0.02
    """Length scale of the procedural patterns (noise cell, stripe period, decal radius), metres."""

    def __post_init__(self) -> None:
        if self.mode not in APPEARANCES:
            raise InputError(f"unknown appearance {self.mode!r}; use one of {', '.join(APPEARANCES)}")
        if not self.scale_m > 0:
            raise InputError(f"Appearance.scale_m must be > 0, got {self.scale_m}")


def _sphere(n: int = _SEGMENTS) -> tuple[np.ndarray, np.ndarray]:
    """Unit UV sphere: (V, 3) vertices, (F, 3) faces."""
    rings = n // 2
    th = np.linspace(0, np.pi, rings + 1)
    ph = np.linspace(0, 2 * np.pi, n, endpoint=False)
    t, p = np.meshgrid(th, ph, indexing="ij")
    v = np.stack([np.sin(t) * np.cos(p), np.sin(t) * np.sin(p), np.cos(t)], -1).reshape(-1, 3)
    faces = []
    for i in range(rings):
        for j in range(n):
            a, b = i * n + j, i * n + (j + 1) % n
            c, d = a + n, b + n
            faces += [[a, c, b], [b, c, d]]
    return v, np.array(faces)


def _cylinder(radius: float, half: float, caps: bool, n: int = _SEGMENTS) -> tuple[np.ndarray, np.ndarray]:
    """Cylinder about z: (V, 3), (F, 3); with ``caps`` two end discs."""
    ph = np.linspace(0, 2 * np.pi, n, endpoint=False)
    ring = np.stack([radius * np.cos(ph), radius * np.sin(ph)], -1)
    v = np.concatenate([np.c_[ring, np.full(n, -half)], np.c_[ring, np.full(n, half)], [[0, 0, -half], [0, 0, half]]])
    faces = []
    for j in range(n):
        a, b = j, (j + 1) % n
        faces += [[a, b, a + n], [b, b + n, a + n]]
        if caps:
            faces += [[2 * n, b, a], [2 * n + 1, a + n, b + n]]
    return v, np.array(faces)


def _box(half: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    corners = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], dtype=np.float64) * half
    faces = np.array([[0, 1, 3], [0, 3, 2], [4, 6, 7], [4, 7, 5], [0, 4, 5], [0, 5, 1],
                      [2, 3, 7], [2, 7, 6], [0, 2, 6], [0, 6, 4], [1, 5, 7], [1, 7, 3]])
    return corners, faces


def geom_triangles(model: mujoco.MjModel, geom: int) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """Triangles of one geom in its own frame: (V, 3) float64 vertices, (F, 3) faces and, for a
    textured mesh, (F, 3, 2) texture coordinates (MuJoCo's: row = v · height); else None.

    Raises:
        InputError: a geom type this renderer does not image (hfield, SDF).
    """
    kind = int(model.geom_type[geom])
    size = model.geom_size[geom].astype(np.float64)
    T = mujoco.mjtGeom
    if kind == T.mjGEOM_MESH:
        mid = int(model.geom_dataid[geom])
        va, vn = model.mesh_vertadr[mid], model.mesh_vertnum[mid]
        fa, fn = model.mesh_faceadr[mid], model.mesh_facenum[mid]
        v = model.mesh_vert[va:va + vn].astype(np.float64)
        f = model.mesh_face[fa:fa + fn].astype(np.int64)
        uv = None
        if model.mesh_texcoordnum[mid] > 0:
            ta = model.mesh_texcoordadr[mid]
            uv = model.mesh_texcoord[ta:ta + model.mesh_texcoordnum[mid]][model.mesh_facetexcoord[fa:fa + fn]]
        return v, f, uv
    if kind == T.mjGEOM_PLANE:
        hx, hy = (s if s > 0 else _PLANE_HALF for s in size[:2])
        return np.array([[-hx, -hy, 0], [hx, -hy, 0], [hx, hy, 0], [-hx, hy, 0]]), np.array([[0, 1, 2], [0, 2, 3]]), None
    if kind == T.mjGEOM_BOX:
        return (*_box(size), None)
    if kind == T.mjGEOM_SPHERE:
        v, f = _sphere()
        return v * size[0], f, None
    if kind == T.mjGEOM_ELLIPSOID:
        v, f = _sphere()
        return v * size, f, None
    if kind == T.mjGEOM_CYLINDER:
        return (*_cylinder(size[0], size[1], caps=True), None)
    if kind == T.mjGEOM_CAPSULE:
        v, f = _sphere()
        v = v * size[0]
        v[:, 2] += np.where(v[:, 2] >= 0, size[1], -size[1])  # the hemispheres apart by the half length
        return v, f, None
    raise InputError(f"geom {geom}: type {kind} is not rendered by the ray caster")


def _rgb_texture(model: mujoco.MjModel, geom: int) -> np.ndarray | None:
    """(H, W, 3) uint8 RGB texture of the geom's material, or None."""
    mat = int(model.geom_matid[geom])
    if mat < 0:
        return None
    ids = np.ravel(model.mat_texid[mat])
    tex = int(ids[int(mujoco.mjtTextureRole.mjTEXROLE_RGB)]) if ids.size > 1 else int(ids[0])
    if tex < 0 or model.tex_type[tex] != mujoco.mjtTexture.mjTEXTURE_2D:
        return None
    w, h, c = int(model.tex_width[tex]), int(model.tex_height[tex]), int(model.tex_nchannel[tex])
    data = model.tex_data[model.tex_adr[tex]:model.tex_adr[tex] + w * h * c].reshape(h, w, c)
    return np.ascontiguousarray(data[..., :3])


def _hash01(cells: np.ndarray, seed: int) -> np.ndarray:
    """Uniform [0, 1) per integer lattice cell (..., 3), deterministic in ``seed``."""
    c = cells.astype(np.int64) & 0xFFFFF
    h = (c[..., 0] * 73856093) ^ (c[..., 1] * 19349663) ^ (c[..., 2] * 83492791) ^ (seed * 2654435761)
    h = (h ^ (h >> 13)) * 1274126177
    return ((h ^ (h >> 16)) & 0xFFFFFF).astype(np.float32) / np.float32(0x1000000)


def _value_noise(p: np.ndarray, seed: int) -> np.ndarray:
    """(N,) smooth value noise in [0, 1) at points (N, 3) in lattice units (trilinear, smoothstep)."""
    base = np.floor(p)
    f = p - base
    f = f * f * (3 - 2 * f)
    out = np.zeros(len(p), dtype=np.float32)
    for dx in (0, 1):
        for dy in (0, 1):
            for dz in (0, 1):
                w = (f[:, 0] if dx else 1 - f[:, 0]) * (f[:, 1] if dy else 1 - f[:, 1]) * (f[:, 2] if dz else 1 - f[:, 2])
                out += w.astype(np.float32) * _hash01(base + np.array([dx, dy, dz]), seed)
    return out


def procedural_albedo(mode: str, p: np.ndarray, seed: int, scale_m: float) -> np.ndarray:
    """(N, 3) float32 albedo in [0, 1] of a procedural ``mode`` (:data:`PROCEDURAL`) at points
    (N, 3) metres in the painted geom's frame.

    Two colours drawn from ``seed``: ``noise`` blends them by 3-octave value noise of cell
    ``scale_m``; ``stripes`` alternates them along a random direction, period ``scale_m``;
    ``speckle`` dots the first with the second on a 3 mm lattice (a fifth of the cells);
    ``decals`` paints 6 discs (radius 0.6-1.2 ``scale_m``) of random colours on the first,
    centred at random places within 6 cm of the geom's origin.
    """
    rng = np.random.default_rng([seed, PROCEDURAL.index(mode)])
    a, b = rng.uniform(0.1, 0.9, 3).astype(np.float32), rng.uniform(0.1, 0.9, 3).astype(np.float32)
    p = np.asarray(p, dtype=np.float64)
    if mode == "noise":
        t = sum(_value_noise(p / (scale_m / 2**o), seed + o) / 2**o for o in range(3)) / 1.75
        t = np.clip((t - 0.5) * 2.5 + 0.5, 0, 1)[:, None]
    elif mode == "stripes":
        d = rng.normal(size=3)
        t = (np.sin(2 * np.pi * (p @ (d / np.linalg.norm(d))) / scale_m) > 0).astype(np.float32)[:, None]
    elif mode == "speckle":
        t = (_hash01(np.floor(p / 0.003), seed) < 0.2).astype(np.float32)[:, None]
    else:
        out = np.broadcast_to(a, (len(p), 3)).copy()
        for _ in range(6):
            centre, radius = rng.uniform(-0.06, 0.06, 3), rng.uniform(0.6, 1.2) * scale_m
            out[np.linalg.norm(p - centre, axis=1) < radius] = rng.uniform(0.05, 0.95, 3)
        return out
    return (a * (1 - t) + b * t).astype(np.float32)


class RaycastRenderer:
    """Ray-cast rgb, depth and geom ids of a MuJoCo model's geoms (see the module docstring).

    Args:
        model: a compiled model; geoms of group 0-2 with alpha > 0 are imaged.
        cameras: the cameras to render (any intrinsics: no MuJoCo camera is needed).
        appearance: shading and albedo.
        object_geoms: geom ids painted by ``untextured`` and the procedural modes
            (default: none; other geoms keep their own albedo).
    """

    def __init__(self, model: mujoco.MjModel, cameras: list[Camera], appearance: Appearance = Appearance(),
                 object_geoms: np.ndarray | None = None) -> None:
        self._model = model
        self._cameras = list(cameras)
        self.appearance = appearance
        self._object = set(np.asarray(object_geoms if object_geoms is not None else [], dtype=np.int64).tolist())
        self._geoms = []
        for g in range(model.ngeom):
            mat = int(model.geom_matid[g])
            rgba = model.mat_rgba[mat] if mat >= 0 else model.geom_rgba[g]
            if model.geom_group[g] > 2 or rgba[3] <= 0:
                continue
            v, f, uv = geom_triangles(model, g)
            texture = _rgb_texture(model, g)
            self._geoms.append((g, v, f, uv if texture is not None else None, texture, rgba[:3].astype(np.float32)))
        self._rays = {}
        for cam in self._cameras:
            u, w = np.meshgrid(np.arange(cam.width, dtype=np.float32), np.arange(cam.height, dtype=np.float32))
            self._rays[cam.name] = np.stack([(u - cam.cx) / cam.fx, (w - cam.cy) / cam.fy, np.ones_like(u)], -1)

    @property
    def cameras(self) -> list[Camera]:
        """The rendered cameras, in the order given."""
        return list(self._cameras)

    def render(self, data: mujoco.MjData) -> dict[str, RenderedView]:
        """Render every camera for the current kinematics of ``data`` (``mj_forward`` done)."""
        scene = o3d.t.geometry.RaycastingScene()
        parts = []
        for g, v, f, uv, texture, rgb in self._geoms:
            R, t = data.geom_xmat[g].reshape(3, 3), data.geom_xpos[g]
            gid = scene.add_triangles(o3d.core.Tensor((v @ R.T + t).astype(np.float32)),
                                      o3d.core.Tensor(f.astype(np.uint32)))
            parts.append((gid, g, v, f, uv, texture, rgb, R))
        by_id = {p[0]: p for p in parts}
        views = {}
        for cam in self._cameras:
            T = cam.T_base_cam.astype(np.float32)
            d_cam = self._rays[cam.name].reshape(-1, 3)
            d = d_cam @ T[:3, :3].T
            rays = np.concatenate([np.broadcast_to(T[:3, 3], d.shape), d], axis=1).astype(np.float32)
            ans = scene.cast_rays(o3d.core.Tensor(rays))
            t_hit = ans["t_hit"].numpy()
            hit = np.isfinite(t_hit)
            gids = ans["geometry_ids"].numpy()
            prims = ans["primitive_ids"].numpy()
            bary = ans["primitive_uvs"].numpy()
            normals = ans["primitive_normals"].numpy()
            n = len(t_hit)
            depth = np.where(hit, t_hit, 0.0).astype(np.float32)  # the ray's camera z is 1: t is the depth
            geom_id = np.full(n, -1, dtype=np.int32)
            albedo = np.zeros((n, 3), dtype=np.float32)
            for gid in np.unique(gids[hit]):
                sel = np.flatnonzero(hit & (gids == gid))
                _, g, v, f, uv, texture, rgb, R = by_id[int(gid)]
                geom_id[sel] = g
                albedo[sel] = self._albedo(g, v, f, uv, texture, rgb, prims[sel], bary[sel])
            rgb_img = self._shade(albedo, normals, d, hit)
            views[cam.name] = RenderedView(rgb=rgb_img.reshape(cam.height, cam.width, 3),
                                           depth_m=depth.reshape(cam.height, cam.width),
                                           geom_id=geom_id.reshape(cam.height, cam.width))
        return views

    def _albedo(self, g: int, v: np.ndarray, f: np.ndarray, uv: np.ndarray | None, texture: np.ndarray | None,
                rgb: np.ndarray, prim: np.ndarray, bary: np.ndarray) -> np.ndarray:
        """(n, 3) float32 albedo in [0, 1] at n hits on geom ``g`` (triangles ``prim``, barycentrics (n, 2))."""
        w = np.c_[1.0 - bary.sum(axis=1), bary].astype(np.float64)  # weights of corners 0, 1, 2
        mode = self.appearance.mode
        if g in self._object and mode in PROCEDURAL:
            local = np.einsum("nc,ncd->nd", w, v[f[prim]])
            return procedural_albedo(mode, local, self.appearance.seed, self.appearance.scale_m)
        if g in self._object and mode == "untextured":
            return np.broadcast_to(UNTEXTURED_RGB, (len(prim), 3)).copy()
        if uv is None:
            if texture is not None:  # a textured box or plane: planar map of the geom's own x, y at 8 repeats
                local = np.einsum("nc,ncd->nd", w, v[f[prim]])
                span = np.maximum(np.ptp(v[:, :2], axis=0), 1e-9)
                st = (local[:, :2] - v[:, :2].min(axis=0)) / span * 8.0
                return self._sample(texture, st) * rgb
            return np.broadcast_to(rgb, (len(prim), 3)).copy()
        st = np.einsum("nc,ncd->nd", w, uv[prim].astype(np.float64))
        return self._sample(texture, st) * rgb

    @staticmethod
    def _sample(texture: np.ndarray, st: np.ndarray) -> np.ndarray:
        """(n, 3) float32 nearest texel at texture coordinates (n, 2) (wrapped; row = t · height)."""
        h, w = texture.shape[:2]
        col = np.clip((np.mod(st[:, 0], 1.0) * w).astype(np.int64), 0, w - 1)
        row = np.clip((np.mod(st[:, 1], 1.0) * h).astype(np.int64), 0, h - 1)
        return texture[row, col].astype(np.float32) / 255.0

    def _shade(self, albedo: np.ndarray, normals: np.ndarray, ray: np.ndarray, hit: np.ndarray) -> np.ndarray:
        """(n, 3) uint8 colour: ``albedo`` lit per the appearance (normals and rays (n, 3), world)."""
        a = self.appearance
        if a.mode == "flat":
            out = albedo
        else:
            view = ray / np.linalg.norm(ray, axis=1, keepdims=True)
            nrm = normals / np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-12)
            nrm = np.where(((nrm * view).sum(axis=1) > 0)[:, None], -nrm, nrm)  # two-sided: face the camera
            head = np.clip(-(nrm * view).sum(axis=1), 0, 1)
            top = np.clip(nrm[:, 2], 0, 1)
            out = albedo * (a.ambient + a.headlight * head + a.toplight * top)[:, None]
            if a.mode == "specular":
                half = -view + np.array([0.0, 0.0, 1.0])
                half /= np.linalg.norm(half, axis=1, keepdims=True)
                spec = a.specular * (head ** a.shininess + np.clip((nrm * half).sum(axis=1), 0, 1) ** a.shininess)
                out = out + spec[:, None]
        out = np.where(hit[:, None], out, 0.0)
        return np.clip(np.rint(out * 255.0), 0, 255).astype(np.uint8)

    def close(self) -> None:
        """Nothing to release (kept so both renderers are used alike)."""
