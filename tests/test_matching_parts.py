"""Fine matching part by part (``Keypoint.part``, ``matching.fine.refine_parts``), on hand-made
clouds where the answer is known: a wide mug whose rim is 1.4x the template's, with an
ordinary handle."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from kdil_studio.errors import FormatError, InputError
from kdil_studio.geometry.cloud import SemanticCloud
from kdil_studio.geometry.transforms import Sim3
from kdil_studio.matching.fine import refine, refine_parts
from kdil_studio.matching.params import MatchParams
from kdil_studio.matching.pipeline import match
from kdil_studio.matching.top1 import cosine_similarity
from kdil_studio.template.model import FeatureBackend, Keypoint, KnowledgeTemplate, Provenance

DIM = 16
RIM = np.array([[0.04, 0.0, 0.09], [0.0, 0.04, 0.09], [-0.04, 0.0, 0.09], [0.0, -0.04, 0.09]], np.float32)
HANDLE = np.array([[0.06, 0.0, 0.08], [0.075, 0.0, 0.055], [0.06, 0.0, 0.03]], np.float32)
BASE = np.array([[0.0, 0.0, 0.0]], np.float32)
NAMES = ["rim_px", "rim_py", "rim_nx", "rim_ny", "handle_top", "handle_outer", "handle_bottom", "base"]
PARTS = ["rim"] * 4 + ["handle"] * 3 + [None]
RIM_SCALE, RIM_SHIFT = 1.4, np.array([-0.02, 0.0, 0.0], np.float32)


def _features(rng: np.random.Generator) -> np.ndarray:
    """(8, DIM) unit keypoint features, one axis each among the first half of the dimensions
    (the background and the look-alikes' admixture use the other half), in a random order."""
    f = np.zeros((len(NAMES), DIM), np.float32)
    f[np.arange(len(NAMES)), rng.permutation(DIM // 2)[: len(NAMES)]] = 1.0
    return f


def _template(features: np.ndarray, parts=PARTS) -> KnowledgeTemplate:
    positions = np.concatenate([RIM, HANDLE, BASE])
    keypoints = [Keypoint(name=n, position=p, feature=f, part=part)
                 for n, p, f, part in zip(NAMES, positions, features, parts)]
    return KnowledgeTemplate(name="wide-mug", category="mug", backend=FeatureBackend("synthetic", DIM, "none"),
                             keypoints=tuple(keypoints), provenance=Provenance.now())


def _truth() -> np.ndarray:
    """(8, 3) the instance's keypoints: the rim scaled 1.4x about the axis and moved 2 cm in -x
    (a wider body), the handle and base where the template has them."""
    rim = RIM.copy()
    rim[:, :2] *= RIM_SCALE
    return np.concatenate([rim + RIM_SHIFT, HANDLE, BASE]).astype(np.float32)


def _cloud(rng: np.random.Generator, blobs: list[tuple[np.ndarray, np.ndarray]]) -> SemanticCloud:
    """Each (position, feature) blob: 40 points within 2 mm carrying the feature (slightly noisy),
    plus 4000 background points in a 30 cm box with features the keypoints do not share."""
    points, features = [], []
    for position, feature in blobs:
        points.append(position + rng.uniform(-0.002, 0.002, (40, 3)))
        noisy = feature + 0.02 * rng.normal(size=(40, DIM)) * (np.arange(DIM) < DIM // 2)
        features.append(noisy)
    points.append(rng.uniform(-0.15, 0.15, (4000, 3)))
    background = np.zeros((4000, DIM))
    background[:, DIM // 2:] = rng.normal(size=(4000, DIM // 2))
    features.append(background)
    points, features = np.concatenate(points).astype(np.float32), np.concatenate(features).astype(np.float32)
    n = len(points)
    return SemanticCloud(points=points, colors=np.zeros((n, 3), np.float32), features=features,
                         pixels=np.full((n, 2), -1, np.int32), camera_index=np.full(n, -1, np.int32))


def _refine_both(cloud: SemanticCloud, template: KnowledgeTemplate, params: MatchParams):
    points = torch.from_numpy(cloud.points)
    sim = cosine_similarity(torch.from_numpy(template.features), torch.from_numpy(cloud.features))
    positions = torch.from_numpy(template.positions)
    plain = refine(positions, points, sim, params)
    parts = [torch.from_numpy(i) for i in template.parts.values()]
    return plain, refine_parts(positions, Sim3.identity(), parts, points, sim, params)


def test_parts_refit_finds_the_far_rim_that_one_similarity_leaves_out_of_reach():
    rng = np.random.default_rng(0)
    features = _features(rng)
    truth = _truth()
    cloud = _cloud(rng, list(zip(truth, features)))
    template = _template(features)
    plain, parted = _refine_both(cloud, template, MatchParams())

    error = np.linalg.norm(plain.positions - truth, axis=1)
    # rim_nx lies 3.6 cm from the template's rim: beyond the 3 cm fine search
    assert plain.index[2] == -1 and error[2] > 0.03
    assert np.all(error[[0, 1, 3, 4, 5, 6, 7]] < 0.004)
    parted_error = np.linalg.norm(parted.positions - truth, axis=1)
    assert np.all(parted.index >= 0) and parted_error.max() < 0.004


def test_a_keypoint_hidden_in_a_part_is_placed_by_the_parts_fit_and_one_in_no_part_keeps_the_coarse():
    rng = np.random.default_rng(1)
    features = _features(rng)
    truth = _truth()
    shown = [i for i in range(len(NAMES)) if i not in (2, 7)]  # rim_nx and the base are hidden
    cloud = _cloud(rng, [(truth[i], features[i]) for i in shown])
    plain, parted = _refine_both(cloud, _template(features), MatchParams())
    assert parted.index[2] == -1 and parted.index[7] == -1
    assert np.linalg.norm(parted.positions[2] - truth[2]) < 0.004  # the rim's fitted scale and shift place it
    np.testing.assert_array_equal(parted.positions[7], BASE[0])  # no part: the coarse prediction
    _, alone = _refine_both(cloud, _template(features, parts=PARTS[:7] + ["lid"]), MatchParams())
    np.testing.assert_array_equal(alone.positions, parted.positions)  # a part of one keypoint acts as none
    assert np.linalg.norm(plain.positions[2] - truth[2]) > 0.03


def test_a_part_moves_at_most_the_fine_radius_from_the_coarse_fit():
    """Better and better look-alikes 2.5, 5 and 7.5 cm along x would walk an unbounded refit to
    the last; the part's centroid stays within δ_p of the coarse one, so the rim ends on the
    5 cm copies (reachable from 3 cm) and never on the 7.5 cm ones."""
    rng = np.random.default_rng(2)
    features = _features(rng)
    blobs = [(p, f) for p, f in zip(np.concatenate([HANDLE, BASE]), features[4:])]
    for step, weight in ((0.025, 0.5), (0.05, 0.8), (0.075, 1.0)):
        for p, f in zip(RIM, features[:4]):
            other = np.zeros(DIM, np.float32)
            other[-1] = 1.0
            blobs.append((p + np.array([step, 0, 0], np.float32), weight * f + np.sqrt(1 - weight**2) * other))
    cloud = _cloud(rng, blobs)
    _, parted = _refine_both(cloud, _template(features), MatchParams())
    shift = parted.positions[:4, 0] - RIM[:, 0]
    np.testing.assert_allclose(shift, 0.05, atol=0.004)


def test_match_refines_part_by_part_unless_part_rounds_is_zero():
    rng = np.random.default_rng(3)
    features = _features(rng)
    cloud = _cloud(rng, list(zip(_truth(), features)))
    template = _template(features)
    without = _template(features, parts=[None] * len(NAMES))
    parted = match(template, cloud, "fine")
    points = torch.from_numpy(cloud.points)
    sim = cosine_similarity(torch.from_numpy(template.features), torch.from_numpy(cloud.features))
    expected = refine_parts(torch.from_numpy(template.positions), parted.transform,
                            [torch.from_numpy(i) for i in template.parts.values()], points, sim, MatchParams())
    np.testing.assert_array_equal(parted.positions, expected.positions)
    np.testing.assert_array_equal(parted.point_index, expected.index)
    rounds_0 = match(template, cloud, "fine", params=MatchParams(part_rounds=0))
    np.testing.assert_array_equal(rounds_0.positions, match(without, cloud, "fine").positions)
    np.testing.assert_array_equal(match(template, cloud, "coarse").positions, match(without, cloud, "coarse").positions)


def test_parts_round_trip_and_files_without_parts_are_unchanged(tmp_path):
    features = _features(np.random.default_rng(4))
    template = _template(features)
    assert {k: v.tolist() for k, v in template.parts.items()} == {"rim": [0, 1, 2, 3], "handle": [4, 5, 6]}
    path = tmp_path / "t.json"
    template.save(path)
    assert KnowledgeTemplate.load(path) == template
    plain = _template(features, parts=[None] * len(NAMES))
    assert all("part" not in kp for kp in plain.to_dict()["keypoints"])
    assert plain.parts == {}
    assert template.with_part(None, ["rim_px", "rim_py", "rim_nx", "rim_ny"]).with_part(None, NAMES[4:7]) == plain


def test_bad_parts_are_refused_with_the_field():
    features = _features(np.random.default_rng(5))
    template = _template(features)
    with pytest.raises(InputError, match="no keypoint spout"):
        template.with_part("rim", ["spout"])
    with pytest.raises(InputError, match="part"):
        template.with_part("../x", ["base", "rim_px"])
    d = template.to_dict()
    d["keypoints"][0]["part"] = "bad name!"
    with pytest.raises(FormatError, match=r"keypoints\[0\]\.part"):
        KnowledgeTemplate.from_dict(d)
    d["keypoints"][0]["part"] = 7
    with pytest.raises(FormatError, match=r"keypoints\[0\]\.part: expected a string"):
        KnowledgeTemplate.from_dict(d)
    d["keypoints"][0]["part"] = None
    assert KnowledgeTemplate.from_dict(d).keypoints[0].part is None
    with pytest.raises(InputError, match="part_rounds"):
        MatchParams(part_rounds=-1)
