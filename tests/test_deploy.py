"""The policy server (kdil_studio.deploy): protocol, hostile and honest clients, token, size
limit, state freed on disconnect, and a remote rollout that equals the in-process one."""

from __future__ import annotations

import asyncio
import socket
import threading
import time

import msgpack
import numpy as np
import pytest

from kdil_studio.deploy.protocol import VERSION, ProtocolError, decode, encode

pytestmark = pytest.mark.usefixtures("one_torch_thread")

LIMIT = 6 * 2**20
"""The test server's message size limit (a reset of two cameras is about 4.3 MB with segmentation)."""


# ---------------------------------------------------------------------------- protocol alone
def test_arrays_round_trip_and_malformed_messages_are_refused():
    arrays = {"u8": np.arange(24, dtype=np.uint8).reshape(2, 3, 4), "f32": np.linspace(0, 1, 5, dtype=np.float32),
              "i16": -np.ones((2, 2), np.int16), "b": np.array([True, False])}
    msg = decode(encode("infer", step=3, frames=arrays), ("infer",))
    assert msg["v"] == VERSION and msg["type"] == "infer" and msg["step"] == 3
    for k, a in arrays.items():
        assert msg["frames"][k].dtype == a.dtype and np.array_equal(msg["frames"][k], a)

    def packed(obj):
        return msgpack.packb(obj, use_bin_type=True)

    bad = {
        "text": "hello",
        "not msgpack": b"\xc1\xc1\xc1",
        "not a map": packed([1, 2]),
        "old version": packed({"v": 0, "type": "infer"}),
        "unknown type": packed({"v": VERSION, "type": "shutdown"}),
        "short array": packed({"v": VERSION, "type": "infer", "a": {"__nd__": 1, "dtype": "float32", "shape": [4],
                                                                     "data": b"\0" * 15}}),
        "object dtype": packed({"v": VERSION, "type": "infer", "a": {"__nd__": 1, "dtype": "object", "shape": [1],
                                                                      "data": b"\0" * 8}}),
        "negative shape": packed({"v": VERSION, "type": "infer", "a": {"__nd__": 1, "dtype": "uint8", "shape": [-1],
                                                                        "data": b""}}),
        "extension type": msgpack.packb({"v": VERSION, "type": "infer", "x": msgpack.ExtType(1, b"pickle")}),
        "over the limit": packed({"v": VERSION, "type": "infer", "pad": b"\0" * 2048}),
    }
    for name, data in bad.items():
        with pytest.raises(ProtocolError):
            decode(data, ("infer",), max_bytes=1024 if name == "over the limit" else 2**20)
    with pytest.raises(ProtocolError, match="cannot send"):
        encode("infer", obj=object())


# ---------------------------------------------------------------------------- a served run
@pytest.fixture(scope="module")
def fine_run(tmp_path_factory):
    """A tiny drawer policy observing fine-matched keypoints (2 rendered demos, 30 steps)."""
    from kdil_studio.data.dataset import EpisodeDataset
    from kdil_studio.policy.config import tiny_config
    from kdil_studio.policy.train_session import train_session
    from kdil_studio.sim.experts import run_expert_episode
    from kdil_studio.sim.presets import create_preset_session, seed_templates

    root = tmp_path_factory.mktemp("sessions")
    sess = create_preset_session("tiny", "drawer", root)
    seed_templates(sess)
    demos = [run_expert_episode("drawer", seed=s, render=True) for s in range(2)]
    ds = EpisodeDataset.create(root / "tiny" / "drawer_seen.zarr", demos[0].cameras)
    for d in demos:
        ds.append(d)
    return train_session("tiny", obs="fine", steps=30, seed=0, root=root, run="fine",
                         config=tiny_config(num_inference_steps=4, checkpoint_every=10**6))


