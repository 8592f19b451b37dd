"""``PolicyClient``: a robot's (or the simulator's) side of the policy server.

    with PolicyClient("ws://127.0.0.1:8765", token=None) as client:
        client.hello                     # cameras, state / action layout, horizon, ...
        chunk = client.reset(frames, state, seed=0)   # first frame -> keypoints + first chunk
        ...execute chunk.actions[:client.hello["n_action_steps"]]...
        chunk = client.infer(step, state, frames if chunk.wants_frames(step) else None)

Synchronous (``websockets.sync``): a control loop asks and waits. Messages are
:mod:`kdil_studio.deploy.protocol`'s; an ``error`` reply raises :class:`ServerError`.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from kdil_studio.deploy.protocol import MAX_MESSAGE_BYTES, SERVER_TYPES, decode, encode
from kdil_studio.errors import InputError, KdilError
from kdil_studio.geometry.camera import Camera


class ServerError(KdilError):
    """The server answered with an ``error`` message (its text is this error's)."""


@dataclass(frozen=True)
class Chunk:
    """One ``chunk`` reply."""

    step: int
    """The control step it was planned at."""
    actions: np.ndarray
    """(horizon, 10) float32 target states (layout ``hello["action_layout"]``)."""
    keypoints: np.ndarray
    """(K, 3) float32 keypoints the chunk used, base frame, metres."""
    keypoints_by_role: dict[str, np.ndarray]
    """Role -> its (K_role, 3) keypoints (empty for an oracle run)."""
    observed: bool
    """The keypoints were (re-)matched from this message's frames."""
    rematch_at: int | None
    """Send frames with the next ``infer`` whose step is at least this (None: open loop)."""
    replan: int
    """Index of this chunk in the episode (0 = the reset's)."""
    timings_ms: dict[str, float]
    """Server wall milliseconds per stage: ``decode``, ``observe_features``, ``observe_cloud``,
    ``observe_labels``, ``observe_match``, ``observe_total`` (when observed), ``chunk``, ``total``."""

    def wants_frames(self, step: int) -> bool:
        """Whether an ``infer`` at ``step`` should carry the latest frames."""
        return self.rematch_at is not None and step >= self.rematch_at


class PolicyClient:
    """A connection to ``kdil-studio serve-policy`` (module docstring).

    Args:
        url: ``ws://host:port``.
        token: the server's shared secret, when it has one.
        timeout: seconds to wait for the connection and for each reply.
        max_bytes: size limit of a reply.
    """

    def __init__(self, url: str, token: str | None = None, timeout: float = 60.0,
                 max_bytes: int = MAX_MESSAGE_BYTES) -> None:
        try:
            from websockets.sync.client import connect
        except ImportError:
            raise InputError("the policy client needs websockets and msgpack: pip install 'kdil-studio[deploy]'") from None
        if not url.startswith(("ws://", "wss://")):
            raise InputError(f"--remote must be a ws:// or wss:// address, got {url!r}")
        self.url, self.timeout, self.max_bytes = url, timeout, max_bytes
        try:
            self.ws = connect(url, open_timeout=timeout, max_size=2 * max_bytes, compression=None)
        except (OSError, TimeoutError) as exc:
            raise InputError(f"cannot reach the policy server at {url}: {exc}") from None
        self.hello: dict[str, Any] = self._ask("hello", **({} if token is None else {"token": token}))

    def _ask(self, kind: str, **fields: Any) -> dict[str, Any]:
        from websockets.exceptions import ConnectionClosed

        try:
            self.ws.send(encode(kind, **fields))
            reply = decode(self.ws.recv(timeout=self.timeout), SERVER_TYPES, self.max_bytes)
        except ConnectionClosed as exc:
            raise ServerError(f"the policy server closed the connection ({exc})") from None
        except TimeoutError:
            raise ServerError(f"no reply from the policy server within {self.timeout:g} s") from None
        if reply["type"] == "error":
            raise ServerError(str(reply.get("message", "the server refused the message")))
        return reply

    def _chunk(self, reply: Mapping[str, Any]) -> Chunk:
        return Chunk(step=int(reply["step"]), actions=np.asarray(reply["actions"], np.float32),
                     keypoints=np.asarray(reply["keypoints"], np.float32),
                     keypoints_by_role={k: np.asarray(v, np.float32) for k, v in reply["keypoints_by_role"].items()},
                     observed=bool(reply["observed"]), rematch_at=reply["rematch_at"], replan=int(reply["replan"]),
                     timings_ms={k: float(v) for k, v in reply["timings_ms"].items()})

    def reset(self, frames: Mapping[str, np.ndarray], state: np.ndarray, seed: int = 0,
              cameras: list[Camera] | None = None) -> Chunk:
        """Start an episode: the first frame (``<cam>/rgb``, ``<cam>/depth`` [, ``<cam>/segmentation``]),
        the (10,) robot state, the seed of the chunks' noise, the cameras' calibration (default
        the server's, ``hello["cameras"]``) -> the keypoints and the first chunk."""
        fields: dict[str, Any] = {"frames": dict(frames), "state": np.asarray(state, np.float32), "seed": int(seed)}
        if cameras is not None:
            fields["cameras"] = [c.to_dict() for c in cameras]
        return self._chunk(self._ask("reset", **fields))

    def infer(self, step: int, state: np.ndarray, frames: Mapping[str, np.ndarray] | None = None) -> Chunk:
        """The chunk at control ``step`` (steps executed since reset) from the (10,) state, and
        for closed loop the latest frames."""
        fields: dict[str, Any] = {"step": int(step), "state": np.asarray(state, np.float32)}
        if frames is not None:
            fields["frames"] = dict(frames)
        return self._chunk(self._ask("infer", **fields))

    def agent(self, env, seed: int, frame_fn: Callable[[object], dict]) -> RemoteAgent:
        """The :class:`~kdil_studio.policy.rollout.Agent` of one simulated episode (``kdil-studio rollout --remote``)."""
        return RemoteAgent(self, seed, frame_fn)

    def close(self) -> None:
        self.ws.close()

    def __enter__(self) -> PolicyClient:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class RemoteAgent:
    """Asks the server for each chunk of one episode: ``reset`` with the first frame, then
    ``infer`` with the state (and the frames when the server's re-match is due).

    Args:
        client: the connection.
        seed: the episode's seed (the server seeds the chunks' noise with it, as in-process).
        frame_fn: ``frame_fn(env)`` -> the env's current frame dict.
    """

    def __init__(self, client: PolicyClient, seed: int, frame_fn: Callable[[object], dict]) -> None:
        self.client, self.seed, self.frame_fn = client, int(seed), frame_fn
        self.last: Chunk | None = None
        self.replans = 0
        self.observations = 0

    def _wire_frame(self, env) -> dict[str, np.ndarray]:
        return {k: v for k, v in self.frame_fn(env).items() if k != "state"}

    def act(self, step: int, env) -> tuple[np.ndarray, np.ndarray | None]:
        if self.last is None:
            self.last = self.client.reset(self._wire_frame(env), env.state(), seed=self.seed, cameras=env.cameras)
        else:
            frames = self._wire_frame(env) if self.last.wants_frames(step) else None
            self.last = self.client.infer(step, env.state(), frames)
        self.replans += 1
        self.observations += int(self.last.observed)
        return self.last.actions, self.last.keypoints if self.last.observed else None
