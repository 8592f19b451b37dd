"""Execution of a policy in the simulator ([paper] "Execution"), open or closed loop.

Keypoints are observed on the first frame (``obs_fn(env)`` right after reset); every
re-plan uses them with the live robot state and the progress ``step / mean_length``
(the mean training episode length, [paper] "Policy"). Each predicted chunk's first
``n_action_steps`` actions are executed, then the policy re-plans. The episode stops on
success, on ``env.failure()`` or at the time limit (1.5 x the mean training length by
default).

Closed loop (``rematch_every=N``): at the first re-plan at least N control steps after
the last observation, the keypoints are observed again with ``track_fn(env, previous)``
(a tracker that searches near the previous keypoints, :mod:`kdil_studio.matching.track`),
until the grasp: once the gripper has closed (:data:`GRASP_FRACTION`) the keypoints are held
for the rest of the episode. The policy was trained on keypoints of the scene before it was
touched; from the grasp on the object moves with the hand, and re-matched keypoints would
follow it (docs/deploy.md has the measurement).
:class:`EpisodePlanner` holds that schedule, the keypoints and the seed of each chunk; the
policy server (:mod:`kdil_studio.deploy.server`) plans with the same class, so a remote
episode gets the same chunks as an in-process one.

A recorder follows the episode through :class:`RolloutHooks` (see
:class:`kdil_studio.replay.rollout.RolloutRecorder`); without one the loop does no extra work.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from enum import Enum
from typing import Protocol

import numpy as np

from kdil_studio.errors import InputError
from kdil_studio.policy.config import PolicyConfig

GRIPPER = 9
"""Index of the gripper width (metres) in the (10,) robot state (``tcp_pos_rot6d_gripper``)."""
GRASP_FRACTION = 0.9
"""Closed loop holds its keypoints from the first re-plan whose gripper width is below this
fraction of the width at the first plan (the demonstrations start open at 85 mm and close
to 20-42 mm on the grasp)."""
SEED_STRIDE = 100003
"""Re-plan i of an episode seeded ``seed`` draws its noise from ``seed * SEED_STRIDE + i``."""


class ChunkPolicy(Protocol):
    """What :func:`rollout` executes: a :class:`~kdil_studio.policy.diffusion.KeypointDiffusionPolicy`
    or an :class:`~kdil_studio.policy.onnx_chunk.OnnxChunkPolicy`."""

    config: PolicyConfig

    def predict_action(self, keypoints: np.ndarray, state: np.ndarray, progress: float, seed: int = 0) -> np.ndarray:
        """One (horizon, 10) action chunk from keypoints (K, 3), state (10,), progress."""


class Outcome(str, Enum):
    """How an episode stopped."""

    SUCCESS = "success"
    """The task's success test held."""
    TIME_LIMIT = "time_limit"
    """The control-step limit was reached first."""
    FAILURE = "failure"
    """The task's failure test fired (the mug tipped over...); :attr:`RolloutResult.reason` says which."""


@dataclass(frozen=True)
class RolloutResult:
    """One executed episode."""

    outcome: Outcome
    """How it stopped."""
    reason: str
    """``"success"``, ``"time_limit"`` or the failure's text (``"mug tipped over"``)."""
    steps: int
    """Control steps executed."""
    replans: int
    """Action chunks predicted."""
    observations: int
    """Keypoint observations: 1 open loop, 1 + the re-matches closed loop."""
    states: np.ndarray | None = None
    """(steps, 10) float32 state before each action (``record`` only)."""
    actions: np.ndarray | None = None
    """(steps, 10) float32 executed actions (``record`` only)."""
    keypoints: np.ndarray | None = None
    """(K, 3) float32 first-frame keypoints (``record`` only)."""

    @property
    def success(self) -> bool:
        return self.outcome is Outcome.SUCCESS


class RolloutHooks(Protocol):
    """What :func:`rollout` tells a recorder; ``step`` counts the control steps executed so far."""

    def on_observe(self, step: int, keypoints: np.ndarray, env) -> None:
        """The policy's (K, 3) keypoints were observed (again) at ``step``."""

    def on_plan(self, step: int, chunk: np.ndarray, env) -> None:
        """A (horizon, 10) action chunk was predicted at ``step``."""

    def on_step(self, step: int, state: np.ndarray, action: np.ndarray, env) -> None:
        """The (10,) ``action`` is about to be executed from the (10,) ``state``."""

    def on_end(self, result: RolloutResult, env) -> None:
        """The episode stopped."""


