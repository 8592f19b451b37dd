"""Fine matching by the template's surface (kdil_studio.matching.surface) and the surface it records
(kdil_studio.template.surface)."""

import dataclasses
import json

import numpy as np
import pytest
import torch

from kdil_studio.data.synthetic import make_object, make_scene, make_template
from kdil_studio.errors import FormatError, InputError
from kdil_studio.geometry.transforms import Sim3, rotation_about_z
from kdil_studio.matching.params import MatchParams
from kdil_studio.matching.pipeline import MatchResult, match
from kdil_studio.matching.surface import refine_surface
from kdil_studio.matching.top1 import cosine_similarity
from kdil_studio.template.model import MAX_SURFACE, KnowledgeTemplate
from kdil_studio.template.surface import object_surface


@pytest.fixture(scope="module")
def mug():
    """A same-instance synthetic mug (no stretch), its 12-keypoint template with the surface
    object_surface records from the canonical mug, and a scene with the truth."""
    rng = np.random.default_rng(3)
    obj = make_object(rng, n_points=8000, dim=64)
    template = make_template(obj, rng.choice(len(obj.points), 12, replace=False))
    surface = object_surface(obj.points, np.ones(len(obj.points), bool), template.positions)
    scene = make_scene(rng, obj, n_points=20_000, stretch=0.0, occlusion=0.3)
    return template.with_surface(surface), scene, scene.true_positions(template.positions)


def turned(transform: Sim3, degrees: float, centre: np.ndarray) -> Sim3:
    """``transform`` followed by a turn about the vertical through ``centre``."""
    r = rotation_about_z(np.radians(degrees))
    return Sim3(transform.scale, r @ transform.rotation, (r @ (transform.translation - centre) + centre).astype(np.float32))


def inputs(template, scene):
    points = torch.from_numpy(scene.cloud.points)
    sim = cosine_similarity(torch.from_numpy(template.features), torch.from_numpy(scene.cloud.features))
    return points, sim


def test_a_coarse_fit_turned_about_the_axis_is_brought_back_by_the_surface(mug):
    template, scene, truth = mug
    points, sim = inputs(template, scene)
    coarse = turned(scene.transform, 12.0, truth.mean(axis=0))
    before = np.linalg.norm(coarse.apply(template.positions) - truth, axis=1).mean()
    fit = refine_surface(template.surface, coarse, template.positions, points, sim, MatchParams())
    after = np.linalg.norm(fit.positions - truth, axis=1).mean()
    assert before > 0.006
    assert after < 0.003, (before, after)
    assert fit.chosen != 0 and fit.coverage[fit.chosen] > fit.coverage[0]
    assert fit.coverage.shape == fit.verification.shape == (2 + len(MatchParams().surface_turns),)
    assert np.allclose(fit.transform.apply(template.positions), fit.positions, atol=1e-5)
    assert (fit.index >= 0).all() and np.isfinite(fit.feature_distance).all()


def test_a_fit_that_slides_the_keypoints_off_their_features_is_refused(mug):
    """Features that agree only at the coarse fit's predictions: the geometrically better candidates
    lose more than τ of verification, so the coarse fit stays, whatever the coverage says."""
    template, scene, truth = mug
    points, _ = inputs(template, scene)
    coarse = turned(scene.transform, 30.0, truth.mean(axis=0))
    predicted = coarse.apply(template.positions)
    gap = np.linalg.norm(scene.cloud.points[None] - predicted[:, None], axis=2)  # (K, N)
    sim = torch.from_numpy(np.where(gap < 0.004, 1.0, 0.0).astype(np.float32))
    fit = refine_surface(template.surface, coarse, template.positions, points, sim, MatchParams())
    assert fit.coverage.max() > fit.coverage[0] + 0.1  # the surface would fit better elsewhere
    assert np.linalg.norm(fit.positions - predicted, axis=1).max() < 0.01
    free = refine_surface(template.surface, coarse, template.positions, points, sim,
                          MatchParams(surface_tau=100.0))
    assert np.linalg.norm(free.positions - truth, axis=1).mean() < np.linalg.norm(predicted - truth, axis=1).mean() / 2


