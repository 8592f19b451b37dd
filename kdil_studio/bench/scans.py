"""The paper's matching protocol on real scans (Table IV): one object, many table poses, known answer.

The meshes are evaluation data in ``../shared/meshes`` relative to the repository root
(:data:`MESHES_DIR`; see its README for sources and units): textured YCB / Google Scanned
Objects mugs, YCB fork, spoon and spatula, and LIBERO's wooden cabinet (base, three
drawers and handles, kept closed). kdil-dense never trains on them.

Per object (:data:`SCANS`): a MuJoCo world with the table and the two default cameras and
the object as one mocap body of textured mesh geoms (MuJoCo loads OBJ with texture
coordinates; ``<texture type="2d">`` + ``<material>``). Two things in the scan files made
the YCB mug render near black and are corrected on load: its texture atlas is padded over
the black between its UV islands (:func:`pad_texture`; mip-maps averaged that black in) and
its inverted normals are flipped to its winding (:func:`orient_normals`). A world renders
under one of :data:`RENDERINGS`: MuJoCo's renderer with the texture or with it removed, or
the ray caster of :mod:`kdil_studio.sim.raycast` in one of its appearances. The mesh is scaled to
metres (``mug_ycb_025`` is in centimetres; the cabinet is scaled to :data:`CABINET_WIDTH_M`
wide), centred on its footprint and set on the table. It is rendered in ``n_poses``
random table poses (yaw + position; the cabinet's front turned toward the cameras ±30°),
both cameras fused, depth noise on. A template (FPS, K = 12) is built on pose 0 and
matched on all the others; template ``fps+views`` is the same with each keypoint's feature
averaged over :data:`EXTRA_VIEWS` more views, the same body point in as many more random poses
(not among the matched ones; :func:`~kdil_studio.bench.shipped_templates.located_features`), as
a user's *add view of keypoint* clicks would give it (docs/appearance.md, section 5f); template
``fps+surface`` is the FPS one with the surface the studio records on pose 0
(:func:`~kdil_studio.template.surface.object_surface` of the scan's points), which its fine
matching aligns (:mod:`kdil_studio.matching.surface`). Ground truth: each keypoint's noise-free surface point at its
source pixel, in the object frame, moved by the known pose. The oracle row uses the
object-frame coordinates (divided by the half extent) as features. On the mugs and tools the
shipped templates (``templates/mug.json``, ``tool.json``, made on the simulated seen
instances) are matched too (template ``shipped``), against the geometry labels of
:mod:`kdil_studio.bench.scan_labels`; for the mugs :class:`HandleCheck` counts the handle
keypoints matched on the scan's handle.
"""

from __future__ import annotations

import functools
import io
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import mujoco
import numpy as np
from PIL import Image, ImageDraw

from kdil_studio.bench.scan_labels import load_labels, mug_handle_mask
from kdil_studio.bench.scenes import VOXEL_M, EvalScene, render_scene
from kdil_studio.errors import InputError, NotFoundError
from kdil_studio.geometry.cloud import Box
from kdil_studio.sim.cameras import Renderer, camera_mjcf, default_cameras
from kdil_studio.sim.objects.base import fmt, quat_about_z
from kdil_studio.sim.raycast import UNTEXTURED_RGB, Appearance, RaycastRenderer
from kdil_studio.sim.world import HEADLIGHT_XML, STAGE_XML, TABLE_ASSETS_XML, body_pose_matrix
from kdil_studio.template.model import FeatureBackend, Keypoint, KnowledgeTemplate

MESHES_DIR = Path(__file__).resolve().parents[2].parent / "shared" / "meshes"
"""``../shared/meshes`` relative to the repository root."""
CABINET_WIDTH_M = 0.40
"""The LIBERO cabinet is in its own units; scaled to this width (README: about 0.4 m)."""
N_POSES = 31
"""Poses per object in a full run: pose 0 makes the template, the other 30 are matched (issue: ≥ 30)."""
EXTRA_VIEWS = 4
"""Extra poses of the ``fps+views`` template: one view is a draw (on the GSO mug one extra pose
moved the error by -0.7 to +0.2 cm), four average it out (docs/appearance.md, section 5f)."""
N_POSES_QUICK = 6
"""Poses per object with ``--quick``."""
SCAN_WORKSPACE = Box(np.array([0.25, -0.36, -0.01], dtype=np.float32), np.array([0.95, 0.36, 0.42], dtype=np.float32))
"""Crop box of the scan clouds: the evaluation box, taller for the 0.34 m cabinet."""
_CABINET_PARTS = ("base", "top", "middle", "bottom", "top_handle", "middle_handle", "bottom_handle")
_CABINET_TEXTURES = {"top_handle": "metal", "middle_handle": "metal"}
"""The texture shipped beside each part (the bottom handle's folder holds the wood texture)."""


