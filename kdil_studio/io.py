"""Atomic file writes: a temp file in the same folder, fsync, then rename.

A crash or kill at any moment leaves either the old file or the new one, never half.
"""

from __future__ import annotations

import functools
import json
import os
import stat
import tempfile
from pathlib import Path
from typing import Any

from kdil_studio.errors import FormatError, NotFoundError, first_line


@functools.cache
def new_file_mode() -> int:
    """The permission bits ``open()`` gives a new file: 0o666 less the umask (read once)."""
    umask = os.umask(0o022)  # reading the umask means setting it; put it straight back
    os.umask(umask)
    return 0o666 & ~umask


def atomic_write_bytes(path: str | Path, data: bytes) -> None:
    """Write ``data`` to ``path`` atomically (parent folders are created).

    The file gets the mode of the file it replaces, or that of a newly created file
    (not the 0o600 of the temp file it is written as). A write that fails (a full disk, no
    permission, the file size limit) leaves neither its temp file nor the folders it made.
    """
    path = Path(path)
    made = [p for p in (path.parent, *path.parent.parents) if not p.exists()]
    path.parent.mkdir(parents=True, exist_ok=True)
    try:
        _write_replace(path, data)
    except BaseException:
        for folder in made:  # deepest first: a failed write leaves no folders behind either
            try:
                folder.rmdir()
            except OSError:
                break
        raise


def _write_replace(path: Path, data: bytes) -> None:
    """The temp file + fsync + rename of :func:`atomic_write_bytes` (the temp file goes on failure)."""
    try:
        mode = path.stat().st_mode & 0o777
    except FileNotFoundError:
        mode = new_file_mode()
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        os.fchmod(fd, mode)
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def atomic_write_text(path: str | Path, text: str) -> None:
    """Write UTF-8 ``text`` to ``path`` atomically."""
    atomic_write_bytes(path, text.encode("utf-8"))


def atomic_write_json(path: str | Path, obj: object) -> None:
    """Write ``obj`` as indented JSON to ``path`` atomically."""
    atomic_write_text(path, json.dumps(obj, indent=2) + "\n")


MAX_JSON_BYTES = 512 * 1024 * 1024
"""Largest JSON file read (a session of 64 templates x 64 keypoints x 4096 features is ~200 MB)."""


def read_json(path: str | Path, what: str, max_bytes: int = MAX_JSON_BYTES) -> Any:
    """The parsed JSON file at ``path``; ``what`` names it in errors ("template file").

    Only a regular file is read (a FIFO, a device such as ``/dev/zero`` or a socket is refused
    before it is opened), at most ``max_bytes`` of it.

    Raises:
        NotFoundError: the file does not exist.
        FormatError: it is not a regular file, too big, unreadable, not UTF-8 text, not valid
            JSON (with line and column), nested too deeply or holding a number too long to read.
    """
    path = Path(path)
    try:
        info = path.stat()
        if stat.S_ISDIR(info.st_mode):
            raise FormatError(f"{path} is a folder; a {what} is a JSON file")
        if not stat.S_ISREG(info.st_mode):
            raise FormatError(f"{path} is not a regular file; a {what} is a JSON file")
        if info.st_size > max_bytes:
            raise FormatError(f"{path}: {info.st_size} bytes; a {what} has at most {max_bytes}")
        with open(path, "rb") as f:
            raw = f.read(max_bytes + 1)
    except FileNotFoundError:
        raise NotFoundError(f"{what} {path} does not exist") from None
    except OSError as exc:
        raise FormatError(f"cannot read {what} {path}: {exc.strerror or exc}") from None
    if len(raw) > max_bytes:
        raise FormatError(f"{path}: more than {max_bytes} bytes; a {what} has at most that")
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError:
        raise FormatError(f"{path}: not a UTF-8 text file; a {what} is a JSON file") from None
    try:
        return json.loads(text)
    except json.JSONDecodeError as e:
        raise FormatError(f"{path}: not valid JSON: {e.msg} at line {e.lineno} column {e.colno}") from None
    except RecursionError:
        raise FormatError(f"{path}: not a {what}: lists or objects nested too deeply") from None
    except ValueError as e:  # an integer of more than sys.get_int_max_str_digits() digits
        raise FormatError(f"{path}: not a {what}: {first_line(e)}") from None
