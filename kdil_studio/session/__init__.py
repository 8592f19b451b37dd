"""The session: a folder that owns a task, its datasets, its templates and its runs."""

from kdil_studio.session.session import Session, SessionEpisode
from kdil_studio.session.store import SessionStore, open_or_create, session_folder
from kdil_studio.session.task import EpisodeRef, Role, Split, TaskSpec

__all__ = ["EpisodeRef", "Role", "Session", "SessionEpisode", "SessionStore", "Split", "TaskSpec", "open_or_create",
           "session_folder"]
