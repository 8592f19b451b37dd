"""What ``serve`` checks before it serves: a session the Scene tab cannot show is refused
with the reason, instead of a server with an empty Scene tab and nothing said."""

from __future__ import annotations

from typing import Any


def check_servable(studio: Any) -> None:
    """Open every dataset of ``studio`` (a :class:`~kdil_studio.studio.model.Studio`), load its
    feature backend (weights present and loadable) and build the current frame's scene (the
    episode and frame exist, the session's cameras are the dataset's).

    Raises:
        KdilError: the first of these that fails, with the library's one-line message.
    """
    for rel in studio.datasets():
        studio.dataset(rel)
    studio.extractor  # noqa: B018  (loading the backend is the check)
    if studio.key is not None:
        studio.scene()
