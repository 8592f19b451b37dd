"""``<folder>/session.json`` on disk: locked read-modify-write, atomic saves, and opening or creating a session.

Multi-process safety: :class:`SessionStore` takes an exclusive ``fcntl`` lock on
``.session.lock`` around each read-modify-write, re-reads the file when another process
bumped its ``revision`` and applies the change on top, then writes atomically (temp file
+ rename). Two servers (or a server and the CLI) on one session never corrupt it; the
later edit wins field by field. A version-1 file is migrated in memory and written as
version 2 by the first change.
"""

from __future__ import annotations

import contextlib
import copy
import fcntl
import os
import threading
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

from kdil_studio.errors import FormatError, InputError, NotFoundError
from kdil_studio.io import atomic_write_json
import kdil_studio.session.format as fmt
from kdil_studio.session.task import check_name

LOCK_NAME = ".session.lock"


class SessionStore:
    """``<folder>/session.json`` with locked read-modify-write and atomic saves."""

    def __init__(self, folder: Path) -> None:
        self.folder = Path(folder)
        self.path = self.folder / fmt.FILE_NAME
        self.lock_path = self.folder / LOCK_NAME
        self._thread_lock = threading.RLock()
        self.data: dict[str, Any] = fmt.load_session(self.path)
        self._remove_stale_temps()

    def _remove_stale_temps(self) -> None:
        """Delete the temp files of writes that were killed before their rename
        (``.session.json.*.tmp``); under the lock, so no live writer's temp file goes."""
        if not any(self.folder.glob(f".{fmt.FILE_NAME}.*.tmp")):
            return
        with file_lock(self.lock_path):
            for tmp in self.folder.glob(f".{fmt.FILE_NAME}.*.tmp"):
                tmp.unlink(missing_ok=True)

    @staticmethod
    def create(folder: Path, data: dict[str, Any]) -> SessionStore:
        """Write a new session (refuses to overwrite one) and open it."""
        folder = Path(folder)
        made = not folder.exists()
        had_lock = (folder / LOCK_NAME).exists()
        try:
            folder.mkdir(parents=True, exist_ok=True)
        except OSError as exc:  # e.g. --root names a file
            raise InputError(f"cannot create the session folder {folder}: {exc.strerror or exc}") from None
        try:
            with file_lock(folder / LOCK_NAME):
                if not (folder / fmt.FILE_NAME).exists():
                    atomic_write_json(folder / fmt.FILE_NAME, fmt.validate(data))
        except BaseException:  # a full disk, a refused write: leave no half-made session
            if not had_lock:
                (folder / LOCK_NAME).unlink(missing_ok=True)
            if made:
                with contextlib.suppress(OSError):
                    folder.rmdir()
            raise
        return SessionStore(folder)

    def update(self, change: Callable[[dict[str, Any]], Any]) -> Any:
        """Apply ``change(data)`` (mutating it) under the lock, bump ``revision``, save; returns its result."""
        with self._thread_lock, file_lock(self.lock_path):
            disk = fmt.load_session(self.path)
            if disk["revision"] != self.data["revision"]:
                self.data = disk  # another process wrote: apply our change on top of theirs
            work = copy.deepcopy(self.data)
            result = change(work)
            work["revision"] = max(disk["revision"], self.data["revision"]) + 1
            work = fmt.validate(work)
            atomic_write_json(self.path, work)
            self.data = work
            return result

    def refresh(self) -> bool:
        """Re-read the file if another process changed it; True when it did."""
        with self._thread_lock:
            try:
                disk = fmt.load_session(self.path)
            except (FormatError, NotFoundError):
                return False
            if disk["revision"] != self.data["revision"]:
                self.data = disk
                return True
            return False


@contextmanager
def file_lock(path: Path) -> Iterator[None]:
    """An exclusive ``fcntl`` lock on ``path`` (created) for the block."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX)
        yield
    finally:
        fcntl.flock(fd, fcntl.LOCK_UN)
        os.close(fd)


def session_folder(name: str, root: Path) -> Path:
    """``root/<name>``; refuses names that are not a plain folder name (:data:`~kdil_studio.session.task.NAME_RE`)."""
    check_name(name, "session name")
    return Path(root) / name


def open_or_create(name: str, root: Path, backend: dict[str, Any] | None = None, **fields: Any) -> SessionStore:
    """Open ``root/<name>/session.json``, or create it listing every ``*.zarr`` in the folder.

    ``fields`` (``task``, ``cloud``, ``split``: :func:`~kdil_studio.session.format.new_session`'s)
    apply to a new session only.
    """
    folder = session_folder(name, root)
    if (folder / fmt.FILE_NAME).exists():
        return SessionStore(folder)
    datasets = sorted(p.name for p in folder.glob("*.zarr") if p.is_dir()) if folder.is_dir() else []
    return SessionStore.create(folder, fmt.new_session(name, datasets, backend=backend, **fields))
