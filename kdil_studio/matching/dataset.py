"""Matching a task's templates on the frames of recorded episodes, with one cache: what "Match all",
training and the Inspect tab share.

:class:`DatasetMatcher` builds each frame's scene cloud with the one builder
(:func:`kdil_studio.geometry.scene.frame_cloud`), matches every role's template in its
object points (:meth:`~kdil_studio.geometry.scene.SceneCloud.match_cloud`) with one method
and seed, and keeps every result in ``<session>/matches/``::

    matches/<role>/<key>/<dataset>/<episode:06d>_<frame:06d>.json
        {"format": "kdil-match", "version": 1, "key": {...}, "identity": "<sha256 of the episode's metadata>",
         "result": MatchResult.to_dict()}

``<key>`` (:meth:`DatasetMatcher.key`) is a hash of everything a result depends on besides
the frame: the role's template file hash, the matching version
(:data:`kdil_studio.matching.pipeline.VERSION`), the cloud config, the method and the
seed. Editing a keypoint changes the template's hash, so the next match misses the cache;
a regenerated dataset changes the episode's identity, which is checked on every read. One
small file per result, written atomically: an interrupted pass keeps its work and
concurrent writers (the studio and a training job) never clobber each other.
"""

from __future__ import annotations

import hashlib
import json
import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from kdil_studio.errors import InputError, KdilError
from kdil_studio.fanout import RaySpec, Retry, ordered_map
from kdil_studio.geometry.camera import Camera
from kdil_studio.geometry.scene import CloudConfig, FeatureCache, SceneCloud, frame_cloud
from kdil_studio.io import atomic_write_json, read_json
from kdil_studio.matching.pipeline import METHODS, VERSION, KeypointStatus, MatchResult, match
from kdil_studio.template.model import KnowledgeTemplate

CACHE_FORMAT = "kdil-match"
CACHE_VERSION = 2
"""2: plane labels come from :func:`kdil_studio.geometry.scene.table_plane` (deterministic); version 1
entries, whose frames without a segmentation were labelled by open3d's parallel RANSAC, are recomputed."""
MANY_INFERRED = 1.0 / 3.0
"""A match counts as a failure when more than this fraction of its keypoints are inferred."""


def failure(result: MatchResult) -> str | None:
    """Why a match is not to be trusted (no transform; too many keypoints inferred), or None."""
    if result.method != "top1" and not result.ok:
        return "no transform"
    inferred = sum(s is KeypointStatus.INFERRED for s in result.status)
    if inferred > MANY_INFERRED * len(result.status):
        return f"{inferred} of {len(result.status)} keypoints inferred"
    return None


def episode_identity(meta: Mapping[str, Any]) -> str:
    """sha256 of an episode's recorded metadata (JSON, sorted keys): a regenerated episode differs."""
    return hashlib.sha256(json.dumps(meta, sort_keys=True, default=str).encode()).hexdigest()


@dataclass(frozen=True)
class FrameMatch:
    """Every role's template matched on one frame."""

    dataset: str
    episode: int
    frame: int
    roles: tuple[str, ...]
    results: tuple[MatchResult, ...]
    """One per role, in roles order."""

    @property
    def positions(self) -> np.ndarray:
        """(K, 3) float32 matched keypoints, roles concatenated, base frame, metres."""
        return np.concatenate([r.positions for r in self.results]).astype(np.float32)

    def failures(self) -> dict[str, str]:
        """Role -> :func:`failure` for the roles whose match failed."""
        return {role: why for role, r in zip(self.roles, self.results) if (why := failure(r)) is not None}


