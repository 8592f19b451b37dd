"""Scan rendering: textures applied as their atlases say, on both renderers."""

from __future__ import annotations

import numpy as np
import pytest
from PIL import Image

from kdil_studio.bench import scans

needs_meshes = pytest.mark.skipif(scans.meshes_root() is None, reason=f"no meshes at {scans.MESHES_DIR}")


def _texture_mean(spec: scans.ScanSpec) -> np.ndarray:
    """(3,) mean colour of the texels inside the mesh's UV islands (the atlas's black gaps left out)."""
    folder = scans.meshes_root() / spec.folder
    obj, png = spec.parts[0]
    image = np.asarray(Image.open(folder / png).convert("RGB"))
    used = scans.used_texels(scans.load_obj(folder / obj), *image.shape[:2])
    return image[used].mean(axis=0)


def test_pad_texture_fills_gaps_with_the_nearest_island_colour():
    image = np.zeros((8, 8, 3), np.uint8)
    image[:, :4] = (200, 10, 10)
    image[:, 6:] = (10, 10, 200)
    used = np.zeros((8, 8), bool)
    used[:, :4] = used[:, 6:] = True
    out = scans.pad_texture(image, used)
    assert np.array_equal(out[used], image[used])
    assert out[:, 4:6].min() > 0 and (out[:, 4:6].max(axis=2) >= 100).all()  # no black left between islands


@needs_meshes
@pytest.mark.parametrize("folder", ["mug_ycb_025", "mug_gso_cole_blue"])
def test_textured_scan_renders_with_its_texture_mean_colour(folder):
    """Unlit (emission 1), the object's pixels average to the texture's mean colour within 25 %.

    The YCB mug's 2048² atlas, mip-mapped with its black gaps, rendered at 0.30 of it
    before the texture was padded."""
    spec = next(s for s in scans.SCANS if s.folder == folder)
    world = scans.ScanWorld(spec)
    try:
        world.model.mat_emission[:] = 1.0  # unlit: the pixel is the sampled texture
        world.set_pose(np.array([0.52, 0.0, 0.0005]), 0.3)
        view = world.render_views()["front"]
        on = np.isin(view.geom_id, np.flatnonzero(world.geom_object == 0))
    finally:
        world.close()
    rendered = view.rgb[on].astype(np.float64).mean(axis=0)
    expected = _texture_mean(spec)
    assert on.sum() > 1500
    ratio = rendered.sum() / expected.sum()
    assert 0.75 < ratio < 1.33, (rendered, expected)
    assert np.argmax(rendered) == np.argmax(expected)


def _object_mean(world: scans.ScanWorld, view) -> np.ndarray:
    on = np.isin(view.geom_id, np.flatnonzero(world.geom_object == 0))
    return view.rgb[on].astype(np.float64).mean(axis=0)


@needs_meshes
def test_scan_normals_face_the_light():
    """With the texture removed, the YCB mug is lit like the GSO mug (same grey, same pose), within 20 %.

    52 % of the YCB OBJ's normals point inwards; before :func:`scans.orient_normals` it
    got 0.46 of the GSO mug's light (ambient only)."""
    means = {}
    for folder in ("mug_ycb_025", "mug_gso_cole_blue"):
        world = scans.ScanWorld(next(s for s in scans.SCANS if s.folder == folder), rendering="mujoco/untextured")
        try:
            world.set_pose(np.array([0.52, 0.0, 0.0005]), 0.3)
            means[folder] = _object_mean(world, world.render_views()["front"]).mean()
        finally:
            world.close()
    assert 0.8 < means["mug_ycb_025"] / means["mug_gso_cole_blue"] < 1.25, means


@needs_meshes
def test_raycast_flat_matches_mujoco_unlit_and_its_geometry():
    """The ray caster images the same surface as MuJoCo (depth within 0.1 mm, geom ids on ≥ 99.9 %
    of pixels) and, flat, the same texture colours as MuJoCo's unlit render (mean within 10 %)."""
    spec = next(s for s in scans.SCANS if s.folder == "mug_ycb_025")
    views, means = {}, {}
    for rendering in ("mujoco/textured", "raycast/flat"):
        world = scans.ScanWorld(spec, rendering=rendering)
        try:
            world.model.mat_emission[:] = 1.0
            world.set_pose(np.array([0.55, 0.05, 0.0005]), 1.1)
            views[rendering] = world.render_views()["front"]
            means[rendering] = _object_mean(world, views[rendering])
        finally:
            world.close()
    a, b = views["mujoco/textured"], views["raycast/flat"]
    both = (a.depth_m > 0) & (b.depth_m > 0)
    assert both.mean() > 0.5 and np.abs(a.depth_m - b.depth_m)[both].max() < 1e-4
    assert np.mean(a.geom_id == b.geom_id) > 0.999
    ratio = means["raycast/flat"].sum() / means["mujoco/textured"].sum()
    assert 0.9 < ratio < 1.1, means


def test_procedural_albedo_is_seeded_and_patterned():
    from kdil_studio.sim.raycast import PROCEDURAL, procedural_albedo

    p = np.random.default_rng(0).uniform(-0.05, 0.05, (4000, 3))
    for mode in PROCEDURAL:
        a = procedural_albedo(mode, p, seed=3, scale_m=0.02)
        assert a.shape == (4000, 3) and a.min() >= 0 and a.max() <= 1
        assert np.array_equal(a, procedural_albedo(mode, p, seed=3, scale_m=0.02))
        assert not np.array_equal(a, procedural_albedo(mode, p, seed=4, scale_m=0.02))
        assert a.std(axis=0).max() > 0.03, mode  # a pattern, not one flat colour


def test_unknown_renderer_is_refused_before_any_work():
    from kdil_studio.bench.matching_accuracy import run
    from kdil_studio.errors import InputError

    with pytest.raises(InputError, match="unknown renderer 'pov'; use one of mujoco, raycast, all"):
        run(renderer="pov", categories=())
