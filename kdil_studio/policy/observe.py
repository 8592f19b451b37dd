"""First-frame keypoints of a task for one observation source: the policy's only view of the scene.

:func:`observe` turns one frame — ``<cam>/rgb`` (H, W, 3) uint8 and ``<cam>/depth``
(H, W) uint16 mm per camera, optionally ``<cam>/segmentation`` — into the (K, 3) task
keypoints in the base frame. The *same* function serves a recorded dataset's first frame
(training, via :func:`observe_dataset_frame`) and a live simulator's first frame
(execution, via :func:`observe_env`), so training and execution see keypoints made by
the same code path (same cloud build, same matching, same seeds).

- ``"oracle"``: the simulator's ground-truth keypoints (``keypoints_gt``); an upper bound.
- ``"top1"`` / ``"coarse"`` / ``"fine"``: the frame is lifted, fused and voxel-downsampled
  with the studio's :func:`kdil_studio.studio.scene.build_scene` (features of the
  templates' backend, kdil-dense for the shipped templates), the table is removed by the
  frame's segmentation when it has one (the paper's "manually removed the point cloud
  corresponding to the desktop"; the bench does the same), then each task role's
  template ``templates/<role>.json`` is matched with
  :func:`kdil_studio.matching.pipeline.match` and the positions are concatenated in the
  task's roles order (mug task: coaster then mug).

The crop box and voxel edge are the evaluation scenes' (:data:`kdil_studio.bench.scenes.WORKSPACE`,
:data:`~kdil_studio.bench.scenes.VOXEL_M`).
"""

from __future__ import annotations

import hashlib
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from kdil_studio.bench.scenes import VOXEL_M, WORKSPACE
from kdil_studio.errors import InputError, NotFoundError
from kdil_studio.geometry.camera import Camera
from kdil_studio.geometry.cloud import Box, SemanticCloud
from kdil_studio.policy.config import OBS_SOURCES
from kdil_studio.template.model import KnowledgeTemplate

if TYPE_CHECKING:
    from kdil_studio.matching.pipeline import MatchResult

TEMPLATES_DIR = Path(__file__).resolve().parents[2] / "templates"
"""The shipped templates (``templates/<role>.json``)."""
MATCH_METHODS = ("top1", "coarse", "fine")


def load_task_templates(roles: Sequence[str], templates_dir: str | Path = TEMPLATES_DIR) -> list[KnowledgeTemplate]:
    """One template per task role, ``<templates_dir>/<role>.json``, in roles order."""
    out = []
    for role in roles:
        path = Path(templates_dir) / f"{role}.json"
        if not path.exists():
            raise NotFoundError(f"no template for role {role!r}: {path} does not exist")
        out.append(KnowledgeTemplate.load(path))
    return out


def templates_hash(roles: Sequence[str], templates_dir: str | Path = TEMPLATES_DIR) -> str:
    """sha256 over the roles' template files (bytes, in roles order): the cache key of matches."""
    h = hashlib.sha256()
    for role in roles:
        h.update(role.encode() + b"\0")
        h.update((Path(templates_dir) / f"{role}.json").read_bytes())
    return "sha256:" + h.hexdigest()


class _OneFrame:
    """A one-episode, one-frame stand-in for an EpisodeDataset, so build_scene can read a frame dict."""

    class _Episode:
        def __init__(self, frame: dict, roles: list[str]) -> None:
            self._frame, self.length = frame, 1
            self.meta = {"objects": list(roles)}

        def frame(self, t: int) -> dict:
            return self._frame

    def __init__(self, frame: dict, cameras: Sequence[Camera], roles: Sequence[str]) -> None:
        self.cameras = list(cameras)
        self._ep = self._Episode(frame, list(roles))

    def __len__(self) -> int:
        return 1

    def episode(self, i: int):
        return self._ep


