"""A session folder as the unit of work: its task, cloud, datasets, templates and which episodes train.

``sessions/<name>/`` holds ``session.json`` (:mod:`kdil_studio.session.format`), the
datasets (every ``*.zarr`` in the folder, plus any listed in the file), ``templates/``
(:mod:`kdil_studio.session.templates`), ``matches/`` (the cache of matched keypoints,
:mod:`kdil_studio.matching.dataset`), ``runs/`` and ``rollouts/``.

Which demonstrations train (:meth:`Session.training_episodes`): every episode of the
session's datasets that belongs to the task (its recorded ``objects``, when it records
them, are the task's roles), succeeded (its recorded ``success``, when recorded) and is not
held out by the session's split. The held-out ones (:meth:`Session.held_out_episodes`)
are what a run is evaluated on offline.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property
from pathlib import Path
from typing import Any

from kdil_studio.errors import InputError, NotFoundError
from kdil_studio.geometry.scene import CloudConfig
from kdil_studio.session.format import FILE_NAME
from kdil_studio.session.store import SessionStore, session_folder
from kdil_studio.session.task import EpisodeRef, Split, TaskSpec
from kdil_studio.session.templates import DIR_NAME


@dataclass(frozen=True)
class SessionEpisode:
    """One episode of a session with the metadata its dataset records."""

    ref: EpisodeRef
    meta: dict[str, Any]


class Session:
    """A read view of one session folder (changes go through :attr:`store`).

    Args:
        folder: the session folder (holding ``session.json``).
    """

    def __init__(self, folder: str | Path) -> None:
        self.folder = Path(folder)
        if not (self.folder / FILE_NAME).is_file():
            raise NotFoundError(f"no session at {self.folder} (no {FILE_NAME}); create it with "
                                f"`kdil-studio session new {self.folder.name}`")
        self.store = SessionStore(self.folder)
        self._datasets: dict[str, Any] = {}

    @staticmethod
    def open(name: str, root: str | Path = Path("sessions")) -> Session:
        """The session ``root/<name>``."""
        return Session(session_folder(name, Path(root)))

    @property
    def name(self) -> str:
        return self.folder.name

    @property
    def data(self) -> dict[str, Any]:
        return self.store.data

    @property
    def task(self) -> TaskSpec | None:
        return None if self.data["task"] is None else TaskSpec.from_dict(self.data["task"])

    def require_task(self) -> TaskSpec:
        """The session's task; InputError when it declares none."""
        task = self.task
        if task is None:
            raise InputError(f"session {self.name} declares no task: create it with `kdil-studio session new "
                             f"{self.name} --roles a,b` (or --preset), or pass --task to `kdil-studio train`")
        return task

    @property
    def cloud(self) -> CloudConfig:
        return CloudConfig.from_dict(self.data["cloud"])

    @property
    def split(self) -> Split:
        return Split.from_dict(self.data["split"])

    @property
    def templates_dir(self) -> Path:
        return self.folder / DIR_NAME

    def dataset_names(self) -> list[str]:
        """The session's datasets, relative to its folder: those listed in ``session.json`` and
        every ``*.zarr`` folder inside it, sorted, each once."""
        found = {p.name for p in self.folder.glob("*.zarr") if p.is_dir()}
        return sorted(found | set(self.data["datasets"]))

    def dataset(self, rel: str) -> Any:
        """The open (read-only) dataset ``rel`` (one of :meth:`dataset_names`)."""
        from kdil_studio.data.dataset import EpisodeDataset

        if rel not in self._datasets:
            if rel not in self.dataset_names():
                raise NotFoundError(f"dataset {rel!r} is not in session {self.name}; datasets: "
                                    + (", ".join(self.dataset_names()) or "none"))
            self._datasets[rel] = EpisodeDataset.open(self.folder / rel)
        return self._datasets[rel]

    @cached_property
    def _episodes(self) -> list[SessionEpisode]:
        out = []
        for rel in self.dataset_names():
            ds = self.dataset(rel)
            out += [SessionEpisode(EpisodeRef(rel, i), ds.episode(i).meta) for i in range(len(ds))]
        return out

    def episodes(self) -> list[SessionEpisode]:
        """Every episode of every dataset, datasets in name order."""
        return list(self._episodes)

    def task_episodes(self) -> list[SessionEpisode]:
        """The successful episodes of the task (module docstring), held out or not."""
        roles = self.require_task().role_names
        return [e for e in self._episodes
                if e.meta.get("success", True) and e.meta.get("objects", roles) == roles]

    def training_episodes(self) -> list[SessionEpisode]:
        """The episodes a run trains on (module docstring)."""
        split = self.split
        return [e for e in self.task_episodes() if not split.holds_out(e.ref, e.meta)]

    def held_out_episodes(self) -> list[SessionEpisode]:
        """The task's successful episodes the split holds out (the offline evaluation's)."""
        split = self.split
        return [e for e in self.task_episodes() if split.holds_out(e.ref, e.meta)]
