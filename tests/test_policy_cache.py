"""The session cache of first-frame matched keypoints: reuse, and recompute when stale."""

from __future__ import annotations

import json

import numpy as np

from kdil_studio.policy import cache


class _Episode:
    def __init__(self, seed: int) -> None:
        self.meta = {"instance": "mug_classic", "seed": seed, "length": 5}

    def frame(self, t: int) -> dict:
        return {"seed": self.meta["seed"]}


class _Dataset:
    cameras = ()

    def __init__(self, seeds: list[int]) -> None:
        self.episodes = [_Episode(s) for s in seeds]

    def __len__(self) -> int:
        return len(self.episodes)

    def episode(self, i: int) -> _Episode:
        return self.episodes[i]


class _Observer:
    """Counts calls; the 'matched' keypoints encode the episode seed and a per-call offset."""

    def __init__(self) -> None:
        self.calls = 0

    def __call__(self, frame: dict, cameras) -> np.ndarray:
        self.calls += 1
        return np.full((2, 3), frame["seed"] + 0.5 * self.calls, dtype=np.float32)


def test_cache_reuses_entries_and_recomputes_stale_ones(tmp_path, monkeypatch):
    templates = tmp_path / "templates"
    templates.mkdir()
    (templates / "mug.json").write_text('{"a": 1}')
    session = tmp_path / "session"
    data = _Dataset([10, 11, 12])

    def run(observer):
        return cache.first_frame_keypoints(session, data, "demos.zarr", ["mug"], "fine",
                                           templates_dir=templates, observer=observer)

    first = _Observer()
    kp = run(first)
    assert first.calls == 3 and sorted(kp) == [0, 1, 2]
    stored = json.loads(cache.cache_path(session, "fine").read_text())
    assert all(e["matching_version"] == cache.MATCHING_VERSION for e in stored["entries"].values())

    again = _Observer()
    reused = run(again)
    assert again.calls == 0
    for i in kp:
        np.testing.assert_array_equal(reused[i], kp[i])

    data.episodes[1] = _Episode(99)  # the dataset was regenerated: only that episode is stale
    regenerated = _Observer()
    out = run(regenerated)
    assert regenerated.calls == 1 and out[1][0, 0] == 99.5
    np.testing.assert_array_equal(out[0], kp[0])

    (templates / "mug.json").write_text('{"a": 2}')  # a template changed: every entry is stale
    changed = _Observer()
    run(changed)
    assert changed.calls == 3

    monkeypatch.setattr(cache, "MATCHING_VERSION", cache.MATCHING_VERSION + 1)  # the matching changed
    rematched = _Observer()
    run(rematched)
    assert rematched.calls == 3
