"""The policy's view of a frame: the (K, 3) keypoints of the task's templates matched on it.

Training and execution observe through the same code path, so a policy sees at execution
keypoints made exactly like those it was trained on:

- ``"top1"`` / ``"coarse"`` / ``"fine"``: a :class:`~kdil_studio.matching.dataset.DatasetMatcher`
  (the one scene-cloud builder with the run's cloud config, each role's template matched in
  the object points with that method and seed 0), the roles' positions concatenated in the
  task's roles order (mug task: coaster then mug). A recorded episode's first frame goes
  through the session's matches cache (:meth:`Observer.episode`), a live frame does not
  (:meth:`Observer.__call__`).
- ``"oracle"``: the simulator's ground-truth keypoints (``keypoints_gt``); an upper bound.

Closed loop re-observes a later frame with :meth:`Observer.observe`: the same matcher with
the previous keypoints as a tracking prior (:mod:`kdil_studio.matching.track`).
"""

from __future__ import annotations

import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from kdil_studio.errors import BackendMismatchError, InputError
from kdil_studio.fanout import RaySpec, Retry, ordered_map
from kdil_studio.geometry.camera import Camera
from kdil_studio.geometry.scene import CloudConfig
from kdil_studio.matching.dataset import DatasetMatcher, FrameMatch
from kdil_studio.matching.track import TrackMode, TrackParams, track_scene
from kdil_studio.policy.config import OBS_SOURCES
from kdil_studio.session.templates import load_templates, template_hashes

MATCH_METHODS = ("top1", "coarse", "fine")
MATCH_SEED = 0
"""RANSAC seed of every observation's match (training and execution alike)."""


def make_extractor(backend: Mapping[str, Any], device: str = "cpu", folder: str | Path | None = None) -> Any:
    """The feature extractor a session or run names: ``{"name", "weights": None | path}``
    (a relative weights path is under ``folder``), on ``device``."""
    from kdil_studio.features.registry import get_extractor

    weights = backend.get("weights")
    if weights is not None and folder is not None and not Path(weights).is_absolute():
        weights = Path(folder) / weights
    return get_extractor(backend["name"], device=device, weights=None if weights is None else Path(weights))


@dataclass(frozen=True)
class Observation:
    """The keypoints of one live frame, and how they were made."""

    keypoints: np.ndarray
    """(K, 3) float32, roles concatenated in order, base frame, metres."""
    frame: FrameMatch | None
    """Every role's match (None for ``"oracle"``)."""
    modes: tuple[TrackMode, ...]
    """Per role, tracked or full fit, when re-matched with a prior; () otherwise."""
    timings_ms: dict[str, float]
    """Wall milliseconds: ``features``, ``cloud``, ``labels`` (the scene cloud), ``match``, ``total``."""


