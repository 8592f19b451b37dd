"""``kdil-studio serve-policy RUN``: a trained run served to a robot's control loop over WebSocket.

One :class:`PolicyService` holds the run's policy (eager torch or ONNX Runtime) and its
observer (the run's own templates, cloud and backend: :func:`kdil_studio.policy.run.run_observer`),
so the server sees keypoints made like those the policy was trained on. Each connection has
its own episode (an :class:`~kdil_studio.policy.rollout.EpisodePlanner`: keypoints, re-match
schedule, chunk seeds), created by ``reset`` and dropped when the connection closes;
connections are independent. The heavy work (features, matching, the chunk) runs in a
worker thread, one request at a time, so a slow or hostile client never blocks the
event loop that answers the others.

Security: binds 127.0.0.1 unless told otherwise (and warns then); an optional shared
``token`` that ``hello`` must carry before anything else is answered; a size limit per
message; msgpack without pickle (:mod:`kdil_studio.deploy.protocol`). A message that breaks
the protocol gets an ``error`` reply and the connection stays open; a wrong token gets an
``error`` reply and the connection is closed.
"""

from __future__ import annotations

import asyncio
import hmac
import itertools
import threading
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from kdil_studio.deploy.protocol import CLIENT_TYPES, MAX_MESSAGE_BYTES, VERSION, ProtocolError, decode, encode, \
    require, require_array
from kdil_studio.errors import InputError, KdilError, first_line
from kdil_studio.geometry.camera import Camera
from kdil_studio.policy.config import STATE_DIM
from kdil_studio.policy.rollout import EpisodePlanner

LOCAL_HOSTS = ("127.0.0.1", "localhost", "::1")
STATE_LAYOUT = ["x", "y", "z", "r0", "r1", "r2", "r3", "r4", "r5", "gripper_width"]
"""The (10,) state and action: end-effector position (m, robot base frame), 6D rotation (the
first two columns of the rotation matrix), gripper width (m)."""


def run_cameras(run_dir: Path, info: Mapping[str, Any]) -> list[Camera]:
    """The cameras (intrinsics, ``T_base_cam``) of the run's first training episode: what a
    ``reset`` without calibration is lifted with; [] when that dataset is not beside the run
    (a run folder copied to the robot alone: then every ``reset`` must carry its cameras)."""
    from kdil_studio.data.dataset import EpisodeDataset

    first = info["episodes"][0]
    try:
        return EpisodeDataset.open(run_dir.parent.parent / first["dataset"]).episode(int(first["episode"])).cameras
    except (KdilError, OSError):
        return []


@dataclass
class Episode:
    """One connection's episode."""

    planner: EpisodePlanner
    cameras: list[Camera]


@dataclass
class Connection:
    """One client's state; dropped from :attr:`PolicyService.connections` when it disconnects."""

    id: int
    authenticated: bool
    episode: Episode | None = None


