"""Simulated cameras: MJCF export, rendering vs analytic geometry, lifting, depth noise."""

from __future__ import annotations

import itertools
import os

import mujoco
import numpy as np
import pytest

from kdil_studio.errors import InputError, NotFoundError
from kdil_studio.geometry.camera import Camera
from kdil_studio.geometry.cloud import lift
from kdil_studio.sim.cameras import (
    EDGE_DROPOUT,
    Renderer,
    add_depth_noise,
    camera_mjcf,
    default_cameras,
    noise_std,
)

BOX_CENTER = np.array([0.45, 0.10, 0.03])
BOX_HALF = np.array([0.05, 0.04, 0.03])
BOX_YAW = np.radians(30.0)
BALL_CENTER = np.array([0.60, -0.10, 0.04])
BALL_RADIUS = 0.04
TABLE_HALF = 1.0
"""The table is the plane z = 0, |x|, |y| <= TABLE_HALF."""


def scene_xml(cameras: list[Camera]) -> str:
    return f"""<mujoco>
  <worldbody>
    <light pos="0.5 0 2" dir="0 0 -1"/>
    <geom name="table" type="plane" size="{TABLE_HALF} {TABLE_HALF} 0.01" rgba="0.8 0.8 0.8 1"/>
    <geom name="box" type="box" size="{' '.join(map(str, BOX_HALF))}" pos="{' '.join(map(str, BOX_CENTER))}"
          euler="0 0 30" rgba="0.9 0.1 0.1 1"/>
    <geom name="ball" type="sphere" size="{BALL_RADIUS}" pos="{' '.join(map(str, BALL_CENTER))}" rgba="0.1 0.2 0.9 1"/>
    <site name="marker" pos="0.6 0 0.05" size="0.05"/>
    {''.join(camera_mjcf(c) for c in cameras)}
  </worldbody>
</mujoco>"""


def box_rotation() -> np.ndarray:
    c, s = np.cos(BOX_YAW), np.sin(BOX_YAW)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def box_distance(points: np.ndarray) -> np.ndarray:
    """(N,) unsigned distance of base-frame points to the box surface, metres."""
    q = np.abs((points - BOX_CENTER) @ box_rotation()) - BOX_HALF
    outside = np.linalg.norm(np.maximum(q, 0.0), axis=1)
    return np.abs(outside + np.minimum(q.max(axis=1), 0.0))


def ball_distance(points: np.ndarray) -> np.ndarray:
    """(N,) unsigned distance of base-frame points to the sphere surface, metres."""
    return np.abs(np.linalg.norm(points - BALL_CENTER, axis=1) - BALL_RADIUS)


def analytic_render(camera: Camera) -> tuple[np.ndarray, np.ndarray]:
    """Ray-cast the scene: (H, W) label (0 table, 1 box, 2 ball, -1 none) and z depth (m)."""
    v, u = np.mgrid[0 : camera.height, 0 : camera.width]
    rays_cam = np.stack([(u - camera.cx) / camera.fx, (v - camera.cy) / camera.fy, np.ones_like(u, float)], -1)
    rot = camera.T_base_cam[:3, :3].astype(np.float64)
    origin = camera.T_base_cam[:3, 3].astype(np.float64)
    rays = rays_cam.reshape(-1, 3) @ rot.T  # z_cam component of every ray is 1: t is the z depth
    t = np.full((rays.shape[0], 3), np.inf)
    with np.errstate(divide="ignore", invalid="ignore"):
        t_plane = -origin[2] / rays[:, 2]
        hit = origin[:2] + t_plane[:, None] * rays[:, :2]
        t[:, 0] = np.where((t_plane > 0) & np.all(np.abs(hit) <= TABLE_HALF, axis=1), t_plane, np.inf)
        o_box = (origin - BOX_CENTER) @ box_rotation()
        d_box = rays @ box_rotation()
        lo = (-BOX_HALF - o_box) / d_box
        hi = (BOX_HALF - o_box) / d_box
        t_in = np.minimum(lo, hi).max(axis=1)
        t_out = np.maximum(lo, hi).min(axis=1)
        t[:, 1] = np.where((t_in <= t_out) & (t_in > 0), t_in, np.inf)
        oc = origin - BALL_CENTER
        a = np.einsum("ij,ij->i", rays, rays)
        b = rays @ oc
        disc = b * b - a * (oc @ oc - BALL_RADIUS**2)
        t[:, 2] = np.where(disc >= 0, (-b - np.sqrt(disc)) / a, np.inf)
    label = np.where(np.isfinite(t.min(axis=1)), t.argmin(axis=1), -1)
    return label.reshape(v.shape), t.min(axis=1).reshape(v.shape)