class Served:
    """A PolicyService served on 127.0.0.1 from a background thread's event loop."""

    def __init__(self, service) -> None:
        from kdil_studio.deploy.server import serve_async

        self.service = service
        self.loop = asyncio.new_event_loop()
        self.port = None
        started = threading.Event()

        def ready(server):
            self.port = server.sockets[0].getsockname()[1]
            started.set()

        async def main():
            self.stop = self.loop.create_future()
            await serve_async(service, "127.0.0.1", 0, ready=ready, stop=self.stop)

        self.thread = threading.Thread(target=self.loop.run_until_complete, args=(main(),), daemon=True)
        self.thread.start()
        assert started.wait(30)
        self.url = f"ws://127.0.0.1:{self.port}"

    def close(self) -> None:
        self.loop.call_soon_threadsafe(self.stop.set_result, None)
        self.thread.join(10)


@pytest.fixture(scope="module")
def service(fine_run):
    from kdil_studio.deploy.server import PolicyService

    return PolicyService(fine_run, rematch_every=8, max_bytes=LIMIT)


@pytest.fixture(scope="module")
def served(service):
    s = Served(service)
    yield s
    s.close()


def _first_frame(seed: int):
    from kdil_studio.sim.rollouts import env_frame
    from kdil_studio.sim.world import SimEnv

    env = SimEnv("drawer", seed=seed, render=True)
    try:
        frame = {k: v for k, v in env_frame(env).items() if k != "state"}
        return frame, env.state(), env.cameras
    finally:
        env.close()


def _wait_for(predicate, timeout=10.0):
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if predicate():
            return True
        time.sleep(0.05)
    return predicate()


def test_hello_states_what_the_server_expects(served):
    from kdil_studio.deploy.client import PolicyClient

    with PolicyClient(served.url) as client:
        h = client.hello
    assert h["protocol"] == VERSION and h["task"] == "drawer" and h["obs"] == "fine"
    assert [c["name"] for c in h["cameras"]] == ["front", "side"]
    assert (h["cameras"][0]["width"], h["cameras"][0]["height"]) == (640, 480)
    assert len(h["state_layout"]) == 10 and h["action_layout"] == h["state_layout"]
    assert h["horizon"] == 20 and h["n_action_steps"] == 8 and h["rematch_every"] == 8
    assert h["max_message_bytes"] == LIMIT and h["token_required"] is False


