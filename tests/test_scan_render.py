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