@dataclass(frozen=True)
class ScanSpec:
    """One scanned object: its mesh files (each with its texture) and the unit scale."""

    folder: str
    parts: tuple[tuple[str, str], ...]
    """(obj file, png texture) relative to the folder."""
    scale: float | None
    """Metres per file unit; None = fit the width to CABINET_WIDTH_M."""
    kind: str
    """"mug", "tool" or "cabinet" (sets the pose distribution)."""


SCANS: tuple[ScanSpec, ...] = (
    ScanSpec("mug_ycb_025", (("textured.obj", "MI_025_mug_MI_025_mug_D.png"),), 0.01, "mug"),
    ScanSpec("mug_gso_cole_blue", (("model_0.obj", "texture.png"),), 1.0, "mug"),
    ScanSpec("tool_ycb_030_fork", (("textured.obj", "texture_map.png"),), 1.0, "tool"),
    ScanSpec("tool_ycb_031_spoon", (("textured.obj", "texture_map.png"),), 1.0, "tool"),
    ScanSpec("tool_ycb_033_spatula", (("textured.obj", "texture_map.png"),), 1.0, "tool"),
    ScanSpec(
        "drawer_libero_wooden_cabinet",
        tuple((f"wooden_cabinet_{p}/wooden_cabinet_{p}.obj", f"wooden_cabinet_{p}/{_CABINET_TEXTURES.get(p, 'dark_fine_wood')}.png")
              for p in _CABINET_PARTS),
        None, "cabinet",
    ),
)


def meshes_root(root: Path | None = None) -> Path | None:
    """The meshes folder if it exists (``root`` or :data:`MESHES_DIR`), else None."""
    root = Path(root) if root is not None else MESHES_DIR
    return root if root.is_dir() else None


@dataclass(frozen=True)
class ObjMesh:
    """The triangles of an OBJ file with their texture coordinates (polygons fanned)."""

    vertices: np.ndarray
    """(V, 3) float64 positions, file units."""
    faces: np.ndarray
    """(F, 3) int64 vertex indices."""
    uv: np.ndarray
    """(T, 2) float64 texture coordinates (OBJ convention: v = 0 at the image's bottom row)."""
    face_uv: np.ndarray
    """(F, 3) int64 indices into ``uv`` (face-varying, as in the file); -1 where a corner has none."""


@functools.lru_cache(maxsize=16)
def load_obj(path: Path) -> ObjMesh:
    """The :class:`ObjMesh` of an OBJ file (cached per path: the scans are read-only data)."""
    verts, uvs, faces, face_uv = [], [], [], []
    with open(path, encoding="utf-8", errors="replace") as f:
        for line in f:
            if line.startswith("v "):
                verts.append([float(x) for x in line.split()[1:4]])
            elif line.startswith("vt "):
                uvs.append([float(x) for x in line.split()[1:3]])
            elif line.startswith("f "):
                toks = [tok.split("/") for tok in line.split()[1:]]
                idx = [int(t[0]) for t in toks]
                idx = [i - 1 if i > 0 else len(verts) + i for i in idx]
                tix = [int(t[1]) if len(t) > 1 and t[1] else 0 for t in toks]
                tix = [i - 1 if i > 0 else (len(uvs) + i if i < 0 else -1) for i in tix]
                faces += [[idx[0], idx[j], idx[j + 1]] for j in range(1, len(idx) - 1)]
                face_uv += [[tix[0], tix[j], tix[j + 1]] for j in range(1, len(tix) - 1)]
    return ObjMesh(np.asarray(verts, dtype=np.float64), np.asarray(faces, dtype=np.int64).reshape(-1, 3),
                   np.asarray(uvs, dtype=np.float64).reshape(-1, 2), np.asarray(face_uv, dtype=np.int64).reshape(-1, 3))


