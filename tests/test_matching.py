"""Template matching (top-1, coarse, fine) on synthetic mug scenes with known answers.

Each scene: a 12-keypoint template from the canonical mug, a stretched instance under a
random Sim3 (scale 0.8-1.25, tilt, any yaw), 1 mm noise, 30 % occluded, two clutter
copies and a stain carrying the mug's features. Errors are in millimetres.
"""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from kdil_studio.data.synthetic import SyntheticScene, keypoint_indices, make_object, make_scene, make_template
from kdil_studio.errors import BackendMismatchError, InputError
from kdil_studio.matching.params import MatchParams
from kdil_studio.matching.pipeline import KeypointStatus, MatchResult, match
from kdil_studio.template.model import FeatureBackend, KnowledgeTemplate

SEEDS = (100, 101, 102)


@dataclasses.dataclass(frozen=True)
class Case:
    template: KnowledgeTemplate
    scene: SyntheticScene
    truth: np.ndarray
    """(K, 3) true keypoint positions in the scene, metres."""
    visible: np.ndarray
    """(K,) bool: the keypoint's mug point survived the occlusion."""


def _case(seed: int, n_points: int = 30_000) -> Case:
    rng = np.random.default_rng(seed)
    obj = make_object(rng, 20_000, 384)
    idx = keypoint_indices(obj, 12, rng)
    template = make_template(obj, idx)
    scene = make_scene(rng, obj, n_points)
    return Case(template, scene, scene.true_positions(template.positions), scene.visible[idx])


@pytest.fixture(scope="module")
def cases() -> list[Case]:
    return [_case(seed) for seed in SEEDS]


@pytest.fixture(scope="module")
def results(cases: list[Case]) -> dict[str, list[MatchResult]]:
    return {m: [match(c.template, c.scene.cloud, m) for c in cases] for m in ("top1", "coarse", "fine")}


def _errors_mm(results: list[MatchResult], cases: list[Case], mask: str | None = None) -> np.ndarray:
    errors = []
    for r, c in zip(results, cases):
        e = 1000.0 * np.linalg.norm(r.positions - c.truth, axis=1)
        if mask == "visible":
            e = e[c.visible]
        elif mask == "occluded":
            e = e[~c.visible]
        errors.append(e)
    return np.concatenate(errors)


def test_fine_recovers_visible_keypoints_where_top1_fails(cases, results):
    fine = _errors_mm(results["fine"], cases, "visible")
    top1 = _errors_mm(results["top1"], cases, "visible")
    assert all(r.ok for r in results["fine"])
    assert np.median(fine) < 2.5 and fine.max() < 6.0
    # repeated features (symmetric rim/handle, clutter copies) send top-1 far away
    assert (top1 > 20.0).sum() >= 2 and top1.max() > 100.0
    assert _errors_mm(results["top1"], cases).mean() > 10 * fine.mean()


def test_coarse_infers_occluded_keypoints(cases, results):
    occluded_status = [s for r, c in zip(results["coarse"], cases) for s, v in zip(r.status, c.visible) if not v]
    assert len(occluded_status) >= 6
    assert all(s is KeypointStatus.INFERRED for s in occluded_status)
    occluded = _errors_mm(results["coarse"], cases, "occluded")
    assert occluded.max() < 8.0 and np.median(occluded) < 4.0
    for r in results["coarse"]:
        inferred = np.array([s is KeypointStatus.INFERRED for s in r.status])
        assert np.array_equal(r.point_index < 0, inferred) and np.isnan(r.feature_distance[inferred]).all()
        assert np.array_equal(r.positions, r.coarse_positions)


def test_fine_improves_on_coarse_for_a_stretched_instance(cases, results):
    coarse = _errors_mm(results["coarse"], cases, "visible")
    fine = _errors_mm(results["fine"], cases, "visible")
    assert fine.mean() < coarse.mean()
    for r in results["fine"]:
        moved = 1000.0 * r.displacement()
        assert np.all(moved <= 1000.0 * MatchParams().fine_radius + 1e-3)
        assert all(s in (KeypointStatus.MATCHED, KeypointStatus.INFERRED) for s in r.status)


def test_coarse_transform_recovers_the_similarity(cases, results):
    for r, c in zip(results["coarse"], cases):
        assert abs(r.transform.scale / c.scene.transform.scale - 1.0) < 0.1
        assert r.inliers.sum() >= 6 and (r.candidate_counts > 0).all()


