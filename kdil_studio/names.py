"""The one rule for names that become file or folder names (roles, tasks, runs, datasets, templates)."""

from __future__ import annotations

import re
from typing import Any

from kdil_studio.errors import InputError

NAME_RE = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.-]{0,63}")
"""A role, task, run or template name: 1-64 letters, digits, ``_``, ``.``, ``-``, not starting
with a symbol (a role names its template file ``templates/<role>.json``, a template its export)."""


def check_name(value: Any, what: str) -> str:
    """``value`` if it is a valid :data:`NAME_RE` name; else InputError naming ``what``."""
    if not isinstance(value, str) or NAME_RE.fullmatch(value) is None:
        shown = repr(value) if not isinstance(value, str) or len(value) <= 40 else repr(value[:40] + "…")
        raise InputError(f"{what} {shown} must be 1-64 letters, digits, '_', '.' or '-', starting with a "
                         "letter or digit")
    return value
