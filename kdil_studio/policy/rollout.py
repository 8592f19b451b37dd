"""Open-loop execution of a policy in the simulator ([paper] "Execution").

Keypoints are observed once, on the first frame (``obs_fn(env)`` right after reset);
every re-plan uses them with the live robot state and the progress
``step / mean_length`` (the mean training episode length, [paper] "Policy"). Each
predicted chunk's first ``n_action_steps`` actions are executed, then the policy
re-plans. The episode stops on success, on ``env.failure()`` or at the time limit
(1.5 x the mean training length by default).

A recorder follows the episode through :class:`RolloutHooks` (see
:class:`kdil_studio.replay.rollout.RolloutRecorder`); without one the loop does no extra work.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Protocol

import numpy as np

from kdil_studio.policy.config import PolicyConfig


class ChunkPolicy(Protocol):
    """What :func:`rollout` executes: a :class:`~kdil_studio.policy.diffusion.KeypointDiffusionPolicy`
    or an :class:`~kdil_studio.policy.onnx_chunk.OnnxChunkPolicy`."""

    config: PolicyConfig

    def predict_action(self, keypoints: np.ndarray, state: np.ndarray, progress: float, seed: int = 0) -> np.ndarray:
        """One (horizon, 10) action chunk from keypoints (K, 3), state (10,), progress."""


class RolloutHooks(Protocol):
    """What :func:`rollout` tells a recorder; ``step`` counts the control steps executed so far."""

    def on_plan(self, step: int, chunk: np.ndarray, env) -> None:
        """A (horizon, 10) action chunk was predicted at ``step``."""

    def on_step(self, step: int, state: np.ndarray, action: np.ndarray, env) -> None:
        """The (10,) ``action`` is about to be executed from the (10,) ``state``."""

    def on_end(self, result: dict, env) -> None:
        """The episode stopped; ``result`` is what :func:`rollout` returns."""


def oracle_keypoints(env) -> np.ndarray:
    """(K, 3) ground-truth keypoints of a :class:`SimEnv` in its roles order (upper bound only)."""
    return env.keypoints_gt()[0]


def rollout(env, policy: ChunkPolicy, obs_fn: Callable[[object], np.ndarray], mean_length: float,
            seed: int = 0, n_action_steps: int | None = None, time_limit: int | None = None,
            record: bool = False, hooks: RolloutHooks | None = None) -> dict:
    """Run one episode in ``env`` (already reset to the evaluation seed).

    Args:
        env: a :class:`kdil_studio.sim.world.SimEnv`.
        policy: the trained policy (its ``predict_action`` runs in eval mode).
        obs_fn: ``obs_fn(env) -> (K, 3)`` keypoints, called once on the first frame.
        mean_length: "total steps" of the progress feature.
        seed: seeds the denoising noise (re-plan i uses ``seed * 100003 + i``).
        n_action_steps: actions executed per chunk (default: the policy config's).
        time_limit: max control steps (default: ``ceil(1.5 * mean_length)``).
        record: also return ``states`` (N, 10), ``actions`` (N, 10) and ``keypoints``.
        hooks: told of every plan, step and the end (a recorder), or None.

    Returns:
        ``{"success": bool, "steps": int, "reason": "success" | "time_limit" | <failure>,
        "replans": int}`` (+ recorded arrays).
    """
    n_exec = policy.config.n_action_steps if n_action_steps is None else int(n_action_steps)
    limit = int(np.ceil(1.5 * mean_length)) if time_limit is None else int(time_limit)
    keypoints = np.asarray(obs_fn(env), dtype=np.float32)
    steps, replans, reason = 0, 0, "time_limit"
    states, actions = [], []
    done = False
    while steps < limit and not done:
        chunk = policy.predict_action(keypoints, env.state(), steps / mean_length, seed=seed * 100003 + replans)
        replans += 1
        if hooks is not None:
            hooks.on_plan(steps, chunk, env)
        for a in chunk[:n_exec]:
            if record or hooks is not None:
                state = env.state()
                if record:
                    states.append(state)
                    actions.append(a)
                if hooks is not None:
                    hooks.on_step(steps, state, a, env)
            env.step(a)
            steps += 1
            failure = env.failure()
            if env.success():
                reason, done = "success", True
            elif failure is not None:
                reason, done = str(failure), True
            if done or steps >= limit:
                break
    out = {"success": reason == "success", "steps": steps, "reason": reason, "replans": replans}
    if record:
        out.update(states=np.asarray(states, np.float32).reshape(-1, 10),
                   actions=np.asarray(actions, np.float32).reshape(-1, 10), keypoints=keypoints)
    if hooks is not None:
        hooks.on_end(out, env)
    return out
