"""The error family of kdil-studio.

Every error a user can cause (bad input, a wrong file, a missing weight) is a
:class:`KdilError` with a one-line message that says what to do; the CLI prints
``error: <message>`` and exits with status 2. Anything else is a bug.
"""

from __future__ import annotations


class KdilError(Exception):
    """Base class: a user-facing error with a one-line, actionable message."""


class InputError(KdilError):
    """An argument or array has the wrong value, shape or dtype."""


class FormatError(KdilError):
    """A file (template, session, dataset) is malformed; the message names the field."""


class BackendMismatchError(KdilError):
    """A template was made with a different feature backend than the cloud it meets."""


class NotFoundError(KdilError):
    """A file, dataset, episode, instance or weight that was asked for does not exist."""


def first_line(exc: BaseException) -> str:
    """The first line of ``exc``'s message (its type name when the message is empty), to quote
    a library's multi-line error inside a one-line :class:`KdilError` message."""
    return (str(exc).splitlines() or [type(exc).__name__])[0]


_OS_HINTS = {"ENOSPC": "free some disk space", "EDQUOT": "free some disk space", "EFBIG": "the file size limit "
             "(ulimit -f) is too small", "EROFS": "the file system is read-only", "EACCES": "check the permissions",
             "EPERM": "check the permissions"}


def os_error_message(exc: OSError) -> str:
    """A one-line message for an operating-system error (full disk, no permission, file too big)
    that reached the command line: the file, the system's words and what to do."""
    import errno

    where = f"{exc.filename}: " if exc.filename else ""
    what = exc.strerror or first_line(exc)
    hint = _OS_HINTS.get(errno.errorcode.get(exc.errno or -1, ""))
    return f"{where}{what}" + (f" ({hint})" if hint else "")
