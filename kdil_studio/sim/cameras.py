"""Simulated RGB-D cameras: the default rig, its MJCF, offscreen rendering, D435-like depth noise.

Frames: MuJoCo cameras look along their -z axis with y up (OpenGL); a
:class:`~kdil_studio.geometry.camera.Camera` looks along +z with y down (OpenCV). The
MJCF camera therefore has ``xyaxes = (x_cv, -y_cv)`` and sits at ``T_base_cam[:3, 3]``
(world frame == robot base frame).

Intrinsics: MuJoCo renders square pixels (fx == fy) with the principal point at the
image centre, ``fovy = 2 atan(H / (2 fy))``. In the pixel-centre convention of
``camera.py`` the centre is ``((W - 1) / 2, (H - 1) / 2)``, which is what
:meth:`Camera.look_at` uses by default. :func:`camera_mjcf` refuses other intrinsics, so a
Camera exported with a simulated episode holds exactly the intrinsics MuJoCo rendered.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from xml.sax.saxutils import quoteattr

import mujoco
import numpy as np

from kdil_studio.errors import InputError, NotFoundError
from kdil_studio.geometry.camera import Camera

_TARGET = (0.52, 0.0, 0.02)
"""Point both default cameras look at: the middle of the workspace, just above the table."""

_POSE_TOLERANCE = 1e-4
"""Max deviation (metres, and rotation-matrix entries) between a model camera and its Camera."""

_CENTRE_TOLERANCE = 1e-3
"""Max offset (pixels) of cx, cy from the image centre, and of fx from fy, MuJoCo can render."""

_FAR_FRACTION = 0.999
"""Depths beyond this fraction of the far clipping plane hit nothing (background)."""

_GEOM = int(mujoco.mjtObj.mjOBJ_GEOM)
"""Object type code of geoms in MuJoCo's segmentation image (an int: comparing with the enum is slow)."""

EDGE_JUMP_M = 0.02
"""Depth jump to a 4-neighbour (metres) above which a pixel is an edge pixel."""

EDGE_DROPOUT = 0.5
"""Probability that an edge pixel reads 0 (invalid) under noise."""


def noise_std(z: np.ndarray | float) -> np.ndarray:
    """Depth noise standard deviation, metres, at depth ``z`` (metres): ``0.001 + 0.0025 z²``.

    3.5 mm at 1 m, 11 mm at 2 m (0.55 %): quadratic in z like stereo disparity error
    (σ_z = z² σ_d / (f B)), inside the D435 datasheet bound of ≤ 2 % RMS at 2 m.
    """
    z = np.asarray(z, dtype=np.float32)
    return (np.float32(0.001) + np.float32(0.0025) * z * z).astype(np.float32)


def default_cameras() -> list[Camera]:
    """The two fixed cameras of the simulated rig, 640×480, D435-like (fx = fy = 615 px).

    - ``"front"``: eye (1.40, 0, 0.60) m, opposite the robot, looking back at the workspace.
    - ``"side"``: eye (0.55, -0.85, 0.55) m, on the robot's right.

    Both look at (0.52, 0, 0.02); the volume x ∈ [0.3, 0.75], y ∈ [-0.3, 0.3],
    z ∈ [0, 0.25] m projects ≥ 45 px inside both images, at depths 0.6–1.3 m.
    Principal points are the image centre (319.5, 239.5); depth range 0.1–3.0 m.
    """
    return [
        Camera.look_at("front", eye=(1.40, 0.0, 0.60), target=_TARGET),
        Camera.look_at("side", eye=(0.55, -0.85, 0.55), target=_TARGET),
    ]


def _check_renderable(camera: Camera) -> None:
    """Raise InputError if MuJoCo cannot render ``camera``'s intrinsics exactly."""
    if (
        abs(camera.fx - camera.fy) > _CENTRE_TOLERANCE
        or abs(camera.cx - (camera.width - 1) / 2) > _CENTRE_TOLERANCE
        or abs(camera.cy - (camera.height - 1) / 2) > _CENTRE_TOLERANCE
    ):
        raise InputError(
            f"camera {camera.name!r}: MuJoCo renders only fx == fy and a centred principal point "
            f"((W-1)/2, (H-1)/2); got fx={camera.fx}, fy={camera.fy}, cx={camera.cx}, cy={camera.cy}"
        )


def _fovy_deg(camera: Camera) -> float:
    """Vertical field of view in degrees that MuJoCo needs for ``camera.fy``."""
    return math.degrees(2.0 * math.atan(camera.height / (2.0 * camera.fy)))


