"""``kdil-studio dataset verify PATH``: every chunk of a dataset present and decodable, the counts consistent.

What :func:`verify_dataset` checks, and reports as one line each (the first few of a kind):

- the store opens (root attributes, schema version, the episode record, the cameras);
- ``meta/episode_ends`` equals the cumulative episode lengths of the record;
- every ``data/<key>`` covers the committed frames, and every chunk of those frames exists
  (a missing chunk would read as zeros in zarr; :class:`~kdil_studio.data.dataset.StrictStore`
  refuses it) and decodes (all keys, or the non-image keys only with ``images=False``: training's
  quick check, which still requires every image chunk to exist);
- ``timestamp``, where recorded, increases strictly within each episode;
- the arrays the layout requires are there with their shapes (:func:`_layout_problems`).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from kdil_studio.data.dataset import EpisodeDataset, image_kind
from kdil_studio.errors import FormatError, KdilError, first_line

MAX_LISTED = 5
"""Problems of one array listed before the rest are counted."""


@dataclass(frozen=True)
class VerifyReport:
    """What :func:`verify_dataset` found."""

    path: str
    """The dataset folder."""
    episodes: int
    """Committed episodes (0 when the store does not open)."""
    frames: int
    """Committed frames."""
    chunks: int
    """Chunks checked."""
    problems: tuple[str, ...]
    """One line per problem found; empty: the dataset is intact."""

    @property
    def ok(self) -> bool:
        return not self.problems

    def summary(self) -> str:
        """One line: the first problem, naming the dataset, and how many there are."""
        first = self.problems[0] if self.problems[0].startswith(self.path) else f"{self.path}: {self.problems[0]}"
        return f"{first} ({len(self.problems)} problem{'s' if len(self.problems) > 1 else ''})"


def verify_dataset(path: str | Path, images: bool = True,
                   progress: Callable[[int, int], None] | None = None) -> VerifyReport:
    """Check the dataset at ``path`` (module docstring); ``progress(done, total)`` per array."""
    path = Path(path)
    try:
        dataset = EpisodeDataset.open(path)
    except KdilError as exc:
        return VerifyReport(str(path), 0, 0, 0, (str(exc),))
    problems: list[str] = _layout_problems(dataset)
    chunks = 0
    keys = dataset.keys
    for n, key in enumerate(keys):
        array = dataset._array(key)
        frames = dataset.num_frames
        step = array.chunks[0]
        grid_rest = [range(-(-s // c)) for s, c in zip(array.shape[1:], array.chunks[1:])]
        decode = images or image_kind(key) is None
        missing: list[int] = []
        broken: list[str] = []
        for first in range(0, frames, step):
            for rest in np.ndindex(*[len(r) for r in grid_rest]) if grid_rest else [()]:
                coords = (first // step, *rest)
                chunks += 1
                chunk_key = f"data/{key}/{array.metadata.encode_chunk_key(coords)}"
                if not (path / chunk_key).is_file():
                    missing.append(first)
                    continue
                if decode:
                    sel = tuple([slice(first, min(first + step, frames))]
                                + [slice(i * c, (i + 1) * c) for i, c in zip(rest, array.chunks[1:])])
                    try:
                        array[sel]
                    except (FormatError, ValueError, RuntimeError, TypeError, OSError, KeyError) as exc:
                        broken.append(f"{chunk_key} ({first_line(exc)})")
        problems += _summarise(f"data/{key}: chunk missing for frames", [f"{f}-{min(f + step, frames) - 1}"
                                                                           for f in missing])
        problems += _summarise(f"data/{key}: chunk does not decode:", broken)
        if key == "timestamp" and not broken and not missing:
            for i in range(len(dataset)):
                if np.any(np.diff(dataset.episode(i).array("timestamp")) <= 0):
                    problems.append(f"data/timestamp: episode {i} is not strictly increasing")
        if progress is not None:
            progress(n + 1, len(keys))
    return VerifyReport(str(path), len(dataset), dataset.num_frames, chunks, tuple(problems))


def _layout_problems(dataset: EpisodeDataset) -> list[str]:
    """Arrays the layout requires that are missing or have the wrong shape.

    ``state`` and ``action`` are optional (static frames to annotate) but go together, with
    one width; a rig camera may record no images (a dataset generated without rendering,
    for oracle training) but one that records ``<cam>/rgb`` (N, H, W, 3) also records
    ``<cam>/depth`` (N, H, W), and the other way round, at the camera's size."""
    arrays = {key: dataset._array(key).shape for key in dataset.keys}
    out = []
    robot = [key for key in ("state", "action") if key in arrays]
    if len(robot) == 1:
        other = "action" if robot == ["state"] else "state"
        out.append(f"data/{other}: missing (the dataset records data/{robot[0]}; the two go together)")
    elif robot and arrays["state"][1:] != arrays["action"][1:]:
        out.append(f"data/state and data/action differ in width ({arrays['state'][1:]} vs {arrays['action'][1:]})")
    for cam in dataset.cameras:
        images = {"rgb": (cam.height, cam.width, 3), "depth": (cam.height, cam.width)}
        recorded = [kind for kind in images if f"{cam.name}/{kind}" in arrays]
        for kind, shape in images.items():
            key = f"{cam.name}/{kind}"
            if key not in arrays:
                if recorded:
                    out.append(f"data/{key}: missing (camera {cam.name} records {recorded[0]})")
            elif arrays[key][1:] != shape:
                out.append(f"data/{key}: frames of shape {arrays[key][1:]}, the camera's are {shape}")
    return out


def _summarise(what: str, items: list[str]) -> list[str]:
    """One line per item, the first :data:`MAX_LISTED`, then a count of the rest."""
    out = [f"{what} {item}" for item in items[:MAX_LISTED]]
    if len(items) > MAX_LISTED:
        out.append(f"{what} ... and {len(items) - MAX_LISTED} more")
    return out


def require_intact(path: str | Path, images: bool = False) -> None:
    """Raise :class:`FormatError` with the first problem (and their count) unless the dataset verifies."""
    report = verify_dataset(path, images=images)
    if not report.ok:
        raise FormatError(f"{report.summary()}; run `kdil-studio dataset verify {path}`")