def test_too_few_candidates_falls_back_to_top1(cases):
    c = cases[0]
    for method in ("coarse", "fine"):
        r = match(c.template, c.scene.cloud, method, params=MatchParams(feature_threshold=1e-4))
        assert not r.ok and r.transform is None and r.coarse_positions is None
        assert all(s is KeypointStatus.FALLBACK for s in r.status)
        assert np.array_equal(r.positions, r.top1_positions)
        assert (r.candidate_counts < 3).sum() >= 10
    two_points = c.scene.cloud.select(np.arange(2))
    r = match(c.template, two_points, "fine")
    assert not r.ok and np.array_equal(r.positions, two_points.points[r.point_index])


def test_input_errors(cases):
    c = cases[0]
    other = FeatureBackend("dinov2-vits14", 384, "sha256:abc")
    with pytest.raises(BackendMismatchError, match="synthetic.*dinov2-vits14"):
        match(c.template, c.scene.cloud, backend=other)
    narrow = dataclasses.replace(c.scene.cloud, features=c.scene.cloud.features[:, :100])
    with pytest.raises(BackendMismatchError, match="dimension 100"):
        match(c.template, narrow)
    with pytest.raises(InputError, match="no features"):
        match(c.template, dataclasses.replace(c.scene.cloud, features=None))
    with pytest.raises(InputError, match="unknown matching method"):
        match(c.template, c.scene.cloud, method="icp")
    with pytest.raises(InputError, match="scale_bounds"):
        MatchParams(scale_bounds=(1.2, 1.5))
    assert match(c.template, c.scene.cloud, "top1", backend=c.template.backend).method == "top1"


def test_reproducible_for_a_seed(cases):
    c = cases[1]
    a, b = (match(c.template, c.scene.cloud, "fine", seed=7) for _ in range(2))
    assert np.array_equal(a.positions, b.positions) and a.status == b.status
    assert np.array_equal(a.transform.matrix(), b.transform.matrix())
    other_seed = match(c.template, c.scene.cloud, "fine", seed=8)
    assert 1000.0 * np.abs(other_seed.coarse_positions - a.coarse_positions).max() < 2.0
    again = _case(SEEDS[1])
    assert np.array_equal(again.scene.cloud.features, c.scene.cloud.features)


def test_fine_from_refines_only_a_fit_that_explains_enough_keypoints(cases, results):
    """``fine_from``: below that share of coarse inliers, "fine" stops at the coarse result."""
    c, coarse, fine = cases[0], results["coarse"][0], results["fine"][0]
    share = float(np.mean(coarse.inliers))
    assert 0 < share < 1  # the case has occluded keypoints: a share strictly between
    stopped = match(c.template, c.scene.cloud, "fine", fine_from=share + 1e-6)
    assert stopped.method == "coarse" and np.array_equal(stopped.positions, coarse.positions)
    assert stopped.status == coarse.status and np.array_equal(stopped.inliers, coarse.inliers)
    refined = match(c.template, c.scene.cloud, "fine", fine_from=share)  # exactly the share: refined
    assert refined.method == "fine" and np.array_equal(refined.positions, fine.positions)
    assert not np.array_equal(fine.positions, coarse.positions)  # fine did move keypoints here
    with pytest.raises(InputError, match="fine_from"):
        match(c.template, c.scene.cloud, "fine", fine_from=float("nan"))


def test_result_to_dict_is_strict_json(results):
    for method in ("top1", "coarse", "fine"):
        r = results[method][0]
        d = json.loads(json.dumps(r.to_dict(), allow_nan=False))
        assert d["method"] == method and len(d["status"]) == 12
        assert np.allclose(d["positions"], r.positions)
        assert set(d["timings_ms"]) == {"normalise", "top1", "candidates", "ransac", "fine", "total"}
    coarse = results["coarse"][0].to_dict()
    assert None in coarse["feature_distance"] and coarse["transform"]["scale"] > 0


def test_unit_feature_clouds_skip_the_norms_and_match_the_same(cases):
    """A cloud flagged unit_features matches exactly like the same cloud with rows of other
    lengths (cosine similarity ignores them), unflagged so the norms are computed."""
    c = cases[0]
    cloud = c.scene.cloud
    assert cloud.unit_features and np.allclose(np.linalg.norm(cloud.features, axis=1), 1.0, atol=1e-6)
    lengths = np.random.default_rng(0).uniform(0.2, 3.0, (len(cloud), 1)).astype(np.float32)
    scaled = dataclasses.replace(cloud, features=cloud.features * lengths, unit_features=False)
    for method in ("top1", "fine"):
        a, b = match(c.template, cloud, method), match(c.template, scaled, method)
        np.testing.assert_array_equal(a.point_index, b.point_index)
        np.testing.assert_allclose(a.positions, b.positions, atol=1e-5)
        np.testing.assert_allclose(a.feature_distance, b.feature_distance, atol=1e-5)