def oracle_keypoints(env) -> np.ndarray:
    """(K, 3) ground-truth keypoints of a :class:`SimEnv` in its roles order (upper bound only)."""
    return env.keypoints_gt()[0]


class EpisodePlanner:
    """The chunks of one episode: its keypoints, when they are observed again, and each chunk's seed.

    Args:
        policy: the trained policy.
        mean_length: "total steps" of the progress feature.
        seed: the episode's seed (chunk i: ``seed * SEED_STRIDE + i``).
        rematch_every: re-observe at the first re-plan at least this many control steps after
            the last observation, until the grasp (module docstring); None: open loop (the
            first frame only).
    """

    def __init__(self, policy: ChunkPolicy, mean_length: float, seed: int = 0, rematch_every: int | None = None) -> None:
        if rematch_every is not None and rematch_every < 1:
            raise InputError(f"--rematch-every must be >= 1, got {rematch_every}")
        self.policy, self.mean_length, self.seed, self.rematch_every = policy, float(mean_length), int(seed), rematch_every
        self.keypoints: np.ndarray | None = None
        """(K, 3) float32 keypoints the last chunk used; None before the first plan."""
        self.observed_at = 0
        self.replans = 0
        self.observations = 0
        self.open_width: float | None = None
        """Gripper width (m) at the first plan."""
        self.held = False
        """The gripper has closed: the keypoints are held for the rest of the episode."""

    @property
    def rematch_at(self) -> int | None:
        """The control step from which the next plan observes again (None: open loop, before
        the first plan, or held since the grasp)."""
        if self.rematch_every is None or self.keypoints is None or self.held:
            return None
        return self.observed_at + self.rematch_every

    def due(self, step: int, state: np.ndarray) -> bool:
        """Whether a plan at ``step`` with the (10,) robot ``state`` observes: the first plan,
        or a due re-match before the grasp."""
        width = float(np.asarray(state)[GRIPPER])
        if self.open_width is None:
            self.open_width = width
        elif self.rematch_every is not None and width < GRASP_FRACTION * self.open_width:
            self.held = True
        return self.keypoints is None or (self.rematch_at is not None and step >= self.rematch_at)

    def observe(self, step: int, keypoints: np.ndarray) -> None:
        """Take (K, 3) ``keypoints`` observed at ``step``."""
        self.keypoints = np.asarray(keypoints, dtype=np.float32)
        self.observed_at, self.observations = int(step), self.observations + 1

    def plan(self, step: int, state: np.ndarray) -> np.ndarray:
        """The (horizon, 10) chunk at ``step`` from the (10,) ``state`` and the current keypoints."""
        if self.keypoints is None:
            raise InputError("no keypoints observed yet; the first plan needs the first frame")
        chunk = self.policy.predict_action(self.keypoints, state, step / self.mean_length,
                                           seed=self.seed * SEED_STRIDE + self.replans)
        self.replans += 1
        return chunk


class Agent(Protocol):
    """What :func:`run_episode` asks for chunks: :class:`LocalAgent`, or a policy server's client."""

    replans: int
    """Chunks returned so far."""
    observations: int
    """Keypoint observations so far."""

    def act(self, step: int, env) -> tuple[np.ndarray, np.ndarray | None]:
        """The (horizon, 10) chunk at ``step``, and the (K, 3) keypoints when they were observed for it."""