@pytest.fixture(scope="module")
def rendered():
    cameras = default_cameras()
    model = mujoco.MjModel.from_xml_string(scene_xml(cameras))
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    try:
        renderer = Renderer(model, cameras)
    except Exception as exc:  # no GL backend at all (EGL and OSMesa both missing)
        pytest.skip(f"no OpenGL backend for MUJOCO_GL={os.environ['MUJOCO_GL']}: {exc}")
    views = renderer.render(data)
    renderer.close()
    geom = {name: mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, name) for name in ("table", "box", "ball")}
    return cameras, views, geom


def test_default_cameras_see_the_workspace() -> None:
    corners = np.array(list(itertools.product([0.3, 0.75], [-0.3, 0.3], [0.0, 0.25])), dtype=np.float32)
    for camera in default_cameras():
        assert (camera.width, camera.height, camera.fx, camera.fy) == (640, 480, 615.0, 615.0)
        assert (camera.cx, camera.cy, camera.depth_min, camera.depth_max) == (319.5, 239.5, 0.1, 3.0)
        uv, z = camera.project(corners)
        assert uv.min() >= 45 and uv[:, 0].max() <= 640 - 45 and uv[:, 1].max() <= 480 - 45, camera.name
        assert 0.5 < z.min() and z.max() < 1.4


def test_camera_mjcf_round_trips_pose_and_fovy() -> None:
    camera = default_cameras()[1]
    model = mujoco.MjModel.from_xml_string(f"<mujoco><worldbody>{camera_mjcf(camera)}</worldbody></mujoco>")
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    np.testing.assert_allclose(data.cam_xpos[0], [0.55, -0.85, 0.55], atol=1e-6)
    # MuJoCo's camera axes: x = OpenCV x, y = -OpenCV y, z = -OpenCV z (looks along -z).
    np.testing.assert_allclose(data.cam_xmat[0].reshape(3, 3), camera.T_base_cam[:3, :3] * [1, -1, -1], atol=1e-6)
    assert model.cam_fovy[0] == pytest.approx(np.degrees(2 * np.arctan(240 / 615.0)), abs=1e-6)
    with pytest.raises(InputError, match="fx == fy"):
        camera_mjcf(Camera.look_at("c", (1, 0, 1), (0, 0, 0), fx=600.0, fy=615.0))
    with pytest.raises(InputError, match="centred principal point"):
        camera_mjcf(Camera.look_at("c", (1, 0, 1), (0, 0, 0), cx=330.0))


def test_renderer_refuses_mismatched_cameras() -> None:
    front, side = default_cameras()
    model = mujoco.MjModel.from_xml_string(f"<mujoco><worldbody>{camera_mjcf(front)}</worldbody></mujoco>")
    with pytest.raises(NotFoundError, match="'side' is not in the MuJoCo model"):
        Renderer(model, [side])
    moved = Camera.look_at("front", (1.3, 0.0, 0.6), (0.52, 0.0, 0.02))
    with pytest.raises(InputError, match="differs from its Camera"):
        Renderer(model, [moved])
    big = Camera.look_at("front", (1.4, 0.0, 0.6), (0.52, 0.0, 0.02), width=800, height=600)
    model = mujoco.MjModel.from_xml_string(f"<mujoco><worldbody>{camera_mjcf(big)}</worldbody></mujoco>")
    with pytest.raises(InputError, match="offscreen buffer is 640x480"):
        Renderer(model, [big])


@pytest.mark.parametrize("index", [0, 1])
def test_render_matches_analytic_geometry(rendered, index: int) -> None:
    cameras, views, geom = rendered
    camera = cameras[index]
    view = views[camera.name]
    assert view.rgb.shape == (480, 640, 3) and view.rgb.dtype == np.uint8
    assert view.depth_m.shape == (480, 640) and view.depth_m.dtype == np.float32
    assert view.geom_id.dtype == np.int32
    label, z = analytic_render(camera)
    ids = np.array([-1, geom["table"], geom["box"], geom["ball"]])[label + 1]
    # Segmentation: only the geoms (the site is hidden); disagreement only on outlines.
    assert set(np.unique(view.geom_id)) == {-1, geom["table"], geom["box"], geom["ball"]}
    assert np.mean(view.geom_id != ids) < 0.002
    for name in ("box", "ball"):
        agree = np.sum((view.geom_id == geom[name]) & (ids == geom[name]))
        union = np.sum((view.geom_id == geom[name]) | (ids == geom[name]))
        assert agree / union > 0.97, name
    # Depth along the optical axis: exact on the table and box faces, 0 where nothing is hit.
    for name in ("table", "box"):
        both = (view.geom_id == geom[name]) & (ids == geom[name])
        err = np.abs(view.depth_m[both] - z[both])
        assert np.median(err) < 1e-4 and np.percentile(err, 95) < 5e-4, name
    assert np.all(view.depth_m[view.geom_id == -1] == 0.0)
    assert np.all(view.rgb[view.geom_id == geom["ball"]][:, 2] > view.rgb[view.geom_id == geom["ball"]][:, 0])