def test_a_hostile_client_and_two_honest_ones(served, service):
    from websockets.sync.client import connect

    from kdil_studio.deploy.client import PolicyClient

    frame, state, cameras = _first_frame(11)
    frame2, state2, _ = _first_frame(12)
    # alone: the reference chunks of each honest episode
    with PolicyClient(served.url) as c:
        ref_a = [c.reset(frame, state, seed=5)] + [c.infer(8, state, frame)]
        ref_b = [c.reset(frame2, state2, seed=6)] + [c.infer(8, state2)]
    assert ref_a[1].observed and ref_a[1].keypoints.shape == ref_a[0].keypoints.shape
    assert not ref_b[1].observed and ref_b[0].rematch_at == 8

    hostile = connect(served.url, max_size=None)
    a, b = PolicyClient(served.url), PolicyClient(served.url)
    try:
        got_a, got_b = [a.reset(frame, state, seed=5)], [b.reset(frame2, state2, seed=6)]
        big = np.zeros(LIMIT + 1024, np.uint8)
        garbage = [
            "text, not msgpack",
            b"\x00\x01\x02",
            msgpack.packb({"v": VERSION, "type": "infer", "step": 0}),  # before reset
            msgpack.packb({"v": VERSION, "type": "reset", "state": [1, 2]}),
            encode("reset", frames={"front/rgb": np.zeros((4, 4, 3), np.uint8)}, state=np.zeros(10, np.float32)),
            encode("reset", frames=frame, state=np.full(10, np.nan, np.float32)),
            encode("reset", frames=frame, state=np.zeros(10, np.float32), cameras=[{"name": "front"}]),
            encode("reset", frames={**frame, "front/depth": frame["front/depth"].astype(np.int64)},
                   state=np.zeros(10, np.float32)),
            msgpack.packb({"v": VERSION, "type": "reset", "frames": {"front/rgb": {"__nd__": 1, "dtype": "uint8",
                                                                                   "shape": [2**31, 2**31],
                                                                                   "data": b""}}}),
            encode("infer", step=0, pad=big),  # over the limit, under the transport's 2x
        ]
        for data in garbage:
            hostile.send(data)
            reply = decode(hostile.recv(timeout=60), ("error",), max_bytes=2**20)
            assert reply["type"] == "error" and reply["message"]
            # the honest clients are served in between, each on its own episode
        got_a.append(a.infer(8, state, frame))
        got_b.append(b.infer(8, state2))
        hostile.send(encode("hello"))
        assert decode(hostile.recv(timeout=30), ("hello",))["task"] == "drawer"  # still served
        for got, ref in ((got_a, ref_a), (got_b, ref_b)):
            for g, r in zip(got, ref):
                assert np.array_equal(g.actions, r.actions) and np.array_equal(g.keypoints, r.keypoints)
        assert not np.array_equal(got_a[0].actions, got_b[0].actions)
        assert got_a[0].timings_ms["chunk"] > 0 and got_a[0].timings_ms["observe_features"] > 0
        assert got_a[0].timings_ms["total"] >= got_a[0].timings_ms["observe_total"] + got_a[0].timings_ms["chunk"]
        # a message over twice the limit is cut by the transport: that connection closes, the server stays up
        from websockets.exceptions import ConnectionClosed

        hostile.send(encode("infer", step=0, pad=np.zeros(2 * LIMIT + 1, np.uint8)))
        with pytest.raises(ConnectionClosed):
            hostile.recv(timeout=30)
        assert a.infer(16, state).replan == 2 and b.infer(16, state2).replan == 2
    finally:
        hostile.close()
        a.close()
        b.close()


def test_disconnecting_mid_episode_frees_the_state(served, service):
    from kdil_studio.deploy.client import PolicyClient

    assert _wait_for(lambda: len(service.connections) == 0)
    frame, state, _ = _first_frame(13)
    clients = [PolicyClient(served.url) for _ in range(2)]
    for c in clients:
        c.reset(frame, state, seed=1)
    assert len(service.connections) == 2
    assert all(conn.episode is not None for conn in service.connections.values())
    clients[0].ws.socket.shutdown(socket.SHUT_RDWR)  # vanishes without a closing handshake, mid-episode
    assert _wait_for(lambda: len(service.connections) == 1)
    clients[1].close()
    assert _wait_for(lambda: len(service.connections) == 0)


def test_the_token_is_required(fine_run, service):
    from kdil_studio.deploy.client import PolicyClient, ServerError
    from kdil_studio.deploy.server import check_host

    service.token = "s3cret"
    served = Served(service)
    try:
        with pytest.raises(ServerError, match="token"):
            PolicyClient(served.url)
        with pytest.raises(ServerError, match="token"):
            PolicyClient(served.url, token="guess")
        from websockets.sync.client import connect

        ws = connect(served.url)  # skipping hello: refused, and the connection is closed
        ws.send(encode("infer", step=0, state=np.zeros(10, np.float32)))
        assert "hello" in decode(ws.recv(timeout=10), ("error",))["message"]
        with pytest.raises(Exception):
            ws.recv(timeout=10)
        with PolicyClient(served.url, token="s3cret") as client:
            assert client.hello["token_required"] is True
    finally:
        service.token = None
        served.close()
    assert check_host("127.0.0.1") is None and "0.0.0.0" in check_host("0.0.0.0")


