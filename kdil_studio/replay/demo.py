"""Recording a demonstration of an episode dataset to a ``.rrd`` (layout in :mod:`kdil_studio.replay.record`).

A dataset holds images on every step, so every step's images and cloud are logged unless
``image_every`` decimates them; the state and action are logged every step. The first
frame is matched with top-1, coarse and fine (the session's templates, when it has them) and
its ground-truth keypoints are logged beside them. A dataset recorded
without cameras (``<cam>/rgb``, ``<cam>/depth``) gives the robot, the actions and the
ground truth only; one without ``state`` and ``action`` (imported static frames) gives the
images and clouds only. Each episode's own cameras are used.
"""

from __future__ import annotations

from pathlib import Path

from kdil_studio.data.dataset import EpisodeDataset
from kdil_studio.errors import InputError
from kdil_studio.geometry.cloud import Box
from kdil_studio.replay.matches import FrameMatcher
from kdil_studio.replay.record import (Recording, log_action, log_cameras, log_frame, log_info, log_keypoints,
                                       log_matches, log_outcome, log_robot)


def record_demo(dataset: EpisodeDataset, episode: int, path: str | Path, image_every: int = 1,
                matcher: FrameMatcher | None = None, workspace: Box | None = None) -> Path:
    """Record episode ``episode`` of ``dataset`` to ``path`` (atomically); returns ``path``.

    Args:
        dataset: an open episode dataset.
        episode: episode index (negative counts from the end).
        path: the ``.rrd`` to write.
        image_every: log images and the cloud on every this-many-th step (0, k, 2k...).
        matcher: matches the first frame with every method (None: no matches logged).
        workspace: the box the logged cloud is cropped to, or None.

    Raises:
        NotFoundError: no such episode.
        InputError: ``image_every`` < 1.
    """
    if image_every < 1:
        raise InputError(f"image_every must be >= 1, got {image_every}")
    ep = dataset.episode(episode)
    meta = ep.meta
    cameras = ep.cameras
    images = all(f"{c.name}/{k}" in dataset.keys for c in cameras for k in ("rgb", "depth"))
    robot = "state" in dataset.keys and "action" in dataset.keys  # static frames record no robot
    states, actions = (ep.array("state"), ep.array("action")) if robot else (None, None)
    with Recording(path, cameras, workspace) as rec:
        log_info(rec, f"# demonstration {Path(dataset.path).name}, episode {ep.index}\n\n"
                      f"- task {meta.get('task')}, instance {meta.get('instance')}, seed {meta.get('seed')}\n"
                      f"- {ep.length} steps, expert {'succeeded' if meta.get('success', True) else 'failed'}\n"
                      + ("" if images else "- no camera images in this dataset\n"))
        log_cameras(rec, cameras)
        for t in range(ep.length):
            rec.set_step(t)
            if t == 0 and "keypoints_gt" in dataset.keys:
                log_keypoints(rec, "gt", ep.array("keypoints_gt")[0], meta.get("keypoint_names"))
            if images and t % image_every == 0:
                frame = ep.frame(t)
                log_frame(rec, frame, cameras)
                if t == 0 and matcher is not None:
                    log_matches(rec, matcher(frame, cameras))
            if robot:
                log_robot(rec, states[t])
                log_action(rec, actions[t])
        rec.set_step(ep.length)
        success = bool(meta.get("success", True))
        log_outcome(rec, success, "success" if success else "the expert failed")
    return Path(path)