class Observer:
    """The keypoints of one observation source (module docstring).

    Args:
        roles: the task's roles, in observation order.
        source: one of :data:`kdil_studio.policy.config.OBS_SOURCES`.
        matcher: the matcher of a matching source (None for ``"oracle"``).
    """

    def __init__(self, roles: Sequence[str], source: str, matcher: DatasetMatcher | None = None) -> None:
        if source not in OBS_SOURCES:
            raise InputError(f"obs source must be one of {', '.join(OBS_SOURCES)}, got {source!r}")
        if (source == "oracle") != (matcher is None):
            raise InputError("an oracle observer takes no matcher; a matching source needs one")
        if matcher is not None and (matcher.method != source or list(matcher.roles) != list(roles)):
            raise InputError(f"the matcher ({matcher.method}, roles {list(matcher.roles)}) is not this "
                             f"observer's ({source}, roles {list(roles)})")
        self.roles, self.source, self.matcher = list(roles), source, matcher

    @staticmethod
    def create(roles: Sequence[str], source: str, templates_dir: str | Path | None, cloud: CloudConfig,
               extractor: Any = None, cache_dir: str | Path | None = None) -> Observer:
        """An observer of ``source`` over the roles' templates in ``templates_dir`` (unused for
        ``"oracle"``); ``extractor`` must be the templates' backend.

        Raises:
            NotFoundError: a role has no template (named).
            BackendMismatchError: a template was made with another backend than ``extractor``.
        """
        if source == "oracle":
            return Observer(roles, source)
        templates = load_templates(templates_dir, roles)
        backend = extractor.backend() if callable(extractor.backend) else extractor.backend
        for role, t in zip(roles, templates):
            if t.backend != backend:
                raise BackendMismatchError(
                    f"the {role} template was made with {t.backend.name} weights {t.backend.weights_hash[:19]}…, the "
                    f"feature backend is {backend.name} weights {backend.weights_hash[:19]}…; rebuild the template")
        matcher = DatasetMatcher(dict(zip(roles, templates)), template_hashes(templates_dir, roles), cloud, extractor,
                                 method=source, seed=MATCH_SEED, cache_dir=cache_dir)
        return Observer(roles, source, matcher)

    @property
    def templates(self) -> list:
        """The roles' templates (empty for ``"oracle"``)."""
        return [] if self.matcher is None else [self.matcher.templates[r] for r in self.roles]

    def __call__(self, frame: Mapping[str, np.ndarray], cameras: Sequence[Camera]) -> np.ndarray:
        """(K, 3) float32 keypoints of a live frame (``<cam>/rgb``, ``<cam>/depth`` uint16 mm,
        optional ``<cam>/segmentation`` indexing the roles; ``keypoints_gt`` for ``"oracle"``)."""
        return self.observe(frame, cameras).keypoints

    def observe(self, frame: Mapping[str, np.ndarray], cameras: Sequence[Camera], previous: np.ndarray | None = None,
                params: TrackParams = TrackParams()) -> Observation:
        """The keypoints of a live frame with the time of each stage: matched on the whole scene
        (``previous`` None: the first frame), or re-matched near the (K, 3) ``previous`` keypoints
        (:func:`~kdil_studio.matching.track.track_scene`; closed loop). ``"oracle"`` reads ``keypoints_gt``."""
        start = time.perf_counter()
        if self.matcher is None:
            kp = _oracle(frame.get("keypoints_gt"))
            return Observation(kp, None, (), {"total": 1000 * (time.perf_counter() - start)})
        scene = self.matcher.scene(frame, cameras, self.roles)
        clock = time.perf_counter()
        if previous is None:
            fm, modes = FrameMatch("", -1, -1, self.matcher.roles, tuple(self.matcher.match_scene(scene))), ()
        else:
            n = [len(t.keypoints) for t in self.templates]
            previous = np.asarray(previous, dtype=np.float32)
            if previous.shape != (sum(n), 3):
                raise InputError(f"previous keypoints must be ({sum(n)}, 3), got {previous.shape}")
            result = track_scene(self.matcher, scene, np.split(previous, np.cumsum(n)[:-1]), params)
            fm, modes = result.frame, result.modes
        now = time.perf_counter()
        timings = {**scene.timings_ms, "match": 1000 * (now - clock), "total": 1000 * (now - start)}
        return Observation(_finite(fm.positions, self.source), fm, modes, timings)

    def episode(self, dataset: Any, name: str, episode: int) -> tuple[np.ndarray, FrameMatch | None]:
        """(K, 3) keypoints of a recorded episode's first frame (through the matches cache) and
        its :class:`FrameMatch` (None for ``"oracle"``, which reads ``keypoints_gt[0]``)."""
        if self.matcher is None:
            ep = dataset.episode(episode)
            if "keypoints_gt" not in dataset.keys:
                raise InputError(f"{name} episode {episode} has no keypoints_gt; the oracle source needs "
                                 "simulated demonstrations")
            return _oracle(ep.array("keypoints_gt")[0]), None
        fm = self.matcher.match_episode(dataset, name, episode, 0)
        return _finite(fm.positions, self.source), fm

    def episodes(self, items: Sequence[tuple[Any, str, int]], progress: Callable[[int, int], None] | None = None,
                 ray: RaySpec | None = None, on_retry: Callable[[Retry], None] | None = None,
                 ) -> list[tuple[np.ndarray, FrameMatch | None]]:
        """:meth:`episode` of every ``(dataset, name, episode)``, in order; a matching source
        matches them in one :meth:`~kdil_studio.matching.dataset.DatasetMatcher.match_episodes`
        pass (on Ray with ``ray``); ``progress(done, total)`` after each."""
        if self.matcher is None:
            return list(ordered_map(lambda item: self.episode(*item), items, progress=progress))
        matches = self.matcher.match_episodes(items, 0, progress=progress, ray=ray, on_retry=on_retry)
        return [(_finite(fm.positions, self.source), fm) for fm in matches]


def _oracle(keypoints: Any) -> np.ndarray:
    if keypoints is None:
        raise InputError("oracle observation needs the frame's 'keypoints_gt' (simulated data only)")
    return np.asarray(keypoints, dtype=np.float32).reshape(-1, 3)


def _finite(positions: np.ndarray, source: str) -> np.ndarray:
    if not np.all(np.isfinite(positions)):
        raise InputError(f"{source} matching returned non-finite keypoints")
    return positions