@pytest.mark.parametrize("index", [0, 1])
@pytest.mark.parametrize("millimetres", [False, True])
def test_lifted_points_lie_on_the_objects(rendered, index: int, millimetres: bool) -> None:
    cameras, views, geom = rendered
    camera = cameras[index]
    view = views[camera.name]
    depth = add_depth_noise(view.depth_m, np.random.default_rng(0), enabled=False) if millimetres else view.depth_m
    cloud = lift(view.rgb, depth, camera)
    ids = view.geom_id[cloud.pixels[:, 1], cloud.pixels[:, 0]]
    for name, distance in (("box", box_distance), ("ball", ball_distance), ("table", lambda p: np.abs(p[:, 2]))):
        err = distance(cloud.points[ids == geom[name]].astype(np.float64))
        assert err.size > 1500, name
        # Measured ≤ 0.26 mm median, ≤ 0.63 mm p95 (sphere tessellation, mm rounding); a
        # half-pixel principal-point error would give medians ≥ 0.6 mm on the box and table.
        assert np.median(err) < 0.5e-3 and np.percentile(err, 95) < 1.5e-3, (name, np.median(err), np.percentile(err, 95))


def test_noise_std_and_mean_on_a_flat_wall() -> None:
    rng = np.random.default_rng(7)
    for z, std_mm in ((1.0, 3.5), (2.0, 11.0)):
        assert noise_std(z) * 1000 == pytest.approx(std_mm, rel=1e-6)
        depth = add_depth_noise(np.full((200, 200), z, np.float32), rng)
        assert depth.dtype == np.uint16 and np.all(depth > 0)  # no edges, nothing dropped
        mm = depth.astype(np.float64)
        assert mm.mean() == pytest.approx(1000 * z, abs=0.15)
        # + 1/12 mm² from rounding to whole millimetres
        assert mm.std() == pytest.approx(np.sqrt(std_mm**2 + 1 / 12), rel=0.02)


def test_noise_drops_only_edge_pixels() -> None:
    depth = np.full((200, 200), 0.8, np.float32)
    depth[:, 100:] = 1.2
    noisy = add_depth_noise(depth, np.random.default_rng(3))
    dropped = noisy == 0
    assert not dropped[:, :99].any() and not dropped[:, 101:].any()
    assert dropped[:, 99:101].mean() == pytest.approx(EDGE_DROPOUT, abs=0.07)
    smooth = np.linspace(0.5, 1.5, 200 * 200, dtype=np.float32).reshape(200, 200)  # slope 5 mm/px < 2 cm
    assert np.all(add_depth_noise(smooth, np.random.default_rng(3)) > 0)


def test_invalid_depth_reads_zero_and_exact_mode_rounds() -> None:
    depth = np.full((4, 6), 1.0, np.float32)
    depth[0, :] = [0.0, 0.05, 3.2, np.nan, np.inf, 0.0999]
    for enabled in (True, False):
        out = add_depth_noise(depth, np.random.default_rng(0), enabled=enabled)
        np.testing.assert_array_equal(out[0], 0)
    exact = np.random.default_rng(1).uniform(0.1, 3.0, (50, 60)).astype(np.float32)
    exact[10:20, 10:20] += 0.5  # edges do not drop pixels when noise is off
    np.clip(exact, 0.1, 3.0, out=exact)
    np.testing.assert_array_equal(
        add_depth_noise(exact, np.random.default_rng(0), enabled=False), np.rint(exact.astype(np.float64) * 1000)
    )
    a = add_depth_noise(exact, np.random.default_rng(5))
    np.testing.assert_array_equal(a, add_depth_noise(exact, np.random.default_rng(5)))


def test_segmentation_decodes_more_than_255_geoms() -> None:
    """Id colours past the red channel (scene index ≥ 255) map to the right geoms."""
    camera = Camera.look_at("top", eye=(0.0, 0.0, 2.0), target=(0.0, 0.0, 0.0), up=(0.0, 1.0, 0.0), width=320, height=240, fx=300.0, fy=300.0)
    boxes = "".join(
        f'<geom type="box" size="0.024 0.024 0.01" pos="{0.05 * (i - 9.5):.3f} {0.05 * (j - 7.5):.3f} 0"/>'
        for i in range(20) for j in range(16)
    )
    xml = f"""<mujoco><visual><global offwidth="320" offheight="240"/></visual>
      <worldbody>{boxes}{camera_mjcf(camera)}</worldbody></mujoco>"""
    model = mujoco.MjModel.from_xml_string(xml)
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    try:
        renderer = Renderer(model, [camera])
    except Exception as exc:  # no GL backend
        pytest.skip(f"no OpenGL backend: {exc}")
    with renderer:
        view = renderer.render(data)["top"]
    tops = (model.geom_pos + [0.0, 0.0, 0.01]).astype(np.float32)
    uv, _ = camera.project(tops)
    u, v = np.rint(uv).astype(int).T
    np.testing.assert_array_equal(view.geom_id[v, u], np.arange(model.ngeom))
    assert model.ngeom == 320 and view.depth_m[v, u] == pytest.approx(1.99, abs=1e-4)