class PolicyService:
    """The served run and its connections (module docstring).

    Args:
        run_dir: the run folder.
        runtime: ``"torch"`` or ``"onnx"`` action chunks.
        rematch_every: closed loop: re-match every N control steps from the frames ``infer``
            carries (None: open loop, the ``reset`` frame only).
        device: where the feature extractor runs.
        token: the shared secret ``hello`` must carry (None: no token).
        max_bytes: size limit of one message.
        echo: told of the ONNX export.
    """

    def __init__(self, run_dir: str | Path, runtime: str = "torch", rematch_every: int | None = None,
                 device: str = "cpu", token: str | None = None, max_bytes: int = MAX_MESSAGE_BYTES,
                 allow_changed_matching: bool = False, echo: Callable[[str], None] | None = None) -> None:
        from kdil_studio.policy.checkpoint import load_policy
        from kdil_studio.policy.run import read_run_info, run_observer

        if rematch_every is not None and rematch_every < 1:
            raise InputError(f"--rematch-every must be >= 1, got {rematch_every}")
        if max_bytes < 1024:
            raise InputError(f"the message size limit must be >= 1024 bytes, got {max_bytes}")
        self.run_dir = Path(run_dir)
        self.info = read_run_info(self.run_dir)
        self.observer = run_observer(self.run_dir, device=device, allow_changed_matching=allow_changed_matching)
        self.policy, self.pinfo = load_policy(self.run_dir, runtime=runtime, echo=echo)
        self.cameras = run_cameras(self.run_dir, self.info)
        self.runtime, self.rematch_every, self.token, self.max_bytes = runtime, rematch_every, token, max_bytes
        self.connections: dict[int, Connection] = {}
        self._ids = itertools.count(1)
        self._compute = threading.Lock()

    # ------------------------------------------------------------------ messages
    def hello(self) -> dict[str, Any]:
        """The fields of the server's ``hello`` (docs/deploy.md)."""
        c = self.policy.config
        return {
            "server": "kdil-studio", "protocol": VERSION, "run": self.run_dir.name, "task": self.info["task"]["name"],
            "roles": list(self.info["roles"]), "obs": self.info["obs"],
            "keypoint_names": list(self.pinfo.get("keypoint_names", [])), "n_keypoints": c.n_keypoints,
            "cameras": [cam.to_dict() for cam in self.cameras],
            "frame_keys": {"rgb": "(H, W, 3) uint8", "depth": "(H, W) uint16 millimetres (0 invalid) or float32 metres",
                           "segmentation": "optional (H, W) int16 index into roles, -1 none"},
            "state_layout": STATE_LAYOUT, "action_layout": STATE_LAYOUT, "horizon": c.horizon,
            "n_action_steps": c.n_action_steps, "mean_length": float(self.pinfo["mean_length"]),
            "rematch_every": self.rematch_every, "runtime": self.runtime,
            "checkpoint_step": int(self.pinfo.get("step", -1)), "max_message_bytes": self.max_bytes,
            "token_required": self.token is not None,
        }

    def open(self) -> Connection:
        """A new connection's state (authenticated when the server has no token)."""
        conn = Connection(next(self._ids), authenticated=self.token is None)
        self.connections[conn.id] = conn
        return conn

    def close(self, conn: Connection) -> None:
        """Drop a connection's state (its episode)."""
        self.connections.pop(conn.id, None)

    def respond(self, conn: Connection, data: bytes | str) -> tuple[bytes, bool]:
        """The reply to one message and whether to close the connection after it. Never raises
        for a client's input: a broken message gets an ``error`` reply."""
        start = time.perf_counter()
        try:
            msg = decode(data, CLIENT_TYPES, self.max_bytes)
            decoded = 1000 * (time.perf_counter() - start)
            kind = msg["type"]
            if kind == "hello":
                if self.token is not None:
                    given = msg.get("token")
                    if not isinstance(given, str) or not hmac.compare_digest(given.encode(), self.token.encode()):
                        return encode("error", message="wrong or missing token"), True
                    conn.authenticated = True
                return encode("hello", **self.hello()), False
            if not conn.authenticated:
                return encode("error", message="send hello with the token first"), True
            with self._compute:
                reply = self._reset(conn, msg) if kind == "reset" else self._infer(conn, msg)
            reply["timings_ms"] = {"decode": decoded, **reply["timings_ms"],
                                   "total": 1000 * (time.perf_counter() - start)}
            return encode("chunk", **reply), False
        except KdilError as exc:
            return encode("error", message=str(exc)), False
        except Exception as exc:  # a hostile frame that passed the checks must not take the server down
            return encode("error", message=f"could not process the message ({type(exc).__name__}: "
                                           f"{first_line(exc)})"), False

    def _reset(self, conn: Connection, msg: Mapping[str, Any]) -> dict[str, Any]:
        cameras = self.cameras
        if msg.get("cameras") is not None:
            cams = require(msg, "cameras", list)
            try:
                cameras = [Camera.from_dict(c) for c in cams]
            except (KdilError, KeyError, TypeError, ValueError) as exc:
                raise ProtocolError(f"reset: bad camera calibration ({first_line(exc)})") from None
        if not cameras:
            raise ProtocolError("reset: send the cameras' calibration (the run's training dataset is not on this server)")
        seed = msg.get("seed", 0)
        if not isinstance(seed, int) or isinstance(seed, bool) or not 0 <= seed < 2**31:
            raise ProtocolError("reset: seed must be an integer in [0, 2^31)")
        state = require_array(msg, "state", (STATE_DIM,))
        frames = self._frames(msg, cameras, required=True)
        planner = EpisodePlanner(self.policy, self.pinfo["mean_length"], seed, self.rematch_every)
        conn.episode = Episode(planner, cameras)
        return self._plan(conn.episode, 0, state, frames)

    def _infer(self, conn: Connection, msg: Mapping[str, Any]) -> dict[str, Any]:
        if conn.episode is None:
            raise ProtocolError("infer before reset: send reset with the first frame")
        step = require(msg, "step", int)
        if not 0 <= step < 10**7:
            raise ProtocolError(f"infer: step must be in [0, 1e7), got {step}")
        state = require_array(msg, "state", (STATE_DIM,))
        frames = self._frames(msg, conn.episode.cameras, required=False)
        return self._plan(conn.episode, step, state, frames)

    def _frames(self, msg: Mapping[str, Any], cameras: list[Camera], required: bool) -> dict[str, np.ndarray] | None:
        if msg.get("frames") is None:
            if required:
                raise ProtocolError(f"{msg['type']}: frames are required")
            return None
        frames = require(msg, "frames", dict)
        if not all(isinstance(v, np.ndarray) for v in frames.values()):
            raise ProtocolError(f"{msg['type']}: every frames entry must be an array")
        if self.observer.source == "oracle":
            if "keypoints_gt" not in frames:
                raise ProtocolError(f"{msg['type']}: an oracle run needs frames['keypoints_gt'] (simulated data only)")
            return dict(frames)
        fused = self.observer.matcher.cloud.cameras
        for cam in cameras:
            if fused and cam.name not in fused:
                continue
            rgb, depth = frames.get(f"{cam.name}/rgb"), frames.get(f"{cam.name}/depth")
            if rgb is None or rgb.shape != (cam.height, cam.width, 3) or rgb.dtype != np.uint8:
                raise ProtocolError(f"{msg['type']}: {cam.name}/rgb must be ({cam.height}, {cam.width}, 3) uint8")
            if depth is None or depth.shape != (cam.height, cam.width) or depth.dtype.name not in ("uint16", "float32"):
                raise ProtocolError(f"{msg['type']}: {cam.name}/depth must be ({cam.height}, {cam.width}) uint16 "
                                    "millimetres or float32 metres")
            seg = frames.get(f"{cam.name}/segmentation")
            if seg is not None and (seg.shape != depth.shape or seg.dtype.name != "int16"):
                raise ProtocolError(f"{msg['type']}: {cam.name}/segmentation must be ({cam.height}, {cam.width}) int16")
        return dict(frames)

    def _plan(self, ep: Episode, step: int, state: np.ndarray, frames: dict | None) -> dict[str, Any]:
        planner, timings, observed = ep.planner, {}, False
        if planner.due(step, state) and frames is not None:
            obs = self.observer.observe(frames, ep.cameras, planner.keypoints)
            planner.observe(step, obs.keypoints)
            timings.update({f"observe_{k}": v for k, v in obs.timings_ms.items()})
            observed = True
        clock = time.perf_counter()
        chunk = planner.plan(step, state)
        timings["chunk"] = 1000 * (time.perf_counter() - clock)
        by_role = {}
        if self.observer.templates:  # oracle runs observe the simulator's keypoints, not templates
            sizes = np.cumsum([len(t.keypoints) for t in self.observer.templates])[:-1]
            by_role = dict(zip(self.observer.roles, np.split(planner.keypoints, sizes)))
        return {"step": step, "actions": np.asarray(chunk, np.float32), "keypoints": planner.keypoints,
                "keypoints_by_role": by_role,
                "observed": observed, "rematch_at": planner.rematch_at, "replan": planner.replans - 1,
                "timings_ms": timings}


