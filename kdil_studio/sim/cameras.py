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


class Renderer:
    """Offscreen renderer of rgb, depth and geom segmentation for named model cameras.

    Each Camera renders at its own (width, height); one ``mujoco.Renderer`` (one GL
    context) is kept per distinct size. Sites are hidden so only geoms are imaged.
    Call :meth:`close` (or use ``with``) to release the GL contexts.

    Args:
        model: a compiled model holding a camera element per Camera (see :func:`camera_mjcf`).
        cameras: the cameras to render, matched to model cameras by name.

    Raises:
        NotFoundError: a camera name is not in the model.
        InputError: a model camera's pose or fovy differs from its Camera, or the model's
            offscreen framebuffer (``<visual><global offwidth offheight/>``) is too small.
    """

    def __init__(self, model: mujoco.MjModel, cameras: list[Camera]) -> None:
        self._model = model
        self._cameras = list(cameras)
        self._ids = [self._camera_id(camera) for camera in self._cameras]
        data = mujoco.MjData(model)
        mujoco.mj_kinematics(model, data)
        mujoco.mj_camlight(model, data)
        for camera, cam_id in zip(self._cameras, self._ids):
            self._check_model_camera(camera, cam_id, data)
        self._option = mujoco.MjvOption()
        self._option.sitegroup[:] = 0
        self._renderers: dict[tuple[int, int], mujoco.Renderer] = {}
        for camera in self._cameras:
            size = (camera.height, camera.width)
            if size not in self._renderers:
                self._renderers[size] = mujoco.Renderer(model, height=size[0], width=size[1])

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

    def render(self, data: mujoco.MjData) -> dict[str, RenderedView]:
        """Render every camera for the current state of ``data`` (kinematics must be up to date).

        Returns:
            Camera name → its :class:`RenderedView`, in camera order.
        """
        far = np.float32(self._model.vis.map.zfar * self._model.stat.extent * _FAR_FRACTION)
        views = {}
        for camera, cam_id in zip(self._cameras, self._ids):
            renderer = self._renderers[(camera.height, camera.width)]
            renderer.update_scene(data, camera=cam_id, scene_option=self._option)
            rgb = renderer.render()
            renderer.enable_depth_rendering()
            depth = renderer.render()
            renderer.enable_segmentation_rendering()
            seg = renderer.render()
            renderer.disable_segmentation_rendering()
            depth[depth >= far] = 0.0
            geom_id = np.where(seg[..., 1] == _GEOM, seg[..., 0], -1).astype(np.int32)
            views[camera.name] = RenderedView(rgb=rgb, depth_m=depth.astype(np.float32), geom_id=geom_id)
        return views

    def close(self) -> None:
        """Release the GL contexts; the renderer cannot render afterwards."""
        for renderer in self._renderers.values():
            renderer.close()
        self._renderers.clear()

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
