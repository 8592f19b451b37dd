"""Importers: recordings from other tools → the dataset format (:mod:`kdil_studio.data.dataset`).

One module per format, each with ``plan(source, options) -> list[EpisodeSource]``
(:mod:`~kdil_studio.data.importers.writer`), and one writer for all of them:

- ``folder`` (:mod:`.folder`): ``rgb/`` + ``depth/`` images and a calibration YAML (TUM / Redwood style);
- ``knowledgeil`` (:mod:`.knowledgeil`): the paper's real-robot layout (RH20T style);
- ``rosbag`` (:mod:`.rosbag`): ROS 1 and ROS 2 bags through the ``rosbags`` package;
- ``lerobot`` (:mod:`.lerobot`): LeRobot v3 datasets (parquet + videos) through pyarrow and PyAV.

Nothing downstream knows where a frame came from: an imported episode is an
:class:`~kdil_studio.data.episode.Episode` like a simulated one, with the simulator's fields
left out, its own cameras, ``timestamp`` per frame, and ``state``/``action`` when the source
records the robot.
"""

from __future__ import annotations

import importlib
from dataclasses import dataclass
from pathlib import Path

from kdil_studio.data.importers.writer import EpisodeSource
from kdil_studio.errors import InputError

FORMATS = ("lerobot", "knowledgeil", "rosbag", "folder")
"""Formats ``kdil-studio import`` reads."""


@dataclass(frozen=True)
class ImportOptions:
    """What a user says about a source beyond its path (the ``kdil-studio import`` flags)."""

    calibration: Path | None = None
    """The calibration YAML (:mod:`.calibration`): intrinsics, T_base_cam, depth scale per camera."""
    cameras: tuple[str, ...] = ()
    """Cameras to import (default: every camera of the source)."""
    objects: tuple[str, ...] = ()
    """Object role names recorded as every episode's ``objects`` (the session task's roles)."""
    quat: str | None = None
    """Quaternion order of recorded poses, "xyzw" or "wxyz" (None: the format's default)."""
    mapping: Path | None = None
    """The mapping YAML of ``lerobot`` and ``rosbag`` sources (which keys / topics are what)."""
    tolerance: float = 0.02
    """Largest gap, seconds, between associated messages of different streams (rosbag, folder)."""
    fps: float = 30.0
    """Frame rate assumed for timestamps of a folder whose files are numbered, frames per second."""
    gripper_scale: float | None = None
    """Metres of gripper width per recorded unit (None: the format's default)."""
    workers: int = 2
    """Decoding threads."""

    def __post_init__(self) -> None:
        if self.quat not in (None, "xyzw", "wxyz"):
            raise InputError(f"--quat must be xyzw or wxyz, got {self.quat!r}")
        for name, value, ok in (("--tolerance", self.tolerance, self.tolerance >= 0), ("--fps", self.fps, self.fps > 0),
                                ("workers", self.workers, self.workers >= 1)):
            if not ok or value != value:
                raise InputError(f"{name} must be {'>= 0' if name == '--tolerance' else '> 0'}, got {value}")
        if self.gripper_scale is not None and not abs(self.gripper_scale) < float("inf"):
            raise InputError(f"--gripper-scale must be a finite number, got {self.gripper_scale}")


def plan_import(fmt: str, source: str | Path, options: ImportOptions) -> list[EpisodeSource]:
    """The episodes ``source`` holds in format ``fmt`` (checked as far as is cheap; nothing is written).

    Raises:
        InputError: an unknown format, a missing source, or bad input the plan can see.
    """
    if fmt not in FORMATS:
        raise InputError(f"unknown format {fmt!r}; formats: {', '.join(FORMATS)}")
    source = Path(source)
    if not source.exists():
        raise InputError(f"{source} does not exist")
    module = importlib.import_module(f"kdil_studio.data.importers.{fmt}")
    try:
        episodes = module.plan(source, options)
    except ModuleNotFoundError as exc:  # the [import] extra: av, pyarrow, rosbags
        raise InputError(f"the {fmt} importer needs the Python package {exc.name!r}: "
                         "pip install 'kdil-studio[import]'") from None
    if not episodes:
        raise InputError(f"{source}: no {fmt} episodes found")
    return episodes