class LocalAgent:
    """An :class:`EpisodePlanner` in this process, observing ``env`` with ``obs_fn`` (first
    frame) and ``track_fn(env, previous)`` (re-matches; default ``obs_fn``)."""

    def __init__(self, planner: EpisodePlanner, obs_fn: Callable[[object], np.ndarray],
                 track_fn: Callable[[object, np.ndarray], np.ndarray] | None = None) -> None:
        self.planner, self.obs_fn = planner, obs_fn
        self.track_fn = track_fn or (lambda env, previous: obs_fn(env))

    @property
    def replans(self) -> int:
        return self.planner.replans

    @property
    def observations(self) -> int:
        return self.planner.observations

    def act(self, step: int, env) -> tuple[np.ndarray, np.ndarray | None]:
        seen, state = None, env.state()
        if self.planner.due(step, state):
            previous = self.planner.keypoints
            self.planner.observe(step, self.obs_fn(env) if previous is None else self.track_fn(env, previous))
            seen = self.planner.keypoints
        return self.planner.plan(step, state), seen


def rollout(env, policy: ChunkPolicy, obs_fn: Callable[[object], np.ndarray], mean_length: float,
            seed: int = 0, n_action_steps: int | None = None, time_limit: int | None = None,
            record: bool = False, hooks: RolloutHooks | None = None, rematch_every: int | None = None,
            track_fn: Callable[[object, np.ndarray], np.ndarray] | None = None,
            disturb: Callable[[int, object], None] | None = None) -> RolloutResult:
    """Run one episode of ``policy`` in ``env`` (already reset to the evaluation seed).

    Args:
        env: a :class:`kdil_studio.sim.world.SimEnv`.
        policy: the trained policy (its ``predict_action`` runs in eval mode).
        obs_fn: ``obs_fn(env) -> (K, 3)`` keypoints of the first frame.
        mean_length: "total steps" of the progress feature.
        seed: seeds the denoising noise (re-plan i uses ``seed * SEED_STRIDE + i``).
        n_action_steps: actions executed per chunk (default: the policy config's).
        time_limit: max control steps (default: ``ceil(1.5 * mean_length)``).
        record, hooks, disturb: as :func:`run_episode`.
        rematch_every: closed loop: re-observe every this many control steps (module docstring).
        track_fn: ``track_fn(env, previous (K, 3)) -> (K, 3)``, the re-observation (default ``obs_fn``).
    """
    agent = LocalAgent(EpisodePlanner(policy, mean_length, seed, rematch_every), obs_fn, track_fn)
    n_exec = policy.config.n_action_steps if n_action_steps is None else int(n_action_steps)
    limit = int(np.ceil(1.5 * mean_length)) if time_limit is None else int(time_limit)
    return run_episode(env, agent, n_exec, limit, record=record, hooks=hooks, disturb=disturb)


def run_episode(env, agent: Agent, n_action_steps: int, time_limit: int, record: bool = False,
                hooks: RolloutHooks | None = None, disturb: Callable[[int, object], None] | None = None
                ) -> RolloutResult:
    """Execute ``agent``'s chunks in ``env``: the first ``n_action_steps`` actions of each, until
    success, ``env.failure()`` or ``time_limit`` control steps.

    Args:
        record: also return ``states`` (N, 10), ``actions`` (N, 10) and the first ``keypoints``.
        hooks: told of every observation, plan, step and the end (a recorder), or None.
        disturb: ``disturb(step, env)``, called before every re-plan but the first (a scripted push).
    """
    steps, reason, first = 0, Outcome.TIME_LIMIT.value, None
    states, actions = [], []
    done = False
    while steps < time_limit and not done:
        if steps > 0 and disturb is not None:
            disturb(steps, env)
        chunk, seen = agent.act(steps, env)
        if seen is not None:
            first = seen if first is None else first
            if hooks is not None:
                hooks.on_observe(steps, seen, env)
        if hooks is not None:
            hooks.on_plan(steps, chunk, env)
        for a in chunk[:n_action_steps]:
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
                reason, done = Outcome.SUCCESS.value, True
            elif failure is not None:
                reason, done = str(failure), True
            if done or steps >= time_limit:
                break
    outcome = Outcome(reason) if reason in (Outcome.SUCCESS.value, Outcome.TIME_LIMIT.value) else Outcome.FAILURE
    arrays = {}
    if record:
        arrays = dict(states=np.asarray(states, np.float32).reshape(-1, 10),
                      actions=np.asarray(actions, np.float32).reshape(-1, 10), keypoints=first)
    out = RolloutResult(outcome, reason, steps, agent.replans, agent.observations, **arrays)
    if hooks is not None:
        hooks.on_end(out, env)
    return out