def used_texels(mesh: ObjMesh, height: int, width: int) -> np.ndarray:
    """(H, W) bool: texels covered by the mesh's UV triangles (rasterised, edges included)."""
    ok = (mesh.face_uv >= 0).all(axis=1)
    corners = mesh.uv[mesh.face_uv[ok]]
    # OBJ v runs up from the image's bottom row; texel centres at (i + 0.5)
    xy = np.stack([corners[..., 0] * width - 0.5, (1.0 - corners[..., 1]) * height - 0.5], axis=-1)
    mask = Image.new("L", (width, height), 0)
    draw = ImageDraw.Draw(mask)
    for tri in xy.tolist():
        draw.polygon([tuple(p) for p in tri], fill=255, outline=255)
    return np.asarray(mask) > 0


def pad_texture(image: np.ndarray, used: np.ndarray) -> np.ndarray:
    """(H, W, 3) uint8 ``image`` with every unused texel set to the colour of the nearest used ones.

    Texture atlases leave black between their UV islands. A GPU renderer samples a
    minified texture from its mip-maps, which average the islands with that black: the
    YCB mug (a 2048² atlas, ~60 px on screen) rendered at a quarter of its colour. Filled
    by pull-push: used texels are averaged down a pyramid (2×2 sums of colour and weight)
    and every empty texel takes the colour of the finest level that covers it.
    """
    colour = image.astype(np.float32) * used[..., None]
    weight = used.astype(np.float32)
    levels = [(colour, weight)]
    while weight.shape[0] > 1 or weight.shape[1] > 1:
        h, w = weight.shape
        ph, pw = h % 2, w % 2
        c = np.pad(colour, ((0, ph), (0, pw), (0, 0)))
        wt = np.pad(weight, ((0, ph), (0, pw)))
        colour = c.reshape(c.shape[0] // 2, 2, c.shape[1] // 2, 2, 3).sum(axis=(1, 3))
        weight = wt.reshape(wt.shape[0] // 2, 2, wt.shape[1] // 2, 2).sum(axis=(1, 3))
        levels.append((colour, weight))
    fill = levels[-1][0] / np.maximum(levels[-1][1], 1e-6)[..., None]
    for c, wt in reversed(levels[:-1]):
        up = np.repeat(np.repeat(fill, 2, axis=0), 2, axis=1)[: wt.shape[0], : wt.shape[1]]
        fill = np.where(wt[..., None] > 0, c / np.maximum(wt, 1e-6)[..., None], up)
    out = np.where(used[..., None], image, np.clip(np.rint(fill), 0, 255).astype(np.uint8))
    return out.astype(np.uint8)


@functools.lru_cache(maxsize=16)
def padded_texture_png(obj: Path, png: Path) -> bytes:
    """PNG bytes of ``png`` padded by :func:`pad_texture` over the UV islands of ``obj`` (cached)."""
    image = np.asarray(Image.open(png).convert("RGB"))
    padded = pad_texture(image, used_texels(load_obj(obj), *image.shape[:2]))
    buf = io.BytesIO()
    Image.fromarray(padded).save(buf, format="PNG", compress_level=1)
    return buf.getvalue()


def _placement(spec: ScanSpec, root: Path) -> tuple[float, np.ndarray]:
    """(scale, offset): body-frame point = scale * file point + offset (footprint centred, bottom at z = 0)."""
    verts = np.concatenate([load_obj(root / spec.folder / obj).vertices for obj, _ in spec.parts])
    lo, hi = verts.min(0), verts.max(0)
    scale = spec.scale if spec.scale is not None else CABINET_WIDTH_M / float(hi[0] - lo[0])
    offset = -scale * np.array([(lo[0] + hi[0]) / 2, (lo[1] + hi[1]) / 2, lo[2]])
    return scale, offset


def surface_points(spec: ScanSpec, root: Path | None = None, spacing: float = 0.0015, seed: int = 0) -> np.ndarray:
    """(M, 3) float32 points on the object's triangles, body frame, metres, ~one per ``spacing``² (area-weighted)."""
    root = meshes_root(root)
    scale, offset = _placement(spec, root)
    rng = np.random.default_rng(seed)
    tris = []
    for obj, _ in spec.parts:
        mesh = load_obj(root / spec.folder / obj)
        tris.append(mesh.vertices[mesh.faces] * scale + offset)
    tri = np.concatenate(tris)
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    n = int(np.clip(area.sum() / spacing**2, 10_000, 2_000_000))
    pick = rng.choice(len(tri), size=n, p=area / area.sum())
    a, b = rng.random((2, n, 1))
    flip = a + b > 1
    a, b = np.where(flip, 1 - a, a), np.where(flip, 1 - b, b)
    t = tri[pick]
    pts = t[:, 0] + a * (t[:, 1] - t[:, 0]) + b * (t[:, 2] - t[:, 0])
    return np.concatenate([tri.reshape(-1, 3), pts]).astype(np.float32)


def scan_mjcf(spec: ScanSpec, root: Path | None = None) -> tuple[str, dict[str, bytes]]:
    """The MJCF of the table, the default cameras and the object as mocap body ``scan``, and its
    assets: part i's texture as ``tex{i}.png``, padded by :func:`pad_texture`."""
    root = meshes_root(root)
    if root is None or not (root / spec.folder).is_dir():
        raise NotFoundError(f"scan folder {spec.folder} not found under {MESHES_DIR}")
    scale, offset = _placement(spec, root)
    assets, geoms, files = [], [], {}
    for i, (obj, png) in enumerate(spec.parts):
        files[f"tex{i}.png"] = padded_texture_png(root / spec.folder / obj, root / spec.folder / png)
        assets.append(f'<texture name="tex{i}" type="2d" file="tex{i}.png"/>'
                      f'<material name="mat{i}" texture="tex{i}" specular="0.2" shininess="0.2"/>'
                      f'<mesh name="mesh{i}" file="{root / spec.folder / obj}" scale="{scale:.9g} {scale:.9g} {scale:.9g}" '
                      'inertia="shell"/>')
        geoms.append(f'<geom name="scan/part{i}" type="mesh" mesh="mesh{i}" material="mat{i}" pos="{fmt(offset)}" '
                     'contype="0" conaffinity="0" group="0"/>')
    cams = "".join(camera_mjcf(c) for c in default_cameras())
    return f"""
<mujoco model="scan_{spec.folder}">
  <compiler angle="radian"/>
  <visual><global offwidth="640" offheight="480"/>
    {HEADLIGHT_XML}</visual>
  <asset>{TABLE_ASSETS_XML}
    {''.join(assets)}
  </asset>
  <worldbody>{STAGE_XML}
    {cams}
    <body name="scan" mocap="true" pos="0.5 0 0">{''.join(geoms)}</body>
  </worldbody>
</mujoco>
""", files


RENDERINGS = ("mujoco/textured", "mujoco/untextured", "raycast/flat", "raycast/lambert", "raycast/specular",
              "raycast/untextured")
"""``renderer/appearance`` of a scan render: MuJoCo's OpenGL renderer (the scan's texture,
or with it removed: grey material) or :class:`~kdil_studio.sim.raycast.RaycastRenderer`
with an :data:`~kdil_studio.sim.raycast.APPEARANCES` mode."""
RENDERER_SETS = {"mujoco": ("mujoco/textured", "mujoco/untextured"),
                 "raycast": ("raycast/flat", "raycast/lambert", "raycast/untextured"),
                 "all": ("mujoco/textured", "mujoco/untextured", "raycast/flat", "raycast/lambert", "raycast/untextured")}
"""What ``bench matching --renderer`` runs the scans under."""


def orient_normals(model: mujoco.MjModel) -> int:
    """Flip, in place, every mesh normal of ``model`` that points against the winding of the
    faces that use it; returns how many were flipped.

    The YCB mug's OBJ has 52 % of its ``vn`` inverted (against its outward winding, volume
    > 0): lit, those faces got only ambient light, and with its texture's mip-map gaps the
    mug rendered near black."""
    flipped = 0
    for mid in range(model.nmesh):
        va, fa, fn = model.mesh_vertadr[mid], model.mesh_faceadr[mid], model.mesh_facenum[mid]
        na, nn = model.mesh_normaladr[mid], model.mesh_normalnum[mid]
        tri = model.mesh_vert[va:va + model.mesh_vertnum[mid]][model.mesh_face[fa:fa + fn]].astype(np.float64)
        winding = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        corner = model.mesh_facenormal[fa:fa + fn]
        normals = model.mesh_normal[na:na + nn]
        vote = np.zeros(nn)
        np.add.at(vote, corner.ravel(), np.einsum("fcd,fd->fc", normals[corner], winding).ravel())
        flip = vote < 0
        model.mesh_normal[na:na + nn][flip] *= -1.0
        flipped += int(flip.sum())
    return flipped


class ScanWorld:
    """A scanned object on the table, posed by :meth:`set_pose`, rendered by the default cameras.

    ``rendering`` is one of :data:`RENDERINGS`; ``appearance_seed`` seeds the ray caster's
    procedural albedos.

    Duck-types the parts of :class:`~kdil_studio.sim.world.SimEnv` that
    :func:`~kdil_studio.bench.scenes.render_scene` reads (``model``, ``data``, ``cameras``,
    ``geom_object``, ``render_views``); the object is task object 0.
    """

    def __init__(self, spec: ScanSpec, root: Path | None = None, rendering: str = "mujoco/textured",
                 appearance_seed: int = 0) -> None:
        if rendering not in RENDERINGS and not rendering.startswith("raycast/"):
            raise InputError(f"unknown scan rendering {rendering!r}; use one of {', '.join(RENDERINGS)}")
        self.spec = spec
        self.rendering = rendering
        self._appearance = None
        if rendering.startswith("raycast/"):
            self._appearance = Appearance(rendering.split("/", 1)[1], seed=appearance_seed)
        self.model = mujoco.MjModel.from_xml_string(*scan_mjcf(spec, root))
        orient_normals(self.model)
        self.data = mujoco.MjData(self.model)
        self.cameras = default_cameras()
        self.body = int(mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_BODY, "scan"))
        self.geom_object = np.where(self.model.geom_bodyid == self.body, 0, -1).astype(np.int16)
        self._renderer: Renderer | RaycastRenderer | None = None
        if rendering == "mujoco/untextured":
            mats = np.unique(self.model.geom_matid[self.geom_object == 0])
            self.model.mat_texid[mats] = -1
            self.model.mat_rgba[mats] = (*UNTEXTURED_RGB, 1.0)
        mujoco.mj_forward(self.model, self.data)

    def set_pose(self, position: np.ndarray, yaw: float) -> None:
        """Put the object's footprint centre at ``position`` (3,) with yaw ``yaw`` rad."""
        mocap = int(self.model.body_mocapid[self.body])
        self.data.mocap_pos[mocap] = position
        self.data.mocap_quat[mocap] = quat_about_z(yaw)
        mujoco.mj_forward(self.model, self.data)

    def pose(self) -> np.ndarray:
        """(4, 4) float64 object pose in the base frame."""
        return body_pose_matrix(self.data, self.body)

    def render_views(self) -> dict:
        if self._renderer is None:
            if self._appearance is None:
                self._renderer = Renderer(self.model, self.cameras)
            else:
                self._renderer = RaycastRenderer(self.model, self.cameras, self._appearance,
                                                 object_geoms=np.flatnonzero(self.geom_object == 0))
        return self._renderer.render(self.data)

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
        self._renderer = None


def random_pose(kind: str, rng: np.random.Generator) -> tuple[np.ndarray, float]:
    """A random table pose (position (3,), yaw) for an object of ``kind``."""
    if kind == "cabinet":
        xy = np.array([rng.uniform(0.52, 0.60), rng.uniform(-0.08, 0.08)])
        # the front (-y of the mesh) faces between the front (+x) and side (-y) cameras, ±30°
        yaw = np.pi / 4 + rng.uniform(-np.pi / 6, np.pi / 6)
    else:
        xy = np.array([rng.uniform(0.42, 0.64), rng.uniform(-0.18, 0.18)])
        yaw = rng.uniform(-np.pi, np.pi)
    return np.array([*xy, 0.0005]), float(yaw)


def body_points_at(scene: EvalScene, world: ScanWorld, template: KnowledgeTemplate) -> np.ndarray:
    """(K, 3) object-frame noise-free points at the template keypoints' source pixels."""
    T = scene.body_poses[world.body]
    out = []
    for kp in template.keypoints:
        p, _ = scene.exact_at(kp.camera, kp.pixel)
        out.append(T[:3, :3].T @ (p - T[:3, 3]))
    return np.array(out)


def _oracle(points_obj: np.ndarray, on_object: np.ndarray, half: np.ndarray) -> np.ndarray:
    """(N, 5) oracle features ``[background, 1, x/hx, y/hy, z/hz]`` (background rows ``[1, 0, ...]``)."""
    f = np.zeros((len(points_obj), 5), dtype=np.float32)
    f[on_object, 1] = 1.0
    f[on_object, 2:] = points_obj[on_object] / half
    f[~on_object, 0] = 1.0
    return f


def scan_category(folder: str, rendering: str = "mujoco/textured") -> str:
    """The row category of a scan under a rendering: ``scan:<folder>``, ``scan:<folder> [<rendering>]``
    for any rendering but MuJoCo's textured one."""
    return f"scan:{folder}" if rendering == "mujoco/textured" else f"scan:{folder} [{rendering}]"


def run(extractor, quick: bool = False, seed: int = 0, n_poses: int | None = None, root: Path | None = None,
        renderings: tuple[str, ...] = ("mujoco/textured",), folders: tuple[str, ...] | None = None,
        echo: Callable[[str], None] = lambda s: None) -> tuple[list[dict], dict]:
    """Rows ``category =`` :func:`scan_category` for every scan (or those in ``folders``) under every
    one of ``renderings`` (see the module docstring; the template is made on pose 0 of the same
    rendering, the poses are the same under each), and per-scan info."""
    from kdil_studio.bench.matching_accuracy import ORACLE, ROW_FIELDS, match_all
    from kdil_studio.bench.tally import Tally
    from kdil_studio.matching.params import MatchParams
    from kdil_studio.template.sampling import sample_keypoints
    from kdil_studio.template.model import Provenance, template_from_cloud
    from kdil_studio.template.surface import object_surface

    root = meshes_root(root)
    n = n_poses if n_poses is not None else (N_POSES_QUICK if quick else N_POSES)
    tally, info = Tally(), {}
    params = MatchParams()
    backend = extractor.backend()
    shipped = shipped_scan_templates(backend)
    labels = load_labels() if shipped else {}
    for spec, rendering in ((s, r) for s in SCANS for r in renderings):
        if folders is not None and spec.folder not in folders:
            continue
        if not (root / spec.folder).is_dir():
            echo(f"scan {spec.folder}: folder missing, skipped")
            continue
        category = scan_category(spec.folder, rendering)
        world = ScanWorld(spec, root, rendering=rendering)
        rng = np.random.default_rng([seed, len(spec.folder)])
        half = None
        template = otemplate = None
        cross = shipped.get(spec.kind) if spec.folder in labels else None
        on_handle = HandleCheck(spec, root) if cross is not None and spec.kind == "mug" else None
        for j in range(n):
            world.set_pose(*random_pose(spec.kind, rng))
            scene = render_scene(world, extractor, np.random.default_rng([seed, j]), voxel=VOXEL_M,
                                 workspace=SCAN_WORKSPACE, seed=j)
            on = scene.object_index == 0
            pts_obj = scene.body_frame_points()
            if j == 0:
                half = np.maximum(np.abs(pts_obj[on]).max(0), 0.01).astype(np.float32)
                idx = sample_keypoints(scene.cloud, 12, mask=on, seed=seed)
                template = template_from_cloud(scene.cloud, idx, name=f"{spec.folder}-fps", category=category,
                                               backend=backend, provenance=Provenance.now())
                kp_obj = body_points_at(scene, world, template)
                viewed = template.with_views(extra_views(world, extractor, scene, idx, seed, spec))
                surfaced = template.with_surface(object_surface(scene.cloud.points, on, template.positions))
                of = _oracle(kp_obj, np.ones(len(kp_obj), bool), half)
                otemplate = KnowledgeTemplate(
                    name=template.name + "-oracle", category=category, backend=FeatureBackend(ORACLE, 5, ""),
                    keypoints=tuple(Keypoint(k.name, k.position, f, k.pixel, k.camera)
                                    for k, f in zip(template.keypoints, of)),
                    provenance=template.provenance)
                info[category] = {"n_points_object": int(on.sum()), "extent_m": (2 * half).tolist()}
                continue
            T = world.pose()
            truth = (kp_obj @ T[:3, :3].T + T[:3, 3]).astype(np.float32)
            templates = {"fps": template, "fps+surface": surfaced, "fps+views": viewed}
            truths = dict.fromkeys(templates, truth)
            if cross is not None:
                lab = np.stack([labels[spec.folder][name] for name in cross.names])
                templates["shipped"], truths["shipped"] = cross, (lab @ T[:3, :3].T + T[:3, 3]).astype(np.float32)
            results = {}
            match_all(tally, category, backend.name, templates, truths, scene, params, seed=j, results=results)
            if on_handle is not None:
                on_handle.add(results, cross, T)
            oscene = scene.with_features(_oracle(np.nan_to_num(pts_obj), on, half))
            match_all(tally, category, ORACLE, {"fps": otemplate}, {"fps": truth}, oscene, params, seed=j,
                      tables=("in",))
            echo(f"{category}: pose {j}/{n - 1}")
        world.close()
        if on_handle is not None:
            info[category]["shipped_handle_on_handle"] = on_handle.rates()
    return tally.rows(ROW_FIELDS), info


def extra_views(world: ScanWorld, extractor, scene: EvalScene, indices: np.ndarray, seed: int,
                spec: ScanSpec) -> list[list[np.ndarray]]:
    """Per keypoint at cloud ``indices`` of ``scene``, its features in :data:`EXTRA_VIEWS` more
    renders of ``world`` in random poses of their own stream (``[seed, len(folder), 1]``, not the
    bench's poses) that see it; leaves the world in the last of those poses."""
    from kdil_studio.bench.shipped_templates import located_features

    rng = np.random.default_rng([seed, len(spec.folder), 1])
    others = []
    for i in range(EXTRA_VIEWS):
        world.set_pose(*random_pose(spec.kind, rng))
        others.append(render_scene(world, extractor, np.random.default_rng([seed, 1_000_000 + i]), voxel=VOXEL_M,
                                   workspace=SCAN_WORKSPACE, seed=1_000_000 + i))
    return located_features(scene, indices, others, 0)


def labelled_surfaces(root: Path | None = None) -> dict[str, tuple[str, np.ndarray]]:
    """folder -> (kind, (M, 3) body-frame surface points) of every scanned mug and tool found,
    the input of :func:`kdil_studio.bench.scan_labels.compute_labels`."""
    root = meshes_root(root)
    return {s.folder: (s.kind, surface_points(s, root)) for s in SCANS
            if s.kind in ("mug", "tool") and root is not None and (root / s.folder).is_dir()}


HANDLE_ON_M = 0.01
"""A matched handle keypoint is on the handle when the scan's handle surface is this close."""


def shipped_scan_templates(backend) -> dict[str, KnowledgeTemplate]:
    """kind ("mug", "tool") -> the shipped template, where it was made with ``backend``."""
    from kdil_studio.template.packaged import SHIPPED_DIR

    out = {}
    for kind in ("mug", "tool"):
        path = SHIPPED_DIR / f"{kind}.json"
        if path.is_file():
            t = KnowledgeTemplate.load(path)
            if t.backend == backend:
                out[kind] = t
    return out


class HandleCheck:
    """Per method (table in), the share of a mug template's ``handle_*`` keypoints matched within
    :data:`HANDLE_ON_M` of the scan's handle surface (:func:`~kdil_studio.bench.scan_labels.mug_handle_mask`)."""

    def __init__(self, spec: ScanSpec, root: Path) -> None:
        from scipy.spatial import cKDTree

        pts = surface_points(spec, root)
        self._tree = cKDTree(pts[mug_handle_mask(pts)])
        self._hits: dict[str, list[bool]] = {}

    def add(self, results: dict, template: KnowledgeTemplate, T: np.ndarray) -> None:
        """Tally one pose: ``results`` from :func:`match_all`, the object pose ``T`` (4, 4)."""
        k = [i for i, name in enumerate(template.names) if name.startswith("handle")]
        for (table, tname, label), result in results.items():
            if table == "in" and tname == "shipped":
                body = (result.positions[k] - T[:3, 3]) @ T[:3, :3]
                dist, _ = self._tree.query(body)
                self._hits.setdefault(label, []).extend((dist < HANDLE_ON_M).tolist())

    def rates(self) -> dict[str, float]:
        return {label: float(np.mean(h)) for label, h in self._hits.items()}
