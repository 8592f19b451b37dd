"""The shared writer of every importer: planned episodes → one dataset, resumable, atomic per episode.

An importer first *plans* (lists the episodes of a source and checks what is cheap to check:
files present, sizes, calibration, timestamps), then :func:`write_episodes` loads each
planned episode (decoding its frames in batches, with every check on the pixels) and appends it
with the dataset's commit protocol, one commit when its last batch is written (:mod:`kdil_studio.data.dataset`). Resuming: an episode
whose ``source.id`` the dataset already records is skipped, so a killed import run again
continues where it stopped (also after Ctrl-C, which keeps the committed episodes). Bad input: the first :class:`~kdil_studio.errors.KdilError`
takes back every episode this run appended (:meth:`EpisodeDataset.truncate`) and removes a
dataset the run created, so the dataset is as it was before the run, and the error is raised.
"""

from __future__ import annotations

import shutil
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

from kdil_studio.data.dataset import EpisodeDataset
from kdil_studio.data.episode import Episode
from kdil_studio.errors import KdilError

ProgressFn = Callable[[int, int, str], None]
"""``progress(frames_done, frames_total, description)``, called as frames are loaded and episodes committed."""


@dataclass(frozen=True)
class EpisodeSource:
    """One planned episode of a source."""

    id: str
    """Stable identity (format, path and episode), recorded as ``source.id``: what a resumed import skips."""
    frames: int
    """Frames it will have (for progress)."""
    load: Callable[[Callable[[int], None]], tuple[Episode, Iterable[dict]]] = field(repr=False)
    """Reads and checks the episode: the episode with its first frames, and the further batches of
    frames (read as they are taken); calls its argument with the frames read so far."""


@dataclass(frozen=True)
class ImportSummary:
    """What :func:`write_episodes` did."""

    dataset: str
    """The dataset folder."""
    imported: int
    """Episodes appended by this run."""
    skipped: int
    """Planned episodes the dataset already held (an earlier run's)."""
    frames: int
    """Frames appended by this run."""
    episodes: int
    """Episodes in the dataset afterwards."""


def write_episodes(sources: Sequence[EpisodeSource], path: str | Path,
                   progress: ProgressFn | None = None) -> ImportSummary:
    """Append the planned episodes to the dataset at ``path`` (created for the first one's cameras).

    Raises:
        KdilError: the first bad episode; nothing of this run is left in the dataset.
    """
    path = Path(path)
    created = not path.exists()
    dataset = None if created else EpisodeDataset.open(path, mode="a")
    before = 0 if dataset is None else len(dataset)
    done = set() if dataset is None else {
        dataset.episode(i).meta.get("source", {}).get("id") for i in range(len(dataset))}
    todo = [s for s in sources if s.id not in done]
    total = sum(s.frames for s in todo)
    finished = 0
    frames = 0
    try:
        for source in todo:
            def on_frame(n: int, desc: str = source.id) -> None:
                if progress is not None:
                    progress(finished + n, total, desc)

            episode, more = source.load(on_frame)
            if dataset is None:
                dataset = EpisodeDataset.create(path, episode.cameras)
            dataset.append(episode, more)
            finished += source.frames
            frames += dataset.episode(-1).length
            if progress is not None:
                progress(finished, total, source.id)
    except KdilError:
        if created:
            shutil.rmtree(path, ignore_errors=True)
        elif dataset is not None and len(dataset) > before:
            dataset.truncate(before)
        raise
    episodes = 0 if dataset is None else len(dataset)
    return ImportSummary(str(path), episodes - before, len(sources) - len(todo), frames, episodes)