@pytest.mark.parametrize("rematch_every", [None, 8])
def test_a_remote_rollout_equals_the_in_process_one(fine_run, rematch_every, rematch_to_the_end):
    from kdil_studio.deploy.client import PolicyClient
    from kdil_studio.deploy.server import PolicyService
    from kdil_studio.sim.rollouts import rollout_run

    served = Served(PolicyService(fine_run, rematch_every=rematch_every))
    try:
        with PolicyClient(served.url) as client:
            remote = rollout_run(fine_run, episodes=2, seed=21, time_limit=24, record=False, write=False,
                                 remote=client)
    finally:
        served.close()
    local = rollout_run(fine_run, episodes=2, seed=21, time_limit=24, record=False, write=False,
                        rematch_every=rematch_every)
    assert remote["remote"] is True and local["remote"] is False
    assert remote["rematch_every"] == local["rematch_every"] == rematch_every
    keys = ("seed", "success", "outcome", "steps", "reason", "replans", "observations")
    assert [{k: r[k] for k in keys} for r in remote["episodes"]] == [{k: r[k] for k in keys} for r in local["episodes"]]
    assert all(r["observations"] == (1 if rematch_every is None else 3) for r in local["episodes"])


def test_cli_refusals_are_one_line_errors(tmp_path, fine_run):
    import subprocess
    import sys

    def kdil(*args):
        return subprocess.run([sys.executable, "-m", "kdil_studio.cli", *args], capture_output=True, text=True,
                              timeout=300)

    def one_line(result, needle):
        lines = result.stderr.strip().splitlines()
        assert result.returncode == 2 and len(lines) == 1 and lines[0].startswith("error: "), result.stderr
        assert needle in lines[0] and "Traceback" not in result.stderr + result.stdout

    one_line(kdil("serve-policy", str(tmp_path)), "not a training run")
    one_line(kdil("serve-policy", str(fine_run), "--rematch-every", "0"), "--rematch-every must be >= 1")
    with socket.socket() as s:  # a port nobody listens on
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    one_line(kdil("rollout", str(fine_run), "--remote", f"ws://127.0.0.1:{port}", "--episodes", "1"),
             "cannot reach the policy server")
    one_line(kdil("rollout", str(fine_run), "--remote", "http://x"), "ws://")


def test_frame_in_chunk_out_latency_reports_every_stage(fine_run):
    from kdil_studio.bench.frame_latency import STAGES, format_frame_latency, frame_latency

    res = frame_latency(fine_run, repeats=1)
    assert res["cameras"] == [("front", 640, 480), ("side", 640, 480)] and res["pushed"] is False  # a fixed cabinet
    for path in ("tracked", "full"):
        m = res[path]["median_ms"]
        assert set(m) == set(STAGES) and all(m[s] > 0 for s in STAGES)
        assert m["total"] >= m["features"] + m["cloud"] + m["match"] + m["chunk"]
        assert m["features"] > 5  # the extractor's two 640x480 images, not only the cache lookup
    assert res["met"] == (res["tracked"]["median_ms"]["total"] <= res["goal_ms"])
    assert res["cloud"] == {"pixel_stride": 1, "feature_crop": None}  # the run's own cloud is what is timed
    assert "frame in -> chunk out (front 640x480 + side 640x480, pixel stride 1, whole images" in format_frame_latency(res)


def test_a_run_copied_without_its_datasets_needs_the_cameras_in_reset(fine_run, tmp_path):
    import shutil

    from kdil_studio.deploy.server import PolicyService

    alone = tmp_path / "robot" / "runs" / "fine"
    shutil.copytree(fine_run, alone)
    service = PolicyService(alone)
    assert service.hello()["cameras"] == []
    conn = service.open()
    frame, state, cameras = _first_frame(14)
    reply, close = service.respond(conn, encode("reset", frames=frame, state=state))
    assert not close and "calibration" in decode(reply, ("error",))["message"]
    reply, _ = service.respond(conn, encode("reset", frames=frame, state=state, cameras=[c.to_dict() for c in cameras]))
    chunk = decode(reply, ("chunk",))
    assert chunk["actions"].shape == (20, 10) and chunk["observed"] is True
    service.close(conn)
    assert service.connections == {}