def test_match_uses_the_surface_only_for_a_template_with_one_and_no_parts(mug):
    template, scene, truth = mug
    plain = template.with_surface(None)
    with_surface = match(template, scene.cloud, seed=0)
    without = match(plain, scene.cloud, seed=0)
    assert not np.allclose(with_surface.positions, without.positions)
    assert np.allclose(with_surface.coarse_positions, without.coarse_positions)
    off = match(template, scene.cloud, params=MatchParams(surface=False), seed=0)
    assert np.array_equal(off.positions, without.positions)
    parted = template.with_part("body", template.names[:6]).with_part("top", template.names[6:])
    assert np.array_equal(match(parted, scene.cloud, seed=0).positions,
                          match(parted.with_surface(None), scene.cloud, seed=0).positions)
    assert np.linalg.norm(with_surface.positions - truth, axis=1).mean() < 0.004
    assert with_surface.timings_ms["fine"] > 0
    assert without.fine_transform is None and off.fine_transform is None
    assert np.allclose(with_surface.fine_transform.apply(template.positions), with_surface.positions, atol=1e-5)
    back = MatchResult.from_dict(json.loads(json.dumps(with_surface.to_dict())))
    assert np.allclose(back.fine_transform.matrix(), with_surface.fine_transform.matrix(), atol=1e-6)
    assert MatchResult.from_dict(without.to_dict()).fine_transform is None


def test_object_surface_keeps_the_masked_points_near_the_keypoints_and_thins_dense_ones():
    rng = np.random.default_rng(0)
    points = rng.uniform(-0.1, 0.1, size=(5000, 3)).astype(np.float32)
    mask = points[:, 0] > 0
    keypoints = np.array([[0.02, -0.05, -0.05], [0.06, 0.05, 0.0], [0.04, 0.0, 0.05]], np.float32)
    surface = object_surface(points, mask, keypoints, max_points=MAX_SURFACE)
    inside = mask & np.all((points >= keypoints.min(0) - 0.01) & (points <= keypoints.max(0) + 0.01), axis=1)
    assert np.array_equal(surface, points[inside])
    thin = object_surface(points, mask, keypoints, max_points=100)
    assert 3 <= len(thin) <= 100
    assert np.all(thin >= keypoints.min(0) - 0.01) and np.all(thin <= keypoints.max(0) + 0.01)
    assert object_surface(points, np.zeros(len(points), bool), keypoints) is None
    with pytest.raises(InputError):
        object_surface(points, mask[:10], keypoints)
    with pytest.raises(InputError):
        object_surface(points, mask, keypoints, max_points=MAX_SURFACE + 1)


def test_a_surface_round_trips_through_the_template_file(mug, tmp_path):
    template = mug[0]
    path = tmp_path / "t.json"
    template.save(path)
    loaded = KnowledgeTemplate.load(path)
    assert loaded == template and np.array_equal(loaded.surface, template.surface)
    assert loaded != template.with_surface(None)
    assert "surface" not in template.with_surface(None).to_dict()


@pytest.mark.parametrize("surface, message", [
    ([[0, 0, 0], [1, 1, 1]], "surface: expected a list of 3 to"),
    ("points", "surface: expected a list of 3 to"),
    ([[0, 0, 0], [1, 1, 1], [1, 2]], "surface[2]: expected 3 numbers"),
    ([[0, 0, 0], [1, 1, 1], [1, 2, float("nan")]], "surface[2][2]: expected a finite number"),
    ([[0, 0, 0]] * (MAX_SURFACE + 1), "surface: expected a list of 3 to"),
])
def test_a_bad_surface_in_a_template_file_is_named(mug, surface, message):
    d = mug[0].to_dict()
    d["surface"] = surface
    with pytest.raises(FormatError) as e:
        KnowledgeTemplate.from_dict(d)
    assert str(e.value).startswith(message), str(e.value)


def test_a_bad_surface_is_refused_on_construction(mug):
    with pytest.raises(InputError):
        mug[0].with_surface(np.zeros((4, 2)))
    with pytest.raises(InputError):
        dataclasses.replace(mug[0], surface=np.full((4, 3), np.inf))