def _mujoco_axes(camera: Camera) -> np.ndarray:
    """(3, 3) float64 rotation camera → world with MuJoCo's axes (x right, y up, z back) as columns."""
    rot = camera.T_base_cam[:3, :3].astype(np.float64)
    return rot * np.array([1.0, -1.0, -1.0])


def camera_mjcf(camera: Camera) -> str:
    """A ``<camera .../>`` element for ``<worldbody>`` that renders as ``camera``.

    Raises:
        InputError: if fx != fy or the principal point is off-centre (see module docstring).
    """
    _check_renderable(camera)
    axes = _mujoco_axes(camera)
    pos = " ".join(f"{v:.9g}" for v in camera.T_base_cam[:3, 3])
    xyaxes = " ".join(f"{v:.9g}" for v in np.concatenate([axes[:, 0], axes[:, 1]]))
    return f'<camera name={quoteattr(camera.name)} pos="{pos}" xyaxes="{xyaxes}" fovy="{_fovy_deg(camera):.9g}"/>'


@dataclass(frozen=True)
class RenderedView:
    """One camera's rendered frame."""

    rgb: np.ndarray
    """(H, W, 3) uint8 color."""
    depth_m: np.ndarray
    """(H, W) float32 depth along the optical axis (camera z), metres; 0 where nothing was hit."""
    geom_id: np.ndarray
    """(H, W) int32 MuJoCo geom id of the visible surface; -1 for background and non-geoms."""


_SEGMENT = int(mujoco.mjtRndFlag.mjRND_SEGMENT)
_IDCOLOR = int(mujoco.mjtRndFlag.mjRND_IDCOLOR)


class _Target:
    """One GL context and MuJoCo render context of one image size, with reusable read buffers."""

    def __init__(self, model: mujoco.MjModel, width: int, height: int, samples: int) -> None:
        self.gl = mujoco.GLContext(width, height)
        self.gl.make_current()
        quality = model.vis.quality
        saved = quality.offsamples
        quality.offsamples = samples  # MjrContext sizes its offscreen framebuffer from the model
        try:
            # Nothing is drawn with fonts; the scale did not change creation or render time.
            self.con = mujoco.MjrContext(model, mujoco.mjtFontScale.mjFONTSCALE_50)
        finally:
            quality.offsamples = saved
        mujoco.mjr_setBuffer(mujoco.mjtFramebuffer.mjFB_OFFSCREEN, self.con)
        self.con.readDepthMap = mujoco.mjtDepthMap.mjDEPTH_ZEROFAR  # reverse Z: near -> 1, far -> 0
        self.rect = mujoco.MjrRect(0, 0, width, height)
        self.color = np.empty((height, width, 3), dtype=np.uint8)
        self.idcolor = np.empty((height, width, 3), dtype=np.uint8)
        self.depth = np.empty((height, width), dtype=np.float32)
        self.scratch = np.empty((height, width), dtype=np.float32)

    def free(self) -> None:
        self.gl.make_current()
        self.con.free()
        self.gl.free()


