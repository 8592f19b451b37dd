"""Closed-loop re-matching (kdil_studio.matching.track): a pushed object is re-found near where it was."""

from __future__ import annotations

import numpy as np
import pytest

from kdil_studio.errors import InputError
from kdil_studio.matching.track import TrackMode, TrackParams, neighbourhood

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def test_neighbourhood_is_the_box_of_the_keypoints_grown_by_the_radius():
    previous = np.array([[0.0, 0.0, 0.0], [0.1, 0.0, 0.0]], np.float32)
    points = np.array([[0.05, 0.0, 0.0], [0.1 + 0.049, 0.0, 0.0], [0.1 + 0.051, 0.0, 0.0], [0.05, 0.03, 0.04],
                       [0.05, 0.03, 0.041]], np.float32)
    assert neighbourhood(points, previous, 0.05).tolist() == [True, True, False, True, False]
    with pytest.raises(InputError):
        TrackParams(radius=0)


@pytest.fixture(scope="module")
def pushed():
    """A mug scene before and after the mug is moved 8 cm and turned 30 degrees, and the coaster's
    true (x, y), metres, base frame (it does not move)."""
    from kdil_studio.features.registry import get_extractor
    from kdil_studio.policy.observe import Observer
    from kdil_studio.sim.presets import CLOUD
    from kdil_studio.sim.rollouts import env_frame
    from kdil_studio.sim.world import SimEnv
    from kdil_studio.template.packaged import SHIPPED_DIR

    env = SimEnv("mug", seed=4, render=True)
    try:
        observer = Observer.create(env.roles, "fine", SHIPPED_DIR, CLOUD, get_extractor())
        before = env_frame(env)
        mug_xy = env.body_pose("mug")[:2, 3].copy()
        coaster_xy = env.body_pose("coaster")[:2, 3].copy()
        away = (mug_xy - coaster_xy) / np.linalg.norm(mug_xy - coaster_xy)  # away from the coaster
        pose0 = env.body_pose("mug")
        env.move_object("mug", 0.08 * away, np.radians(30))
        motion = env.body_pose("mug") @ np.linalg.inv(pose0)  # (4, 4) the push, base frame
        moved = np.linalg.norm(env.body_pose("mug")[:2, 3] - mug_xy)
        after = env_frame(env)
        cameras = env.cameras
    finally:
        env.close()
    return observer, before, after, cameras, moved, motion, coaster_xy


def test_a_moved_mug_is_re_found_by_tracking(pushed):
    observer, before, after, cameras, moved, motion, coaster_xy = pushed
    assert 0.075 < moved < 0.085  # the push moved the mug's body as asked
    first = observer.observe(before, cameras)
    assert first.modes == () and first.timings_ms["features"] > 0 and first.timings_ms["match"] > 0
    n_coaster = len(observer.templates[0].keypoints)
    mug = slice(n_coaster, None)
    # where the first frame's mug keypoints are after the push (the template's keypoints are not
    # the simulator's, so the push's rigid motion is the reference)
    want = first.keypoints[mug] @ motion[:3, :3].T.astype(np.float32) + motion[:3, 3].astype(np.float32)
    # open loop keeps the first frame's keypoints: they are now far from the mug
    assert np.median(np.linalg.norm(first.keypoints[mug] - want, axis=1)) > 0.06

    tracked = observer.observe(after, cameras, previous=first.keypoints)
    assert tracked.modes == (TrackMode.TRACKED, TrackMode.TRACKED)
    assert np.median(np.linalg.norm(tracked.keypoints[mug] - want, axis=1)) < 0.015
    # the coaster did not move; it is yaw-symmetric (its keypoints may turn about its axis), so the centre of
    # its keypoints is compared with where it stands (the first frame's full fit may be off by a centimetre:
    # tracking starts from it and must not drift away from the coaster)
    assert np.linalg.norm(tracked.keypoints[:n_coaster, :2].mean(0) - coaster_xy) < 0.01


def test_a_lost_prior_falls_back_to_the_full_fit(pushed):
    observer, before, after, cameras, _, _, _ = pushed
    n = len(observer.templates[0].keypoints)
    near = observer.observe(after, cameras, previous=observer.observe(before, cameras).keypoints)
    wrong = near.keypoints + np.array([0.0, 1.0, 0.0], np.float32)  # a prior a metre off: no object point near it
    result = observer.observe(after, cameras, previous=wrong)
    assert result.modes == (TrackMode.FULL, TrackMode.FULL)
    full = observer.observe(after, cameras)  # the first-frame path: the full fit
    assert np.allclose(result.keypoints, full.keypoints)
    assert np.median(np.linalg.norm(result.keypoints[n:] - near.keypoints[n:], axis=1)) < 0.01  # the mug, re-found
    with pytest.raises(InputError, match="previous keypoints"):
        observer.observe(after, cameras, previous=wrong[:3])


def test_a_tracked_fit_that_will_be_discarded_is_not_refined(pushed, monkeypatch):
    """A tracked fit below ``min_score`` is thrown away for the full fit: its fine stage does not run,
    and the keypoints are the full fit's."""
    from kdil_studio.matching import pipeline, track

    observer, before, after, cameras, _, _, _ = pushed
    prior = observer.observe(before, cameras).keypoints
    full = observer.observe(after, cameras)
    refined, crops = [], []
    for name in ("refine", "refine_parts", "refine_surface"):
        monkeypatch.setattr(pipeline, name,
                            lambda *a, _f=getattr(pipeline, name), **k: refined.append(1) or _f(*a, **k))

    def crop_match(*args, **kwargs):
        result = pipeline.match(*args, **kwargs)
        if "fine_from" in kwargs:
            crops.append(result)
        return result
    monkeypatch.setattr(track, "match", crop_match)
    result = observer.observe(after, cameras, previous=prior, params=TrackParams(min_score=1.0))
    lost = [i for i, m in enumerate(result.modes) if m is TrackMode.FULL]
    assert lost and len(crops) == len(result.modes)
    assert all(crops[i].ok and crops[i].method == "coarse" for i in lost)  # fitted, too weakly to keep: not refined
    assert len(refined) == len(result.modes)  # one fine stage per role: the kept crop's or the full fit's
    ends = np.cumsum([0] + [len(t.keypoints) for t in observer.templates])
    for i in lost:
        assert np.allclose(result.keypoints[ends[i]:ends[i + 1]], full.keypoints[ends[i]:ends[i + 1]])
