"""The templates shipped with the package (``kdil_studio/templates/<name>.json``, package data).

One per object of the simulated tasks (mug, coaster, tool, holder, drawer), made with the
built-in kdil-dense weights (``kdil-studio template build-shipped``). A session starts a
role's draft from one of them ("Start from shipped template" in the studio) or, for a
session migrated from version 1, its templates are seeded with them (what version 1 trained on).
"""

from __future__ import annotations

from pathlib import Path

from kdil_studio.errors import NotFoundError
from kdil_studio.template.model import KnowledgeTemplate

SHIPPED_DIR = Path(__file__).resolve().parent.parent / "templates"
"""The package's templates folder."""


def shipped_names() -> list[str]:
    """Names of the shipped templates (file stems), sorted."""
    return sorted(p.stem for p in SHIPPED_DIR.glob("*.json"))


def shipped_path(name: str) -> Path:
    """The file of shipped template ``name``.

    Raises:
        NotFoundError: no such shipped template (the message lists them).
    """
    path = SHIPPED_DIR / f"{name}.json"
    if name not in shipped_names():
        raise NotFoundError(f"no shipped template {name!r}; shipped: {', '.join(shipped_names())}")
    return path


def load_shipped(name: str) -> KnowledgeTemplate:
    """The shipped template ``name``, validated."""
    return KnowledgeTemplate.load(shipped_path(name))
