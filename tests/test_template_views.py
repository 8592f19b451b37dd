"""A keypoint's feature from several views: mean_feature, Keypoint.views in the file format,
KnowledgeTemplate.with_views, and session drafts with views (draft_feature)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from kdil_studio.errors import FormatError, InputError
from kdil_studio.session.templates import draft_feature, draft_from_template, draft_template, same_template
from kdil_studio.template.model import MAX_VIEWS, Keypoint, KnowledgeTemplate, describe, mean_feature
from test_template import D, make_template


def unit(x: np.ndarray) -> np.ndarray:
    return x / np.linalg.norm(x)


def test_mean_feature_is_the_direction_of_the_mean_of_unit_rows() -> None:
    a, b = np.array([3.0, 0.0, 0.0]), np.array([0.0, 0.5, 0.0])  # lengths do not weigh
    assert np.allclose(mean_feature(np.stack([a, b])), unit(np.array([1.0, 1.0, 0.0])))
    # a row that is the mean of 3 observations weighs 3
    assert np.allclose(mean_feature(np.stack([a, b]), [3, 1]), unit(np.array([3.0, 1.0, 0.0])))
    assert mean_feature(np.stack([a, np.zeros(3)])).tolist() == [1.0, 0.0, 0.0]  # a zero row has no direction
    assert mean_feature(a[None]).dtype == np.float32
    with pytest.raises(InputError, match="cancel out"):
        mean_feature(np.stack([a, -a]))
    with pytest.raises(InputError, match="positive weights"):
        mean_feature(np.stack([a, b]), [1, 0])
    with pytest.raises(InputError, match="V >= 1"):
        mean_feature(np.zeros((0, 3)))


def test_views_round_trip_and_a_one_view_file_is_unchanged(tmp_path: Path) -> None:
    template = make_template(k=4)
    one = tmp_path / "one.json"
    template.save(one)
    assert '"views"' not in one.read_text()  # written only above 1: old files stay byte-identical
    rng = np.random.default_rng(3)
    extra = [[rng.standard_normal(D), rng.standard_normal(D)], [], [rng.standard_normal(D)], []]
    viewed = template.with_views(extra)
    assert [kp.views for kp in viewed.keypoints] == [3, 1, 2, 1]
    expected = mean_feature(np.stack([template.keypoints[0].feature, *extra[0]]))
    assert np.allclose(viewed.keypoints[0].feature, expected, atol=1e-6)
    assert viewed.keypoints[1] == template.keypoints[1]
    path = tmp_path / "viewed.json"
    viewed.save(path)
    assert KnowledgeTemplate.load(path) == viewed
    assert json.loads(path.read_text())["keypoints"][0]["views"] == 3
    assert "3 views" in describe(viewed) and "views" not in describe(template)
    # adding to a mean weighs the mean by its views: two steps give the one-step mean's count
    again = viewed.with_views([[extra[0][0]], [], [], []])
    assert again.keypoints[0].views == 4


@pytest.mark.parametrize(("value", "expected"), [
    (0, r"keypoints\[1\]\.views: must be >= 1"),
    (MAX_VIEWS + 1, rf"keypoints\[1\]\.views: must be <= {MAX_VIEWS}"),
    (True, r"keypoints\[1\]\.views: expected an integer"),
    ("2", r"keypoints\[1\]\.views: expected an integer"),
])
def test_a_bad_views_field_is_named(value, expected: str) -> None:
    d = make_template().to_dict()
    d["keypoints"][1]["views"] = value
    with pytest.raises(FormatError, match=expected):
        KnowledgeTemplate.from_dict(d)


def test_with_views_refuses_what_it_cannot_average() -> None:
    template = make_template(k=3)
    with pytest.raises(InputError, match="observations for 2 keypoints"):
        template.with_views([[], []])
    with pytest.raises(InputError, match="not of dimension"):
        template.with_views([[np.ones(D + 1)], [], []])
    with pytest.raises(InputError, match="views must be an integer in"):
        template.with_views([[np.ones(D)] * MAX_VIEWS, [], []])
    with pytest.raises(InputError, match="views must be"):
        Keypoint("a", np.zeros(3), np.ones(D), views=0)


def _draft(template: KnowledgeTemplate) -> dict:
    draft = draft_from_template(template, "test")
    draft["source"] = {"dataset": "a.zarr", "episode": 0, "frame": 0, "created": template.provenance.created}
    return draft


def test_a_draft_with_views_gives_the_mean_feature_and_same_template_follows_it(tmp_path: Path) -> None:
    template = make_template(k=3)
    draft = _draft(template)
    other = np.random.default_rng(1).standard_normal(D).astype(np.float32)
    draft["keypoints"][2]["views"] = [{"dataset": "a.zarr", "episode": 1, "frame": 0, "point": 5,
                                       "position": [0.5, 0.0, 0.1], "feature": other.tolist()}]
    feature, views = draft_feature(draft["keypoints"][2])
    assert views == 2 and np.allclose(feature, mean_feature(np.stack([template.keypoints[2].feature, other])))
    built = draft_template(draft, "mug", "s")
    assert [kp.views for kp in built.keypoints] == [1, 1, 2]
    assert np.array_equal(built.keypoints[0].feature, template.keypoints[0].feature)
    path = tmp_path / "mug.json"
    built.save(path)
    assert same_template(draft, path)
    draft["keypoints"][2]["views"] = []
    assert not same_template(draft, path)  # the file still holds the mean


def test_a_draft_from_a_template_with_views_counts_them_as_prior_views() -> None:
    template = make_template(k=3).with_views([[np.ones(D)], [], []])
    draft = draft_from_template(template, "test")
    assert draft["keypoints"][0]["prior_views"] == 2 and "prior_views" not in draft["keypoints"][1]
    assert draft_template(draft, "mug", None).keypoints == template.keypoints
    draft["keypoints"][0]["views"] = [{"dataset": "a.zarr", "episode": 1, "frame": 0, "point": None,
                                       "position": [0, 0, 0], "feature": (-np.ones(D)).tolist()}]
    feature, views = draft_feature(draft["keypoints"][0])
    assert views == 3
    assert np.allclose(feature, mean_feature(np.stack([template.keypoints[0].feature, -np.ones(D)]), [2, 1]))
