"""Feature backends by name: what ``--features NAME`` resolves to in the CLI, the UI and templates.

A template records ``FeatureBackend.name``, which is a registry name, so the extractor
that made a template can be rebuilt from it. Backends are imported only when asked
for, so an optional dependency (transformers for dinov2) is needed only by its user.
"""

from __future__ import annotations

import importlib
from pathlib import Path

from kdil_studio.errors import InputError
from kdil_studio.features.base import FeatureExtractor

DEFAULT = "kdil-dense"
"""The backend used when none is named (built in, runs offline)."""
_MODULES = {"dinov2": "kdil_studio.features.dinov2", "kdil-dense": "kdil_studio.features.dense"}
"""Registry name -> module with ``load(device, weights) -> FeatureExtractor``."""


def available() -> list[str]:
    """The registered backend names, sorted (whether or not their weights are present)."""
    return sorted(_MODULES)


def get_extractor(name: str = DEFAULT, device: str = "cpu", weights: Path | None = None) -> FeatureExtractor:
    """The extractor ``name`` on ``device``, from ``weights`` or the backend's default location.

    Raises InputError for an unknown name (listing the known ones), NotFoundError
    when the backend's weights or optional dependency are missing.
    """
    if name not in _MODULES:
        raise InputError(f"unknown feature backend {name!r}; known: {', '.join(available())}")
    return importlib.import_module(_MODULES[name]).load(device=device, weights=weights)