class Renderer:
    """Offscreen renderer of rgb, depth and geom segmentation for named model cameras.

    Each Camera renders at its own (width, height); one GL context is kept per distinct
    size. Sites are hidden so only geoms are imaged. Call :meth:`close` (or use ``with``)
    to release the GL contexts.

    Per camera the scene is updated once and drawn twice: a lit pass read as RGB, and a
    segmentation pass (geoms drawn in flat id colours) whose colour and depth buffers are
    read together, giving the geom ids and the depth.

    Args:
        model: a compiled model holding a camera element per Camera (see :func:`camera_mjcf`).
        cameras: the cameras to render, matched to model cameras by name.
        samples: multisample anti-aliasing samples of the RGB pass (MuJoCo's
            ``offsamples``; the model's own value is ignored). 0, the default, renders
            without MSAA: under software OpenGL (llvmpipe) 4 samples make every pass
            about 4x slower, and the id colours and depths are then exact at pixel centres.

    Raises:
        NotFoundError: a camera name is not in the model.
        InputError: a model camera's pose or fovy differs from its Camera, or the model's
            offscreen framebuffer (``<visual><global offwidth offheight/>``) is too small.
    """

    def __init__(self, model: mujoco.MjModel, cameras: list[Camera], *, samples: int = 0) -> None:
        self._model = model
        self._cameras = list(cameras)
        self._ids = [self._camera_id(camera) for camera in self._cameras]
        data = mujoco.MjData(model)
        mujoco.mj_kinematics(model, data)
        mujoco.mj_camlight(model, data)
        for camera, cam_id in zip(self._cameras, self._ids):
            self._check_model_camera(camera, cam_id, data)
        if samples < 0:
            raise InputError(f"samples must be >= 0, got {samples}")
        self._option = mujoco.MjvOption()
        self._option.sitegroup[:] = 0
        self._perturb = mujoco.MjvPerturb()
        self._mjv_camera = mujoco.MjvCamera()
        self._mjv_camera.type = mujoco.mjtCamera.mjCAMERA_FIXED
        self._scene = mujoco.MjvScene(model, maxgeom=10000)
        self._targets: dict[tuple[int, int], _Target] = {}
        for camera in self._cameras:
            size = (camera.height, camera.width)
            if size not in self._targets:
                self._targets[size] = _Target(model, camera.width, camera.height, samples)
        self._lut = np.full(256, -1, dtype=np.int32)
        """Id colour (segid + 1) -> geom id, -1 for background and non-geoms; grown on demand."""

    def _camera_id(self, camera: Camera) -> int:
        cam_id = mujoco.mj_name2id(self._model, mujoco.mjtObj.mjOBJ_CAMERA, camera.name)
        if cam_id < 0:
            raise NotFoundError(f"camera {camera.name!r} is not in the MuJoCo model; add camera_mjcf(camera) to worldbody")
        return cam_id

    def _check_model_camera(self, camera: Camera, cam_id: int, data: mujoco.MjData) -> None:
        vis = self._model.vis.global_
        if camera.width > vis.offwidth or camera.height > vis.offheight:
            raise InputError(
                f"camera {camera.name!r} is {camera.width}x{camera.height} but the model's offscreen buffer is "
                f"{vis.offwidth}x{vis.offheight}; set <visual><global offwidth offheight/> in the MJCF"
            )
        pose_error = max(
            float(np.abs(data.cam_xpos[cam_id] - camera.T_base_cam[:3, 3]).max()),
            float(np.abs(data.cam_xmat[cam_id].reshape(3, 3) - _mujoco_axes(camera)).max()),
        )
        fovy_error = abs(float(self._model.cam_fovy[cam_id]) - _fovy_deg(camera))
        if pose_error > _POSE_TOLERANCE or fovy_error > _POSE_TOLERANCE:
            raise InputError(
                f"model camera {camera.name!r} differs from its Camera (pose by {pose_error:.2g}, fovy by "
                f"{fovy_error:.2g} deg); build it with camera_mjcf(camera)"
            )

    @property
    def cameras(self) -> list[Camera]:
        """The rendered cameras, in the order given."""
        return list(self._cameras)

    def _segment_lut(self) -> np.ndarray:
        """(n,) int32 map from id colour (scene segid + 1; 0 = background) to geom id or -1."""
        scene = self._scene
        ngeom = scene.ngeom
        if ngeom + 1 > self._lut.size:
            self._lut = np.full(1 << int(ngeom).bit_length(), -1, dtype=np.int32)
        lut = self._lut
        lut.fill(-1)
        for geom in scene.geoms[:ngeom]:
            if geom.objtype == _GEOM and geom.segid >= 0:
                lut[geom.segid + 1] = geom.objid
        return lut

    def _metric_depth(self, target: _Target, out: np.ndarray) -> None:
        """Reverse-Z depth buffer of ``target`` -> metres along camera z in ``out`` (flipped upright).

        With near n and far f, a perspective view depth D lands in the reverse-Z buffer at
        d = n (f - D) / (D (f - n)) (d = 1 at D = n, 0 at D = f); inverting,
        D = n f / (n + d (f - n)). Background (d = 0, i.e. D = f) and depths beyond
        _FAR_FRACTION of f read 0. float32 is enough: D's relative error equals that of
        n + d (f - n), about 1e-7.
        """
        glcam = self._scene.camera[0]
        near = np.float32(glcam.frustum_near)
        far = np.float32(glcam.frustum_far)
        raw = target.depth[::-1]
        if glcam.orthographic:
            np.multiply(raw, near - far, out=out)
            out += far
        else:
            np.multiply(raw, far - near, out=out)
            out += near
            np.divide(near * far, out, out=out)
        out[out >= far * np.float32(_FAR_FRACTION)] = 0.0

    def render(self, data: mujoco.MjData) -> dict[str, RenderedView]:
        """Render every camera for the current state of ``data`` (kinematics must be up to date).

        Returns:
            Camera name → its :class:`RenderedView`, in camera order.
        """
        scene, option, mjv_camera = self._scene, self._option, self._mjv_camera
        views = {}
        for camera, cam_id in zip(self._cameras, self._ids):
            target = self._targets[(camera.height, camera.width)]
            target.gl.make_current()
            mjv_camera.fixedcamid = cam_id
            mujoco.mjv_updateScene(
                self._model, data, option, self._perturb, mjv_camera, mujoco.mjtCatBit.mjCAT_ALL, scene
            )
            # Lit pass: RGB only.
            mujoco.mjr_render(target.rect, scene, target.con)
            mujoco.mjr_readPixels(target.color, None, target.rect, target.con)
            # Segmentation pass: id colours and depth in one read.
            flags = scene.flags
            flags[_SEGMENT] = 1
            flags[_IDCOLOR] = 1
            try:
                mujoco.mjr_render(target.rect, scene, target.con)
            finally:
                flags[_SEGMENT] = 0
                flags[_IDCOLOR] = 0
            mujoco.mjr_readPixels(target.idcolor, target.depth, target.rect, target.con)
            # GL rows run bottom-up: flip while copying into the returned arrays.
            lut = self._segment_lut()
            idc = target.idcolor[::-1]
            if lut.size <= 256:  # every id colour fits in the red channel
                geom_id = lut.take(idc[..., 0])  # take: ~1.5x faster than lut[...] here
            else:
                code = idc[..., 0].astype(np.int32)
                code |= idc[..., 1].astype(np.int32) << 8
                code |= idc[..., 2].astype(np.int32) << 16
                np.clip(code, 0, lut.size - 1, out=code)
                geom_id = lut.take(code)
            depth = np.empty((camera.height, camera.width), dtype=np.float32)
            self._metric_depth(target, depth)
            rgb = target.color[::-1].copy()
            views[camera.name] = RenderedView(rgb=rgb, depth_m=depth, geom_id=geom_id)
        return views

    def close(self) -> None:
        """Release the GL contexts; the renderer cannot render afterwards."""
        for target in self._targets.values():
            target.free()
        self._targets.clear()

    def __enter__(self) -> Renderer:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _edge_mask(depth_m: np.ndarray) -> np.ndarray:
    """(H, W) bool: pixels whose depth jumps by more than EDGE_JUMP_M to a 4-neighbour.

    ``depth_m`` must hold 0 at invalid pixels, so valid pixels next to invalid ones are edges.
    """
    edge = np.zeros(depth_m.shape, dtype=bool)
    jump_v = np.abs(np.diff(depth_m, axis=0)) > EDGE_JUMP_M
    jump_h = np.abs(np.diff(depth_m, axis=1)) > EDGE_JUMP_M
    edge[:-1] |= jump_v
    edge[1:] |= jump_v
    edge[:, :-1] |= jump_h
    edge[:, 1:] |= jump_h
    return edge


