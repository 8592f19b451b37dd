"""The dataset matcher's cache: one small file per (role, key, episode, frame); reused while the
template, the matching version, the cloud, the method and the episode stay the same."""

from __future__ import annotations

import numpy as np
import pytest

from kdil_studio.data.dataset import EpisodeDataset
from kdil_studio.geometry.scene import CloudConfig, frame_cloud
from kdil_studio.matching import dataset as mdataset
from kdil_studio.matching.dataset import DatasetMatcher
from kdil_studio.sim.presets import CLOUD
from kdil_studio.template.model import Provenance, template_from_cloud
from kdil_studio.template.sampling import sample_keypoints
from test_studio_state import extractor, studio_data  # noqa: F401  (shared fixtures)


class _Renamed:
    """A dataset whose episode metadata carry another seed (as if the dataset were regenerated)."""

    def __init__(self, ds: EpisodeDataset) -> None:
        self._ds, self.cameras, self.keys = ds, ds.cameras, ds.keys

    def __len__(self) -> int:
        return len(self._ds)

    def episode(self, i: int):
        ep = self._ds.episode(i)

        class View:
            length, frame = ep.length, ep.frame
            meta = {**ep.meta, "seed": 999}
        return View()


@pytest.fixture(scope="module")
def templates(studio_data, extractor):
    ds = EpisodeDataset.open(studio_data["dataset"])
    ep = ds.episode(0)
    scene = frame_cloud(ep.frame(0), ds.cameras, CLOUD, extractor, roles=ep.meta["objects"])
    out = {}
    for role in ("coaster", "mug"):
        idx = sample_keypoints(scene.cloud, 5, mask=scene.object_mask(role), seed=0)
        out[role] = template_from_cloud(scene.cloud, idx, name=role, category=role, backend=extractor.backend(),
                                        provenance=Provenance.now())
    return out


def _matcher(templates, extractor, cache, hashes=None, cloud=CLOUD, method="fine"):
    hashes = hashes or {"coaster": "sha256:a", "mug": "sha256:b"}
    return DatasetMatcher(templates, hashes, cloud, extractor, method=method, cache_dir=cache)


def test_results_are_cached_per_role_and_reused(tmp_path, studio_data, extractor, templates, monkeypatch):
    ds = EpisodeDataset.open(studio_data["dataset"])
    first = _matcher(templates, extractor, tmp_path).match_episode(ds, "mug_seen.zarr", 0)
    assert first.roles == ("coaster", "mug") and first.positions.shape == (10, 3)
    files = sorted(p.relative_to(tmp_path).parts[0] for p in tmp_path.rglob("*.json"))
    assert files == ["coaster", "mug"]  # one entry per role

    fresh = _matcher(templates, extractor, tmp_path)
    monkeypatch.setattr(fresh, "scene", lambda *a, **k: pytest.fail("a cached episode built a cloud"))
    again = fresh.match_episode(ds, "mug_seen.zarr", 0)
    np.testing.assert_array_equal(again.positions, first.positions)
    assert [r.status for r in again.results] == [r.status for r in first.results]


def test_a_changed_template_version_cloud_or_episode_misses_the_cache(tmp_path, studio_data, extractor, templates,
                                                                      monkeypatch):
    ds = EpisodeDataset.open(studio_data["dataset"])
    base = _matcher(templates, extractor, tmp_path)
    base.match_episode(ds, "mug_seen.zarr", 0)

    def misses(m, data=ds) -> list[str]:
        ident = mdataset.episode_identity(data.episode(0).meta)
        return [r for r in m.roles if m.cached(r, "mug_seen.zarr", 0, 0, ident) is None]

    assert misses(base) == []
    assert misses(_matcher(templates, extractor, tmp_path, hashes={"coaster": "sha256:a", "mug": "sha256:c"})) == ["mug"]
    other_cloud = CloudConfig(CLOUD.workspace, voxel=0.005)
    assert misses(_matcher(templates, extractor, tmp_path, cloud=other_cloud)) == ["coaster", "mug"]
    assert misses(_matcher(templates, extractor, tmp_path, method="coarse")) == ["coaster", "mug"]
    assert misses(base, _Renamed(ds)) == ["coaster", "mug"]  # a regenerated episode
    monkeypatch.setattr(mdataset, "VERSION", mdataset.VERSION + 1)  # the matching changed
    assert misses(base) == ["coaster", "mug"]
    monkeypatch.undo()
    # A damaged entry is recomputed, not trusted.
    entry = next((tmp_path / "mug").rglob("*.json"))
    entry.write_text("{ truncated")
    assert misses(base) == ["mug"]
    base.match_episode(ds, "mug_seen.zarr", 0)
    assert misses(base) == []
