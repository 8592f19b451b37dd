"""No leftovers: what a killed write leaves is cleaned at the next open, and the Rerun viewer the
studio started stops with the server. (Refusals that leave nothing are the corpus's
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