class DatasetMatcher:
    """Matches templates on episodes' frames with one method and seed, cached (module docstring).

    Args:
        templates: role -> template; matching order is the mapping's.
        template_hashes: role -> ``sha256:<hex>`` of its template file (the cache key).
        cloud: how frames become clouds.
        extractor: the feature backend of the templates.
        method: "top1", "coarse" or "fine".
        seed: RANSAC seed of every match.
        cache_dir: the session's ``matches/`` folder, or None for no cache.
    """

    def __init__(self, templates: Mapping[str, KnowledgeTemplate], template_hashes: Mapping[str, str],
                 cloud: CloudConfig, extractor: Any, method: str = "fine", seed: int = 0,
                 cache_dir: str | Path | None = None) -> None:
        if method not in METHODS:
            raise InputError(f"matching method must be one of {', '.join(METHODS)}, got {method!r}")
        missing = [r for r in templates if r not in template_hashes]
        if missing:
            raise InputError(f"no template hash for roles {missing}")
        self.templates = dict(templates)
        self.hashes = {r: template_hashes[r] for r in templates}
        self.cloud, self.method, self.seed = cloud, method, int(seed)
        self.cache_dir = None if cache_dir is None else Path(cache_dir)
        self.features = FeatureCache(extractor, capacity=8)
        backend = extractor.backend() if callable(extractor.backend) else extractor.backend
        self.backend = backend
        self._calls = 0

    @property
    def roles(self) -> tuple[str, ...]:
        return tuple(self.templates)

    def key(self, role: str) -> str:
        """The cache key of ``role``'s results (module docstring): 16 hex digits."""
        fields = {"template": self.hashes[role], "matching_version": VERSION, "cloud": self.cloud.to_dict(),
                  "method": self.method, "seed": self.seed}
        return hashlib.sha256(json.dumps(fields, sort_keys=True).encode()).hexdigest()[:16]

    def _path(self, role: str, dataset: str, episode: int, frame: int) -> Path:
        return self.cache_dir / role / self.key(role) / dataset.replace("/", "__") / f"{episode:06d}_{frame:06d}.json"

    def cached(self, role: str, dataset: str, episode: int, frame: int, identity: str) -> MatchResult | None:
        """The cached result of ``role`` on that frame, or None (no cache, a miss, or another identity)."""
        if self.cache_dir is None:
            return None
        path = self._path(role, dataset, episode, frame)
        if not path.is_file():
            return None
        try:
            entry = read_json(path, "match cache entry")
            if entry.get("format") != CACHE_FORMAT or entry.get("version") != CACHE_VERSION \
                    or entry.get("identity") != identity:
                return None
            return MatchResult.from_dict(entry["result"])
        except (KdilError, KeyError, TypeError, ValueError):
            return None  # a damaged entry is recomputed

    def scene(self, frame: Mapping[str, np.ndarray], cameras: Sequence[Camera], roles: Sequence[str] = (),
              key: tuple | None = None) -> SceneCloud:
        """The frame's scene cloud with this matcher's features on its object points, all it
        matches in (``key`` names the frame for the feature cache; None: never reuse another
        frame's maps)."""
        if key is None:
            self._calls += 1
            key = ("<frame>", self._calls)
        return frame_cloud(frame, cameras, self.cloud, roles=roles, features=self.features, key=key,
                           object_features=True)

    def match_scene(self, scene: SceneCloud, roles: Sequence[str] | None = None) -> list[MatchResult]:
        """``roles``' templates (default all) matched in the scene's object points."""
        cloud = scene.match_cloud()
        return [match(self.templates[r], cloud, method=self.method, seed=self.seed, backend=self.backend)
                for r in (self.roles if roles is None else roles)]

    def match_frame(self, frame: Mapping[str, np.ndarray], cameras: Sequence[Camera],
                    roles_meta: Sequence[str] = ()) -> FrameMatch:
        """Every role matched on a frame that is not in a dataset (uncached): a live robot's."""
        results = self.match_scene(self.scene(frame, cameras, roles_meta))
        return FrameMatch("", -1, -1, self.roles, tuple(results))

    def match_episode(self, dataset: Any, name: str, episode: int, frame: int = 0) -> FrameMatch:
        """Every role matched on frame ``frame`` of episode ``episode`` of an open dataset named
        ``name`` (its path relative to the session folder), from the cache where it holds them."""
        identity, results = self._lookup(dataset, name, episode, frame)
        missing = tuple(r for r in self.roles if r not in results)
        if missing:
            computed = self._compute(dataset, name, episode, frame, missing)
            self._store(name, episode, frame, identity, dict(zip(missing, computed)), results)
        return FrameMatch(name, episode, frame, self.roles, tuple(results[r] for r in self.roles))

    def _lookup(self, dataset: Any, name: str, episode: int, frame: int) -> tuple[str, dict[str, MatchResult]]:
        """The episode's identity and the roles' cached results on that frame (checks the frame exists)."""
        ep = dataset.episode(episode)
        if not 0 <= frame < ep.length:
            raise InputError(f"frame {frame} does not exist (episode {episode} of {name} has {ep.length} frames)")
        identity = episode_identity(ep.meta)
        hits = {role: self.cached(role, name, episode, frame, identity) for role in self.roles}
        return identity, {role: hit for role, hit in hits.items() if hit is not None}

    def _compute(self, dataset: Any, name: str, episode: int, frame: int, roles: Sequence[str]) -> list[MatchResult]:
        """``roles`` matched on that frame, uncached."""
        ep = dataset.episode(episode)
        scene = self.scene(ep.frame(frame), ep.cameras, ep.meta.get("objects", ()), key=(name, episode, frame))
        return self.match_scene(scene, roles)

    def _store(self, name: str, episode: int, frame: int, identity: str, computed: Mapping[str, MatchResult],
               results: dict[str, MatchResult]) -> None:
        """Add ``computed`` to ``results`` and to the cache (one atomic file per role)."""
        for role, result in computed.items():
            results[role] = result
            if self.cache_dir is not None:
                entry = {"format": CACHE_FORMAT, "version": CACHE_VERSION,
                         "key": {"role": role, "template": self.hashes[role], "matching_version": VERSION,
                                 "cloud": self.cloud.to_dict(), "method": self.method, "seed": self.seed},
                         "identity": identity, "result": json_safe(result.to_dict())}
                atomic_write_json(self._path(role, name, episode, frame), entry)

    def match_episodes(self, episodes: Sequence[tuple[Any, str, int]], frame: int = 0,
                       progress: Callable[[int, int], None] | None = None, ray: RaySpec | None = None,
                       on_retry: Callable[[Retry], None] | None = None) -> list[FrameMatch]:
        """:meth:`match_episode` over ``(dataset, name, episode)`` triples, in order; frame
        ``frame`` of each (clamped to its last); ``progress(done, total)`` after each.

        With ``ray``, the episodes the cache lacks are matched one Ray task each
        (:func:`kdil_studio.fanout.ordered_map`; the worker opens the dataset at its path,
        which must be on storage the workers share); this process writes the cache entries as
        the results come back in order, so the results and the cache equal a serial pass's.
        ``on_retry`` hears of an episode retried because its worker died.
        """
        frames = [min(frame, ds.episode(e).length - 1) for ds, _, e in episodes]
        looked = [self._lookup(ds, name, e, f) for (ds, name, e), f in zip(episodes, frames)]
        missing = {n: tuple(r for r in self.roles if r not in hits) for n, (_, hits) in enumerate(looked)
                   if len(hits) < len(self.roles)}
        if ray is None:
            computed = ordered_map(lambda n: self._compute(*episodes[n], frames[n], missing[n]), list(missing))
        else:
            job = _MatchJob(self.templates, self.hashes, self.cloud, self.features.extractor, self.method, self.seed)
            computed = ordered_map(job, [(str(episodes[n][0].path), episodes[n][1], episodes[n][2], frames[n],
                                          missing[n]) for n in missing], ray=ray, on_retry=on_retry)
        out = []
        for n, ((ds, name, e), f, (identity, results)) in enumerate(zip(episodes, frames, looked)):
            if len(results) < len(self.roles):
                self._store(name, e, f, identity, dict(zip(missing[n], next(computed))), results)
            out.append(FrameMatch(name, e, f, self.roles, tuple(results[r] for r in self.roles)))
            if progress is not None:
                progress(n + 1, len(episodes))
        return out


@dataclass(frozen=True)
class _MatchJob:
    """A :class:`DatasetMatcher`'s settings, picklable: called on ``(dataset path, name, episode,
    frame, roles)`` in a Ray worker, it matches those roles there, uncached."""

    templates: Mapping[str, KnowledgeTemplate]
    hashes: Mapping[str, str]
    cloud: CloudConfig
    extractor: Any
    method: str
    seed: int

    def __call__(self, item: tuple[str, str, int, int, tuple[str, ...]]) -> list[MatchResult]:
        from kdil_studio.data.dataset import EpisodeDataset

        path, name, episode, frame, roles = item
        matcher = DatasetMatcher(self.templates, self.hashes, self.cloud, self.extractor, self.method, self.seed)
        return matcher._compute(EpisodeDataset.open(path), name, episode, frame, roles)


def json_safe(obj: Any) -> Any:
    """``obj`` with non-finite floats as None (strict JSON)."""
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    if isinstance(obj, dict):
        return {k: json_safe(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [json_safe(v) for v in obj]
    return obj