async def serve_async(service: PolicyService, host: str = "127.0.0.1", port: int = 8765,
                      ready: Callable[[Any], None] | None = None, stop: asyncio.Future | None = None) -> None:
    """Serve ``service`` on ``host:port`` until ``stop`` is done (forever when None);
    ``ready(server)`` once listening (the server's ``sockets`` name the bound port)."""
    from websockets.asyncio.server import serve

    async def handler(ws) -> None:
        conn = service.open()
        try:
            async for data in ws:
                reply, close = await asyncio.to_thread(service.respond, conn, data)
                await ws.send(reply)
                if close:
                    await ws.close(1008, "policy violation")
                    break
        except Exception:  # the peer vanished mid-message: nothing to answer
            pass
        finally:
            service.close(conn)

    # websockets refuses frames over max_size with close code 1009; up to twice the limit
    # reach decode(), which answers with an error message instead
    async with serve(handler, host, port, max_size=2 * service.max_bytes, compression=None) as server:
        if ready is not None:
            ready(server)
        await (stop if stop is not None else asyncio.get_running_loop().create_future())


def check_host(host: str) -> str | None:
    """A warning when ``host`` is not a loopback address (anyone on the network could drive the robot)."""
    if host in LOCAL_HOSTS:
        return None
    return (f"serving on {host}: every machine that reaches it can ask for actions; keep it on a trusted "
            "network and pass --token")


def serve_policy(run_dir: str | Path, host: str = "127.0.0.1", port: int = 8765, rematch_every: int | None = None,
                 runtime: str = "torch", token: str | None = None, device: str = "cpu",
                 max_bytes: int = MAX_MESSAGE_BYTES, echo: Callable[[str], None] = print,
                 allow_changed_matching: bool = False) -> None:
    """Load the run and serve it until interrupted (the ``serve-policy`` command)."""
    try:
        import msgpack  # noqa: F401
        import websockets  # noqa: F401
    except ImportError as exc:
        raise InputError(f"serve-policy needs {exc.name}: pip install 'kdil-studio[deploy]'") from None
    if not 1 <= port <= 65535:
        raise InputError(f"--port must be in [1, 65535], got {port}")
    warning = check_host(host)
    if warning is not None:
        echo(f"warning: {warning}")
    service = PolicyService(run_dir, runtime=runtime, rematch_every=rematch_every, device=device, token=token,
                            max_bytes=max_bytes, allow_changed_matching=allow_changed_matching, echo=echo)
    loop = "open loop" if rematch_every is None else f"closed loop, re-match every {rematch_every} steps"
    echo(f"serving {service.run_dir.name} ({service.info['task']['name']}, {loop}, {runtime}) on ws://{host}:{port}"
         + (" (token required)" if token else ""))
    try:
        asyncio.run(serve_async(service, host, port))
    except OSError as exc:
        raise InputError(f"cannot listen on {host}:{port}: {exc.strerror or exc}") from None