class Observer:
    """Holds the feature extractor and templates so repeated :func:`observe` calls reuse them.

    Args:
        roles: the task's object roles (the order of the concatenated keypoints).
        source: one of :data:`kdil_studio.policy.config.OBS_SOURCES`.
        templates_dir: where ``<role>.json`` live.
        device: feature extractor device.
        seed: seed of the RANSAC sampling of every match.
    """

    def __init__(self, roles: Sequence[str], source: str, templates_dir: str | Path = TEMPLATES_DIR,
                 device: str = "cpu", seed: int = 0, workspace: Box = WORKSPACE, voxel: float = VOXEL_M) -> None:
        if source not in OBS_SOURCES:
            raise InputError(f"obs source must be one of {OBS_SOURCES}, got {source!r}")
        self.roles, self.source, self.seed = list(roles), source, int(seed)
        self.workspace, self.voxel = workspace, float(voxel)
        self.templates: list[KnowledgeTemplate] = []
        self._features = None
        if source in MATCH_METHODS:
            from kdil_studio.features.registry import get_extractor
            from kdil_studio.studio.scene import FeatureCache

            self.templates = load_task_templates(self.roles, templates_dir)
            names = {t.backend.name for t in self.templates}
            if len(names) != 1:
                raise InputError(f"the task templates use different feature backends: {sorted(names)}")
            extractor = get_extractor(names.pop(), device=device)
            self._features = FeatureCache(extractor, capacity=4)
            self._calls = 0

    def __call__(self, frame: dict[str, np.ndarray], cameras: Sequence[Camera]) -> np.ndarray:
        """(K, 3) float32 keypoints of ``frame`` (see module docstring)."""
        if self.source == "oracle":
            if "keypoints_gt" not in frame:
                raise InputError("oracle observation needs the frame's 'keypoints_gt'")
            return np.asarray(frame["keypoints_gt"], dtype=np.float32).reshape(-1, 3)
        parts = [r.positions for r in self.match(self.cloud(frame, cameras))]
        out = np.concatenate(parts, axis=0).astype(np.float32)
        if not np.all(np.isfinite(out)):
            raise InputError(f"{self.source} matching returned non-finite keypoints")
        return out

    def cloud(self, frame: dict[str, np.ndarray], cameras: Sequence[Camera]) -> SemanticCloud:
        """The object cloud of ``frame`` that the templates are matched in: the studio's
        scene build, table points dropped when the frame has a segmentation."""
        if self._features is None:
            raise InputError("an 'oracle' observer builds no cloud; use a top1, coarse or fine observer")
        self._calls += 1  # a fresh feature-cache key per frame: never reuse another frame's maps
        scene = _build(frame, cameras, self.roles, (f"<observe:{id(self)}>", self._calls), self.workspace,
                       self.voxel, self._features)
        cloud = scene.cloud
        if scene.from_segmentation:
            cloud = cloud.select(np.flatnonzero(scene.labels >= 0))
        if len(cloud) == 0:
            raise InputError("the observed cloud is empty (no object points inside the workspace)")
        return cloud

    def match(self, cloud: SemanticCloud, method: str | None = None) -> list[MatchResult]:
        """Every task template matched in ``cloud`` (from :meth:`cloud`) with ``method``
        (default the observer's source), in roles order, with the observer's seed."""
        from kdil_studio.matching.pipeline import match

        backend = self._features.extractor.backend
        backend = backend() if callable(backend) else backend
        return [match(t, cloud, method=method or self.source, seed=self.seed, backend=backend)
                for t in self.templates]


def _build(frame, cameras, roles, key, workspace, voxel, features):
    """The studio's build_scene on a frame dict, through a one-frame dataset adapter."""
    from kdil_studio.studio.scene import FrameKey, build_scene

    data = _OneFrame(frame, cameras, roles)
    scene = build_scene(data, FrameKey(str(key[0]), 0, 0), [], workspace, voxel, _KeyedCache(features, key))
    return scene


class _KeyedCache:
    """Forwards to a FeatureCache with the caller's unique key (build_scene keys by episode 0)."""

    def __init__(self, cache, key) -> None:
        self._cache, self._key = cache, key

    def get(self, key: tuple, rgb: np.ndarray) -> np.ndarray:
        return self._cache.get((*self._key, *key[2:]), rgb)


def observe(frame: dict[str, np.ndarray], cameras: Sequence[Camera], roles: Sequence[str], source: str,
            templates_dir: str | Path = TEMPLATES_DIR, seed: int = 0, observer: Observer | None = None) -> np.ndarray:
    """(K, 3) float32 task keypoints of one frame for ``source`` (module docstring).

    Args:
        frame: ``<cam>/rgb``, ``<cam>/depth`` (uint16 mm) per camera, optional
            ``<cam>/segmentation``; ``keypoints_gt`` (K, 3) for ``"oracle"``.
        cameras: the cameras of the frame (dataset's or env's).
        roles: the task's object roles (templates ``<role>.json``, keypoints in this order).
        source: "oracle", "top1", "coarse" or "fine".
        seed: RANSAC seed of the matches.
        observer: a prepared :class:`Observer` (reuses its extractor and templates).
    """
    if observer is None:
        observer = Observer(roles, source, templates_dir=templates_dir, seed=seed)
    return observer(frame, cameras)


def dataset_frame(episode, t: int = 0) -> dict[str, np.ndarray]:
    """Frame ``t`` of a dataset ``EpisodeView`` as a frame dict."""
    return episode.frame(t)


def env_frame(env, rng: np.random.Generator | None = None, render: bool = True) -> dict[str, np.ndarray]:
    """The live frame of a :class:`kdil_studio.sim.world.SimEnv`, as the recorder stores one.

    Depth is made like :func:`kdil_studio.sim.experts.run_expert_episode` does
    (``add_depth_noise`` when ``env.depth_noise``), segmentation from the geom ids.
    ``render=False`` gives only ``keypoints_gt`` and ``state``.
    """
    frame: dict[str, np.ndarray] = {"keypoints_gt": env.keypoints_gt()[0], "state": env.state()}
    if render:
        from kdil_studio.sim.cameras import add_depth_noise

        rng = np.random.default_rng(env.seed + 7919) if rng is None else rng
        for name, view in env.render_views().items():
            frame[f"{name}/rgb"] = view.rgb
            frame[f"{name}/depth"] = add_depth_noise(view.depth_m, rng, enabled=env.depth_noise)
            frame[f"{name}/segmentation"] = env.segmentation(view.geom_id)
    return frame


def observe_env(env, observer: Observer) -> np.ndarray:
    """(K, 3) keypoints of a live env's current frame (the rollout's ``obs_fn``)."""
    return observer(env_frame(env, render=observer.source != "oracle"), env.cameras)
