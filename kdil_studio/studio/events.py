"""What the studio's model tells its views, and the events a browser sends it, as types.

:class:`Change` names what changed in a :class:`~kdil_studio.studio.model.Studio` (the
views redraw that part); :class:`Click` is a click in the 3D view, whether from a browser
or a script.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import Enum
from typing import Any


class Change(Enum):
    """What changed; :attr:`shared` ones concern every browser of the session, the others one."""

    SCENE = "scene"
    """This view's frame (a new cloud to draw)."""
    CLOUD = "cloud"
    """The session's cloud configuration (cameras): every view's cloud is rebuilt."""
    VIEW = "view"
    """This view's object, selection or colour mode."""
    SHARED_VIEW = "shared view"
    """A session view setting (point size, FPS parameters)."""
    TEMPLATE = "template"
    """A template draft (any browser's edit, an undo)."""
    MATCH = "match"
    """This view's match result (a new match, a stored one shown)."""

    @property
    def shared(self) -> bool:
        return self in (Change.CLOUD, Change.SHARED_VIEW, Change.TEMPLATE)


@dataclass(frozen=True)
class Click:
    """A click in the 3D view."""

    ray_origin: tuple[float, float, float]
    """Where the click ray starts (the browser camera), base frame, metres."""
    ray_direction: tuple[float, float, float]
    """The ray's direction (unit length from a browser; any nonzero length from a script)."""
    client: Any = None
    """The viser client that clicked, or None for a scripted click."""
