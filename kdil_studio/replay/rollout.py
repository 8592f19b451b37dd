"""Recording a rollout while it runs: the :class:`~kdil_studio.policy.rollout.RolloutHooks` of a ``.rrd``.

The first frame — the one the policy's keypoints come from — is rendered once: the
policy observes it (:meth:`RolloutRecorder.observe` is the rollout's ``obs_fn``), and it
is logged with its cloud, the top-1 / coarse / fine matches and the ground-truth
keypoints. In closed loop every re-match logs the keypoints the policy then uses
(``world/keypoints/tracked``) beside the ground truth at that step. Later images are rendered at every re-plan (every ``n_action_steps``), or
every ``image_every`` steps when given; the end-effector, gripper, state and action are
logged every step, each predicted chunk at the step it was planned, and the outcome at
the stop step (layout in :mod:`kdil_studio.replay.record`).
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import numpy as np

from kdil_studio.errors import InputError
from kdil_studio.policy.observe import Observer
from kdil_studio.replay.matches import FrameMatcher
from kdil_studio.replay.record import (Recording, log_action, log_cameras, log_frame, log_info, log_keypoints,
                                       log_matches, log_outcome, log_plan, log_robot)


class RolloutRecorder:
    """Records one rollout episode of ``env`` to ``path`` (written atomically when the block exits).

    Use as a context manager around :func:`kdil_studio.policy.rollout.rollout`, passing
    :meth:`observe` as its ``obs_fn`` and the recorder as its ``hooks``; an exception
    inside the block leaves no file.

    Args:
        path: the ``.rrd`` to write.
        env: the episode's :class:`kdil_studio.sim.world.SimEnv` (built with ``render=True``).
        observer: the policy's observation source (it makes the keypoints the policy uses).
        matcher: matches the first frame with every method, for the recording (None: no matches logged).
        info: markdown for ``episode/info`` (run, task, instance, seed...).
        frame_fn: ``frame_fn(env)`` -> the env's current frame dict (``<cam>/rgb``, ``<cam>/depth``,
            ``<cam>/segmentation``, ``keypoints_gt``).
        image_every: log images every this many steps; None: at every re-plan.
    """

    def __init__(self, path: str | Path, env, observer: Observer, matcher: FrameMatcher | None, info: str,
                 frame_fn: Callable[[object], dict], image_every: int | None = None) -> None:
        if image_every is not None and image_every < 1:
            raise InputError(f"record_every must be >= 1, got {image_every}")
        self.observer, self.matcher, self.image_every, self.frame_fn = observer, matcher, image_every, frame_fn
        workspace = None if observer.matcher is None else observer.matcher.cloud.workspace
        self.rec = Recording(path, env.cameras, workspace)
        log_info(self.rec, info)
        log_cameras(self.rec, env.cameras)

    def observe(self, env) -> np.ndarray:
        """(K, 3) float32 keypoints of the first frame for the policy; logs that frame at step 0."""
        frame = self.frame_fn(env)
        matches = None if self.matcher is None else self.matcher(frame, env.cameras)
        if matches is not None and self.matcher.matcher is self.observer.matcher:
            keypoints = matches.positions(self.observer.source)  # one cloud build: the policy's source is one of the three
        else:
            keypoints = self.observer(frame, env.cameras)
        self.rec.set_step(0)
        log_frame(self.rec, frame, env.cameras)
        if matches is not None:
            log_matches(self.rec, matches)
        log_keypoints(self.rec, "gt", frame["keypoints_gt"], env.keypoint_names)
        return keypoints

    def on_observe(self, step: int, keypoints: np.ndarray, env) -> None:
        if step > 0:  # the first frame's keypoints were logged by observe
            self.rec.set_step(step)
            log_keypoints(self.rec, "tracked", keypoints, env.keypoint_names)
            log_keypoints(self.rec, "gt", env.keypoints_gt()[0], env.keypoint_names)

    def on_plan(self, step: int, chunk: np.ndarray, env) -> None:
        self.rec.set_step(step)
        log_plan(self.rec, chunk)
        if self.image_every is None and step > 0:
            log_frame(self.rec, self.frame_fn(env), env.cameras)

    def on_step(self, step: int, state: np.ndarray, action: np.ndarray, env) -> None:
        self.rec.set_step(step)
        log_robot(self.rec, state)
        log_action(self.rec, action)
        if self.image_every is not None and step > 0 and step % self.image_every == 0:
            log_frame(self.rec, self.frame_fn(env), env.cameras)

    def on_end(self, result, env) -> None:
        self.rec.set_step(result.steps)
        log_outcome(self.rec, result.success, result.reason)

    def __enter__(self) -> RolloutRecorder:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        self.rec.__exit__(exc_type, exc, tb)
