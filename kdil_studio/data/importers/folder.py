"""``folder``: RGB-D frames as most RGB-D tools write them (TUM, Redwood, Open3D).

::

    <source>/                    one episode (or a folder of such episode folders)
      rgb/<stem>.png|jpg         8-bit colour
      depth/<stem>.png|tif|npy   depth in depth_scale units per metre (16-bit PNG / TIFF, or .npy)
      calibration.yaml           optional here when --calibration names it (:mod:`.calibration`)
      timestamps.txt             optional: "<stem> <seconds>" per line

Colour and depth pair by file stem; where the stems are times in seconds and differ (TUM
writes each stream at its own times) each colour frame takes the nearest depth frame within
``--tolerance``. Timestamps: ``timestamps.txt``, else the stems when they are seconds, else
frame number / ``--fps``. One camera: the calibration's only camera, or the one ``--cameras``
names. No robot state: the frames are static (annotated and matched, not trained on).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from kdil_studio.data.episode import Episode
from kdil_studio.data.importers import ImportOptions
from kdil_studio.data.importers.calibration import load_calibration
from kdil_studio.data.importers.frames import (BATCH_FRAMES, check_same_size, check_timestamps, depth_to_mm,
                                               load_all, prefetched, read_depth_raw, read_rgb)
from kdil_studio.data.importers.writer import EpisodeSource
from kdil_studio.errors import InputError

RGB_SUFFIXES = (".png", ".jpg", ".jpeg")
DEPTH_SUFFIXES = (".png", ".tif", ".tiff", ".npy")


def plan(source: Path, options: ImportOptions) -> list[EpisodeSource]:
    """One :class:`EpisodeSource` per episode folder under ``source`` (module docstring)."""
    if (source / "rgb").is_dir():
        folders = [source]
    else:
        folders = sorted(p for p in source.iterdir() if (p / "rgb").is_dir()) if source.is_dir() else []
        if not folders:
            raise InputError(f"{source}: no rgb/ folder (a folder episode is rgb/ + depth/ + a calibration)")
    return [_plan_episode(folder, options) for folder in folders]


def _plan_episode(folder: Path, options: ImportOptions) -> EpisodeSource:
    calib_path = options.calibration or folder / "calibration.yaml"
    if not calib_path.is_file():
        raise InputError(f"{folder}: no calibration (give --calibration FILE or put calibration.yaml beside rgb/)")
    calibration = load_calibration(calib_path)
    names = list(options.cameras) or list(calibration)
    if len(names) != 1:
        raise InputError(f"{calib_path}: a folder holds one camera; the calibration has {', '.join(calibration)} "
                         "(pick one with --cameras)")
    if names[0] not in calibration:
        raise InputError(f"{calib_path}: camera {names[0]!r} has no calibration (cameras: {', '.join(calibration)})")
    calib = calibration[names[0]]
    rgb = _files(folder / "rgb", RGB_SUFFIXES)
    if not rgb:
        raise InputError(f"{folder / 'rgb'}: no .png or .jpg colour frames")
    if not (folder / "depth").is_dir():
        raise InputError(f"{folder}: missing depth (no depth/ folder beside rgb/)")
    depth = _files(folder / "depth", DEPTH_SUFFIXES)
    pairs = _pair(rgb, depth, folder, options.tolerance)
    stamps = check_timestamps(_timestamps(folder, [r for r, _ in pairs], options.fps), f"{folder}: timestamps")
    # The first frame now: sizes, the calibration and the depth unit are refused before anything is written.
    first_rgb, first_depth = _read_pair(pairs[0], calib.depth_scale)
    camera = calib.camera(size=(first_rgb.shape[1], first_rgb.shape[0]), where=str(calib_path))

    def load(progress) -> tuple[Episode, object]:
        def batches():
            for i in range(0, len(pairs), BATCH_FRAMES):
                frames = load_all(pairs[i:i + BATCH_FRAMES],
                                  lambda p: _read_pair(p, calib.depth_scale, camera.width, camera.height),
                                  lambda n, i=i: progress(i + n), workers=options.workers)
                yield {f"{camera.name}/rgb": np.stack([f[0] for f in frames]),
                       f"{camera.name}/depth": np.stack([f[1] for f in frames]),
                       "timestamp": stamps[i:i + BATCH_FRAMES]}

        rest = prefetched(batches())
        return Episode(cameras=[camera], frames=next(rest), objects=list(options.objects),
                       source={"format": "folder", "path": str(folder.resolve()),
                               "id": f"folder:{folder.resolve()}"}), rest

    return EpisodeSource(f"folder:{folder.resolve()}", len(pairs), load)


def _files(folder: Path, suffixes: tuple[str, ...]) -> dict[str, Path]:
    """Stem → file of the frames in ``folder`` with one of ``suffixes``; refuses two files of one stem."""
    out: dict[str, Path] = {}
    for p in sorted(folder.iterdir()) if folder.is_dir() else []:
        if p.suffix.lower() in suffixes:
            if p.stem in out:
                raise InputError(f"{p}: duplicate frame {p.stem!r} ({out[p.stem].name} too)")
            out[p.stem] = p
    return out


def _seconds(stem: str) -> float | None:
    try:
        return float(stem) if "." in stem else None
    except ValueError:
        return None


def _pair(rgb: dict[str, Path], depth: dict[str, Path], folder: Path, tolerance: float) -> list[tuple[Path, Path]]:
    """(colour, depth) files in frame order (module docstring)."""
    order = sorted(rgb, key=lambda s: (_seconds(s) if _seconds(s) is not None else _number(s), s))
    if all(s in depth for s in order):
        return [(rgb[s], depth[s]) for s in order]
    times = {s: _seconds(s) for s in depth}
    if any(_seconds(s) is None for s in order) or any(t is None for t in times.values()) or not depth:
        missing = next(s for s in order if s not in depth)
        raise InputError(f"{rgb[missing]}: missing depth ({folder / 'depth'} has no {missing}.png or .npy)")
    dstems = sorted(times, key=times.get)
    dt = np.array([times[s] for s in dstems])
    pairs = []
    for s in order:
        i = int(np.argmin(np.abs(dt - _seconds(s))))
        if abs(dt[i] - _seconds(s)) > tolerance:
            raise InputError(f"{rgb[s]}: missing depth (the nearest depth frame is {abs(dt[i] - _seconds(s)):.3f} s "
                             f"away, more than --tolerance {tolerance} s)")
        pairs.append((rgb[s], depth[dstems[i]]))
    return pairs


def _number(stem: str) -> float:
    try:
        return float(stem)
    except ValueError:
        return float("inf")


def _timestamps(folder: Path, rgb: list[Path], fps: float) -> np.ndarray:
    listed = folder / "timestamps.txt"
    if listed.is_file():
        table: dict[str, float] = {}
        for n, line in enumerate(listed.read_text(encoding="utf-8", errors="replace").splitlines(), 1):
            parts = line.split()
            if not parts or line.lstrip().startswith("#"):
                continue
            try:
                table[parts[0]] = float(parts[1])
            except (IndexError, ValueError):
                raise InputError(f"{listed}: line {n}: expected '<frame stem> <seconds>', got {line!r}") from None
        missing = [p.stem for p in rgb if p.stem not in table]
        if missing:
            raise InputError(f"{listed}: no timestamp for frame {missing[0]!r}")
        return np.array([table[p.stem] for p in rgb])
    seconds = [_seconds(p.stem) for p in rgb]
    if all(s is not None for s in seconds):
        return np.array(seconds)
    if not fps > 0:
        raise InputError(f"--fps must be > 0, got {fps}")
    return np.arange(len(rgb), dtype=np.float64) / fps


def _read_pair(pair: tuple[Path, Path], scale: float | None, width: int | None = None,
               height: int | None = None) -> tuple[np.ndarray, np.ndarray]:
    rgb_path, depth_path = pair
    rgb = read_rgb(rgb_path)
    depth = depth_to_mm(read_depth_raw(depth_path), scale, str(depth_path))
    check_same_size(rgb, depth, str(rgb_path), str(depth_path))
    if width is not None and rgb.shape[:2] != (height, width):
        raise InputError(f"{rgb_path}: frame is {rgb.shape[1]}x{rgb.shape[0]}, the episode's first is {width}x{height}")
    return rgb, depth
