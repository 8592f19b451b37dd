"""The ``kdil-studio replay`` command as library functions.

``replay TARGET`` opens a recording in Rerun's viewer (:mod:`kdil_studio.replay.viewer`).
TARGET is a ``.rrd`` file or a session name:

- a session's rollout recording: episode N (default 0) of a run's
  ``sessions/<name>/rollouts/<run>/*_ep<NNN>.rrd``; the run is the one recorded last
  unless named, and among its ``<instances>_s<seed>`` groups the newest file wins;
- with ``demo``, episode N of one of the session's datasets (default its first), recorded
  on the fly (:func:`kdil_studio.replay.demo.record_demo`), its first frame matched with the
  session's templates when it has one for every role of its task, the cloud cropped to the
  session's workspace.

``save`` writes the recording to a file instead of opening a viewer.
"""

from __future__ import annotations

import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING

from kdil_studio.errors import InputError, NotFoundError
from kdil_studio.io import atomic_write_bytes
from kdil_studio.replay.viewer import check_rrd, open_viewer

if TYPE_CHECKING:
    from kdil_studio.data.dataset import EpisodeDataset


def rollout_recording(session_dir: Path, episode: int = 0, run: str | None = None) -> Path:
    """The ``.rrd`` of rollout episode ``episode`` in ``session_dir/rollouts/<run>/`` (module docstring).

    Raises:
        NotFoundError: the session has no rollout recordings, no run ``run``, or no such episode.
    """
    base = session_dir / "rollouts"
    runs = [d for d in sorted(base.iterdir()) if any(d.glob("*.rrd"))] if base.is_dir() else []
    if not runs:
        raise NotFoundError(f"session {session_dir.name} has no rollout recordings ({base}/<run>/*.rrd); "
                            "run `kdil-studio rollout` first, or pass --demo")
    if run is None:
        chosen = max(runs, key=lambda d: max(f.stat().st_mtime for f in d.glob("*.rrd")))
    else:
        chosen = base / run
        if chosen not in runs:
            raise NotFoundError(f"session {session_dir.name} has no recordings of run {run!r}; runs: "
                                + ", ".join(d.name for d in runs))
    files = sorted(chosen.glob(f"*_ep{episode:03d}.rrd"), key=lambda f: f.stat().st_mtime)
    if episode < 0 or not files:
        have = sorted({f.stem.rsplit("_ep", 1)[-1] for f in chosen.glob("*_ep*.rrd")})
        raise NotFoundError(f"run {chosen.name} has no recording of episode {episode}; episodes: {', '.join(have)}")
    return files[-1]


def session_dataset(session_dir: Path, dataset: str | None = None) -> EpisodeDataset:
    """The session's dataset ``dataset`` (a ``*.zarr`` name), or its first one, opened read-only."""
    from kdil_studio.data.dataset import EpisodeDataset

    paths = sorted(p for p in session_dir.glob("*.zarr") if p.is_dir())
    if dataset is not None:
        paths = [p for p in paths if p.name in (dataset, f"{dataset}.zarr")]
    if not paths:
        raise NotFoundError(f"session {session_dir.name} holds no dataset"
                            + (f" named {dataset!r}" if dataset else " (*.zarr)"))
    return EpisodeDataset.open(paths[0])


def demo_matcher(session_dir: Path, device: str = "cpu"):
    """``(FrameMatcher | None, workspace | None)`` of a session's demonstration recordings: the
    session's templates and cloud (None, None for a folder without ``session.json``; no matcher
    when the session declares no task or lacks a template)."""
    from kdil_studio.policy.observe import Observer, make_extractor
    from kdil_studio.replay.matches import FrameMatcher
    from kdil_studio.session.session import Session

    if not (session_dir / "session.json").is_file():
        return None, None
    sess = Session(session_dir)
    if sess.task is None or not all((sess.templates_dir / f"{r}.json").is_file() for r in sess.task.role_names):
        return None, sess.cloud.workspace
    extractor = make_extractor(sess.data["backend"], device=device, folder=sess.folder)
    observer = Observer.create(sess.task.role_names, "fine", sess.templates_dir, sess.cloud, extractor)
    return FrameMatcher(observer.matcher), sess.cloud.workspace


def replay(target: str, episode: int | None = None, demo: bool = False, web: bool = False,
           save: str | Path | None = None, run: str | None = None, dataset: str | None = None,
           image_every: int = 1, port: int = 9090, root: str | Path = Path("sessions"), device: str = "cpu",
           echo: Callable[[str], None] = print) -> Path:
    """Open (or, with ``save``, write) the recording ``target`` names; blocks while the viewer runs.

    Args:
        target: a ``.rrd`` path, a session name (folder ``root/target``) or a session folder.
        episode: rollout or dataset episode (default 0); sessions only.
        demo: record a dataset episode instead of opening a rollout recording.
        web: serve the web viewer (also used without a display).
        save: write the recording here and open no viewer.
        run: the rollout run (default: the one recorded last).
        dataset: the session's dataset for ``demo`` (default: its first).
        image_every: ``demo`` logs images every this many steps.
        port: the web viewer's port on 127.0.0.1.
        device: feature extractor device of ``demo``'s first-frame matching.
        echo: where the web viewer's URL and the written path are printed.

    Returns:
        The recording opened (for ``demo``, a temporary file removed when the viewer
        closes), or ``save``.

    Raises:
        NotFoundError: no such file, session, run, dataset or episode.
        FormatError: ``target`` is not an ``.rrd``.
        InputError: ``episode``, ``demo``, ``run`` or ``dataset`` given with a ``.rrd`` target.
    """
    path = Path(target)
    with tempfile.TemporaryDirectory(prefix="kdil-replay-") as tmp:
        if path.suffix == ".rrd" or path.is_file():
            if episode is not None or demo or run is not None or dataset is not None:
                raise InputError("--episode, --demo, --run and --dataset need a session, not a .rrd file")
            source = check_rrd(path)
        else:
            session_dir = path if path.is_dir() else Path(root) / target
            if not session_dir.is_dir():
                raise NotFoundError(f"{target} is neither a .rrd file nor a session ({session_dir} does not exist)")
            if demo:
                from kdil_studio.replay.demo import record_demo

                ds = session_dataset(session_dir, dataset)
                matcher, workspace = demo_matcher(session_dir, device)
                out = Path(save) if save is not None else Path(tmp) / f"{ds.path.stem}_ep{episode or 0:03d}.rrd"
                record_demo(ds, episode or 0, out, image_every=image_every, matcher=matcher, workspace=workspace)
                source = out
            else:
                source = rollout_recording(session_dir, episode or 0, run)
        if save is not None:
            if Path(save).resolve() != source.resolve():
                atomic_write_bytes(save, source.read_bytes())
            echo(f"wrote {save}")
            return Path(save)
        viewer = open_viewer(source, web=web, port=port)
        if viewer.url is not None:
            echo(f"web viewer: {viewer.url}  (Ctrl-C to stop)")
        viewer.wait()
        return source
