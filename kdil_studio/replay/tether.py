"""A child process that cannot outlive its parent, even a parent killed with SIGKILL.

``python -m kdil_studio.replay.tether COMMAND...`` runs ``COMMAND`` and waits on its own
standard input, a pipe whose only writer is the parent (:func:`tethered_popen`). When the
parent exits, however it exits, the kernel closes that pipe: the tether reads end of file and
stops ``COMMAND`` (SIGTERM, then SIGKILL after :data:`GRACE_S`). SIGTERM or SIGINT to the tether
stops ``COMMAND`` the same way; when ``COMMAND`` exits first, the tether exits with its status.

``prctl(PR_SET_PDEATHSIG)`` is not used: it fires when the *thread* that started the child
ends, and the studio starts the Rerun viewer from a browser's worker thread, which ends when
that browser leaves while the server lives on.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
from collections.abc import Sequence
from typing import Any

GRACE_S = 5.0
"""Seconds ``COMMAND`` has to exit after SIGTERM before it is killed."""


def tethered_popen(command: Sequence[str], **kwargs: Any) -> subprocess.Popen:
    """Start ``command`` under a tether (module docstring); the returned process is the tether.

    ``kwargs`` go to :class:`subprocess.Popen` (``stdout``, ``stderr``, ...; not ``stdin``,
    which is the tether's pipe). Terminating the returned process stops ``command``.
    """
    return subprocess.Popen([sys.executable, "-m", "kdil_studio.replay.tether", *command],
                            stdin=subprocess.PIPE, **kwargs)


def _stop(child: subprocess.Popen) -> None:
    """SIGTERM to ``child`` now, SIGKILL after :data:`GRACE_S` unless it has exited (the main
    thread reaps it; nothing here waits, so a signal handler may call this)."""
    child.terminate()
    killer = threading.Timer(GRACE_S, child.kill)
    killer.daemon = True
    killer.start()


def main(command: Sequence[str]) -> int:
    """Run ``command`` until it exits or the parent goes (stdin at end of file); its exit status."""
    child = subprocess.Popen(list(command), stdin=subprocess.DEVNULL)
    parent_gone = threading.Event()

    def watch_parent() -> None:
        while os.read(sys.stdin.fileno(), 4096):  # the parent never writes: this returns b"" when it is gone
            pass
        parent_gone.set()
        _stop(child)

    def on_signal(signum: int, frame: object) -> None:
        _stop(child)

    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)
    threading.Thread(target=watch_parent, daemon=True).start()
    code = child.wait()
    return 0 if parent_gone.is_set() else code


if __name__ == "__main__":
    if len(sys.argv) < 2:
        sys.exit("usage: python -m kdil_studio.replay.tether COMMAND...")
    sys.exit(main(sys.argv[1:]))
