"""No leftovers: what a killed write leaves is cleaned at the next open, and the Rerun viewer the
studio started stops with the server, also when the server is killed with SIGKILL. (Refusals that leave nothing are the corpus's
tests/test_hostile_*.py: ``train --steps 0``, ``sim generate --task teapot --out a/b/x.zarr``.)"""

from __future__ import annotations

import subprocess
from pathlib import Path

from _hostile import build_world, kdil


def test_stale_session_temp_files_are_removed_at_open(tmp_path: Path) -> None:
    world = build_world(tmp_path)
    folder = world / "sessions" / "s"
    stale = [folder / ".session.json.abc123.tmp", folder / ".session.json.zz9.tmp"]
    for path in stale:
        path.write_text('{"half": ')  # what a server killed between write and rename leaves
    other = folder / ".notes.tmp"
    other.write_text("mine")
    assert kdil("session", "show", "s", "--root", "sessions", cwd=world).code == 0
    assert not any(p.exists() for p in stale)
    assert other.read_text() == "mine"  # only the session file's own temp files go


def test_the_viewer_the_studio_started_stops_with_the_server(tmp_path: Path) -> None:
    from kdil_studio.replay.viewer import Viewer
    from kdil_studio.studio.app import serve

    world = build_world(tmp_path)
    app = serve("s", port=0, root=world / "sessions", block=False)
    process = subprocess.Popen(["sleep", "300"])  # stands in for `rerun --serve-web` (same handle)
    app.jobs.rollout._viewer = Viewer(process, None)
    app.stop()
    assert process.wait(timeout=10) is not None


def _children(pid: int) -> list[int]:
    text = Path(f"/proc/{pid}/task/{pid}/children").read_text()
    return [int(p) for p in text.split()]


def _gone(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except FileNotFoundError:
        return True
    return state == "Z"  # exited, not yet reaped by its new parent


def test_the_web_viewer_stops_when_its_parent_is_killed(tmp_path: Path) -> None:
    """kill -9 of the process that opened the viewer (the studio, `replay --web`) stops the viewer too."""
    import os
    import signal
    import sys
    import time

    import rerun as rr

    path = tmp_path / "x.rrd"
    recording = rr.RecordingStream("kdil-test")
    recording.save(str(path))
    recording.log("world/points", rr.Points3D([[0, 0, 0], [1, 1, 1]]))
    recording.disconnect()
    script = ("import socket, sys, time\n"
              "from kdil_studio.replay.viewer import open_viewer\n"
              "s = socket.socket(); s.bind(('127.0.0.1', 0)); port = s.getsockname()[1]; s.close()\n"
              f"v = open_viewer({str(path)!r}, web=True, port=port, browser=False)\n"
              "print(v.process.pid, flush=True)\n"
              "time.sleep(600)\n")
    opener = subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE, text=True)
    try:
        tether = int(opener.stdout.readline())
        (viewer,) = _children(tether)
        assert "rerun" in Path(f"/proc/{viewer}/cmdline").read_text()
        os.kill(opener.pid, signal.SIGKILL)
        opener.wait(timeout=10)
        deadline = time.monotonic() + 15
        while time.monotonic() < deadline and not (_gone(tether) and _gone(viewer)):
            time.sleep(0.1)
        assert _gone(viewer), "the Rerun viewer outlived kill -9 of the process that opened it"
        assert _gone(tether)
    finally:
        if opener.poll() is None:
            opener.kill()
