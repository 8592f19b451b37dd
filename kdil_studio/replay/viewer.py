"""Opening a ``.rrd`` in the viewer that ships with rerun-sdk (its ``rerun`` executable).

Native: ``rerun FILE.rrd`` opens a window. Web: ``rerun --serve-web`` serves the bundled
web viewer over HTTP on 127.0.0.1 and streams the recording to it from a gRPC server on
another 127.0.0.1 port; it is used when asked for, or when there is no display (neither
``$DISPLAY`` nor ``$WAYLAND_DISPLAY``). Nothing is downloaded.
"""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
import urllib.error
import urllib.parse
import urllib.request
import webbrowser
from dataclasses import dataclass
from pathlib import Path

from kdil_studio.errors import FormatError, KdilError, NotFoundError, first_line
from kdil_studio.replay.tether import tethered_popen

HOST = "127.0.0.1"
"""Where the web viewer and its gRPC server bind."""


def rerun_command() -> list[str]:
    """The ``rerun`` executable that rerun-sdk bundles (run directly, so stopping it stops the
    viewer); ``python -m rerun_cli`` where the bundle is laid out differently (macOS)."""
    import rerun_cli

    binary = Path(rerun_cli.__file__).parent / ("rerun.exe" if sys.platform.startswith("win") else "rerun")
    return [str(binary)] if binary.is_file() else [sys.executable, "-m", "rerun_cli"]


def has_display() -> bool:
    """Whether a native window can open ($DISPLAY or $WAYLAND_DISPLAY is set)."""
    return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))


def check_rrd(path: str | Path) -> Path:
    """``path`` if it is a readable ``.rrd`` holding a recording.

    Raises:
        NotFoundError: no file there.
        FormatError: the file is not an ``.rrd`` recording.
    """
    from rerun.chunk import RrdReader

    path = Path(path)
    if not path.is_file():
        raise NotFoundError(f"recording {path} does not exist")
    try:
        recordings = RrdReader(path).recordings()
    except (RuntimeError, ValueError, OSError) as exc:
        raise FormatError(f"{path} is not a Rerun .rrd recording ({first_line(exc)})") from None
    if not recordings:
        raise FormatError(f"{path} holds no recording (a blueprint-only .rrd?)")
    return path


@dataclass
class Viewer:
    """A running viewer process."""

    process: subprocess.Popen
    """The ``rerun`` process's tether (:mod:`kdil_studio.replay.tether`): stopping it stops the
    viewer, and the viewer stops when this process dies, even by SIGKILL."""
    url: str | None
    """The web viewer's address (it opens the recording); None for the native viewer."""

    def wait(self) -> int:
        """Block until the viewer exits; Ctrl-C or SIGTERM closes it first. Its exit status."""
        main = threading.current_thread() is threading.main_thread()  # signal handlers live there only
        previous = signal.signal(signal.SIGTERM, _raise_interrupt) if main else None
        try:
            return self.process.wait()
        except KeyboardInterrupt:
            return 130
        finally:
            if main:
                signal.signal(signal.SIGTERM, previous)
            self.close()

    def close(self, timeout: float = 5.0) -> None:
        """Stop the viewer (SIGTERM, SIGKILL after ``timeout`` s) and reap it."""
        if self.process.poll() is None:
            self.process.terminate()
            try:
                self.process.wait(timeout)
            except subprocess.TimeoutExpired:
                self.process.kill()
                self.process.wait()


def _raise_interrupt(signum, frame) -> None:
    raise KeyboardInterrupt


def open_viewer(path: str | Path, web: bool = False, port: int = 9090, browser: bool = True,
                timeout: float = 30.0) -> Viewer:
    """Open the recording ``path``; the web viewer when ``web`` or without a display.

    Args:
        path: a ``.rrd`` file (checked with :func:`check_rrd`).
        web: serve the web viewer instead of opening a window.
        port: the web viewer's HTTP port on 127.0.0.1 (its gRPC server takes a free one).
        browser: open the web viewer's URL in a browser when there is a display.
        timeout: seconds to wait for the web viewer to answer.

    Raises:
        KdilError: the web viewer exited or did not answer within ``timeout``.
    """
    path = check_rrd(path)
    if not web and has_display():
        return Viewer(tethered_popen([*rerun_command(), str(path)]), None)
    if not _is_free(port):
        raise KdilError(f"port {port} on {HOST} is in use; pick another with --port")
    grpc = _free_port()
    log = tempfile.TemporaryFile()
    process = tethered_popen([*rerun_command(), "--serve-web", "--bind", HOST, "--web-viewer-port", str(port),
                              "--port", str(grpc), str(path)], stdout=log, stderr=subprocess.STDOUT)
    viewer = Viewer(process, f"http://{HOST}:{port}/?url="
                             + urllib.parse.quote(f"rerun+http://{HOST}:{grpc}/proxy", safe=""))
    deadline = time.monotonic() + timeout
    with log:
        while not _answers(port):
            if process.poll() is not None or time.monotonic() > deadline:
                viewer.close()
                log.seek(0)
                lines = [ln for ln in log.read().decode(errors="replace").splitlines() if ln.strip()]
                why = lines[-1].strip() if lines else f"exit status {process.returncode}"
                raise KdilError(f"the web viewer did not start on {HOST}:{port}: {why}")
            time.sleep(0.2)
    if browser and has_display():
        webbrowser.open(viewer.url)
    return viewer


def _answers(port: int) -> bool:
    """Whether HTTP GET / on 127.0.0.1:``port`` answers 200 (no proxy in between)."""
    opener = urllib.request.build_opener(urllib.request.ProxyHandler({}))
    try:
        with opener.open(f"http://{HOST}:{port}/", timeout=1.0) as response:
            return response.status == 200
    except (urllib.error.URLError, OSError):
        return False


def _is_free(port: int) -> bool:
    """Whether ``port`` can be bound on 127.0.0.1 now (as a server does: TIME_WAIT leftovers don't count)."""
    with socket.socket() as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind((HOST, port))
        except OSError:
            return False
    return True


def _free_port() -> int:
    """A TCP port free on 127.0.0.1 right now."""
    with socket.socket() as s:
        s.bind((HOST, 0))
        return int(s.getsockname()[1])
