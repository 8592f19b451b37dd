"""Surface, then fine: the product's fine stage for a template with a surface
(kdil_studio.matching.surface.refine_surface) followed by fine's keypoint-by-keypoint refinement
(kdil_studio.matching.fine.refine) from the surface-aligned keypoints, as fine matching does for a
template without a surface. The surface gives the object's pose; the refinement can then follow
another instance's shape, which a rigid surface cannot.
"""
import contextlib
import dataclasses

import numpy as np
import torch
from scipy.spatial import cKDTree

from kdil_studio.matching import pipeline
from kdil_studio.matching.surface import COVERAGE_SIGMA_M

_refine_surface = pipeline.refine_surface


def surface_then_fine(surface, coarse, template_positions, points, sim, params):
    """pipeline.refine_surface's fit with its keypoints refined by pipeline.refine."""
    fit = _refine_surface(surface, coarse, template_positions, points, sim, params)
    fine = pipeline.refine(torch.from_numpy(fit.positions), points, sim, params)
    return dataclasses.replace(fit, positions=fine.positions, index=fine.index, feature_distance=fine.feature_distance)


@contextlib.contextmanager
def stf(fit_fn=None):
    """Within it, pipeline.match refines a surface's keypoints after aligning it (by ``fit_fn``, a
    refine_surface replacement; default :func:`surface_then_fine`)."""
    pipeline.refine_surface = fit_fn or surface_then_fine
    try:
        yield
    finally:
        pipeline.refine_surface = _refine_surface


def match_stf(template, cloud, seed, fit_fn=None):
    """pipeline.match, method fine, with surface-then-fine (or ``fit_fn``)."""
    with stf(fit_fn):
        return pipeline.match(template, cloud, method="fine", seed=seed)


GATE_RADIUS_M = 0.02
"""Template-frame metres around a keypoint whose surface points decide its gate."""


def local_coverage(surface, fit, template_positions, cloud, radius=GATE_RADIUS_M):
    """(K,) the coverage (refine_surface's score) of each keypoint's own surface points, those
    within ``radius`` of it in the template's frame, by the chosen transform; 0 where it has none."""
    m = fit.transform.matrix().astype(np.float64)
    tree, s = cKDTree(cloud), surface.astype(np.float64)
    out = np.zeros(len(template_positions), dtype=np.float32)
    for k, p in enumerate(template_positions.astype(np.float64)):
        near = s[np.linalg.norm(s - p, axis=1) <= radius]
        if len(near):
            d = tree.query(near @ m[:3, :3].T + m[:3, 3])[0]
            out[k] = np.mean(np.exp(-(d / COVERAGE_SIGMA_M) ** 2))
    return out


def gated(gamma):
    """A refine_surface replacement: each keypoint stays where the surface put it if its own surface
    points cover the cloud by at least ``gamma`` (the shape agrees there), else fine refines it."""
    def fit_fn(surface, coarse, template_positions, points, sim, params):
        fit = _refine_surface(surface, coarse, template_positions, points, sim, params)
        fine = pipeline.refine(torch.from_numpy(fit.positions), points, sim, params)
        keep = local_coverage(surface, fit, template_positions, points.cpu().numpy()) >= gamma
        return dataclasses.replace(fit, positions=np.where(keep[:, None], fit.positions, fine.positions),
                                   index=np.where(keep, fit.index, fine.index),
                                   feature_distance=np.where(keep, fit.feature_distance, fine.feature_distance))
    return fit_fn


def gate_args(args):
    """(the arguments before ``--gate``, the γ values after it as floats; none without it)."""
    if "--gate" not in args:
        return args, []
    i = args.index("--gate")
    return args[:i], [float(g) for g in args[i + 1:]]