def add_depth_noise(
    depth_m: np.ndarray,
    rng: np.random.Generator,
    enabled: bool = True,
    depth_min: float = 0.1,
    depth_max: float = 3.0,
) -> np.ndarray:
    """Turn exact depth into a D435-like depth image in millimetres.

    With ``enabled``: Gaussian noise of std :func:`noise_std` (z) is added, then pixels
    at depth edges (a jump > :data:`EDGE_JUMP_M` to a 4-neighbour in the exact depth,
    invalid neighbours included) read 0 with probability :data:`EDGE_DROPOUT`. Always:
    values are rounded to whole mm, and pixels whose exact or final depth is outside
    ``[depth_min, depth_max]`` or not finite read 0. With ``enabled=False`` the result is
    exactly ``round(1000 z)`` at valid pixels and ``rng`` is not used.

    Args:
        depth_m: (H, W) float32 depth along the optical axis, metres (0 = nothing hit).
        rng: source of the noise.
        enabled: add noise and edge dropout.
        depth_min: smallest valid depth, metres.
        depth_max: largest valid depth, metres (≤ 65.535).

    Returns:
        (H, W) uint16 depth, millimetres; 0 = invalid.
    """
    depth = np.asarray(depth_m, dtype=np.float32)
    if depth.ndim != 2:
        raise InputError(f"depth_m must be (H, W), got shape {depth.shape}")
    with np.errstate(invalid="ignore"):
        valid = np.isfinite(depth) & (depth >= depth_min) & (depth <= depth_max)
    exact = np.where(valid, depth, np.float32(0.0))
    out = exact
    if enabled:
        out = exact + rng.standard_normal(exact.shape, dtype=np.float32) * noise_std(exact)
        drop = _edge_mask(exact) & (rng.random(exact.shape, dtype=np.float32) < EDGE_DROPOUT)
        valid &= ~drop & (out >= depth_min) & (out <= depth_max)
    return np.where(valid, np.rint(out.astype(np.float64) * 1000.0), 0).astype(np.uint16)