def test_synthetic_scene_answer_is_in_the_cloud(cases):
    for c in cases:
        cloud = c.scene.cloud
        assert cloud.points.dtype == np.float32 and cloud.features.dtype == np.float32
        assert len(cloud) == 30_000 and abs(1.0 - c.scene.visible.mean() - 0.3) < 0.01
        gaps = [1000.0 * np.linalg.norm(cloud.points - p, axis=1).min() for p in c.truth[c.visible]]
        assert max(gaps) < 5.0


def test_refine_box_prefilter_matches_an_exhaustive_search():
    import torch

    from kdil_studio.matching.fine import refine
    from kdil_studio.matching.top1 import cosine_similarity, feature_distance

    rng = np.random.default_rng(7)
    points = rng.uniform(-0.5, 0.5, (5000, 3)).astype(np.float32)
    features = rng.normal(size=(5000, 16)).astype(np.float32)
    keys = rng.normal(size=(4, 16)).astype(np.float32)
    predictions = np.concatenate([points[:3] + 0.01, [[5.0, 5.0, 5.0]]]).astype(np.float32)  # the last is off the cloud
    params = MatchParams(feature_threshold=2.0)
    sim = cosine_similarity(torch.from_numpy(keys), torch.from_numpy(features))
    fit = refine(torch.from_numpy(predictions), torch.from_numpy(points), sim, params)

    distance = feature_distance(sim).numpy()
    gap = np.linalg.norm(predictions[:, None] - points[None], axis=2)
    cost = np.where(gap <= params.fine_radius, distance + params.beta * gap, np.inf)
    expected = cost[:3].argmin(axis=1)
    assert fit.index[:3].tolist() == expected.tolist()
    np.testing.assert_allclose(fit.positions[:3], points[expected])
    np.testing.assert_allclose(fit.feature_distance[:3], distance[np.arange(3), expected], rtol=1e-6)
    assert fit.index[3] == -1 and np.isnan(fit.feature_distance[3])
    np.testing.assert_array_equal(fit.positions[3], predictions[3])

    nothing = refine(torch.from_numpy(predictions[3:]), torch.from_numpy(points), sim[3:], params)
    assert nothing.index.tolist() == [-1] and np.isnan(nothing.feature_distance).all()


def test_coarse_score_weighs_inliers_by_feature_similarity():
    import torch

    from kdil_studio.matching.coarse import Candidates, ransac

    template = torch.tensor([[0.0, 0.0, 0.0], [0.10, 0.0, 0.0], [0.0, 0.07, 0.0], [0.0, 0.0, 0.05],
                             [0.08, 0.06, 0.02], [0.03, 0.09, 0.06]])
    decoy = template + torch.tensor([0.3, 0.0, 0.0])
    # keypoints 0-3: the true place (feature distance 0.2, similarity 0.9) and a decoy copy of the
    # template 30 cm away (distance 1.1, similarity 0.45); keypoints 4-5: only the decoy
    positions = torch.zeros(6, 2, 3)
    distance = torch.full((6, 2), torch.inf)
    positions[:4, 0], distance[:4, 0] = template[:4], 0.2
    positions[:4, 1], distance[:4, 1] = decoy[:4], 1.1
    positions[4:, 0], distance[4:, 0] = decoy[4:], 1.1
    counts = torch.tensor([2, 2, 2, 2, 1, 1])
    index = torch.where(torch.isfinite(distance), torch.arange(12).view(6, 2), -1)
    candidates = Candidates(index=index, distance=distance, positions=positions, counts=counts)

    def fit(power: float):
        return ransac(template, candidates, MatchParams(similarity_power=power), torch.Generator().manual_seed(0))

    geometry_only, weighted = fit(0.0), fit(4.0)
    # counting inliers alone, the decoy's six beat the true four; weighing them by similarity, the true pose wins
    np.testing.assert_allclose(geometry_only.transform.translation, [0.3, 0.0, 0.0], atol=1e-5)
    assert geometry_only.inliers.all()
    np.testing.assert_allclose(weighted.transform.translation, [0.0, 0.0, 0.0], atol=1e-5)
    assert weighted.inliers.tolist() == [True] * 4 + [False] * 2
    np.testing.assert_allclose(weighted.feature_distance[:4], 0.2)
