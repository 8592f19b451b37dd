"""The episode dataset: a zarr 3 store in the Diffusion Policy replay-buffer convention.

Layout (``<path>`` is a directory, zarr format 3, local store)::

    <path>/
      zarr.json                 root attributes:
                                  kdil_dataset: {"schema_version": 1}
                                  cameras: [Camera.to_dict(), ...]  (shared by all episodes)
      data/<key>                one array per frame key, episodes concatenated on axis 0
        state                   (N, 10) float32   EE position (m) + 6D rotation + gripper (m)
        action                  (N, 10) float32   target state, same layout
        object_pose             (N, n_objects, 4, 4) float32, base frame
        keypoints_gt            (N, n_keypoints, 3) float32, base frame
        <cam>/rgb               (N, H, W, 3) uint8,  chunks (1, H, W, 3)
        <cam>/depth             (N, H, W) uint16 mm (0 = invalid), chunks (1, H, W)
        <cam>/segmentation      (N, H, W) int16 object index (-1 = none), chunks (1, H, W)
      meta/episode_ends         (E,) int64 cumulative frame ends: episode i spans
                                data[ends[i-1]:ends[i]], episode 0 data[0:ends[0]]
      meta/zarr.json            attribute "episodes": one JSON object per episode, in order:
                                  task, instance, seed, success, objects, keypoint_names,
                                  params, length

N is the total number of committed frames. Every array is Blosc(zstd, level 3,
bitshuffle) compressed; non-image arrays are chunked 256 frames along time. The frame
keys are fixed by the first episode; every later episode must have the same keys,
trailing shapes and dtypes (rgb uint8, depth uint16, segmentation int16, others float32)
and the same cameras.

Commit protocol (atomic append, one writer at a time): :meth:`EpisodeDataset.append`
validates the episode, then (1) grows each ``data/<key>`` and writes the new frames,
(2) grows ``meta/episode_ends`` and writes the new end, and (3) commits by rewriting the
``episodes`` attribute of ``meta`` — a single ``meta/zarr.json`` key. zarr's
``LocalStore`` writes every key to a temporary file and renames it over the old one
(``zarr/storage/_local.py``, ``_atomic_write``), so step 3 is atomic: a killed writer
leaves either the old record or the new one. The record is the source of truth:
readers use only its episodes (``data`` and ``meta/episode_ends`` may run longer after a
crash, and are ignored beyond it), and opening with ``mode="a"`` truncates every array to
the record. Atomicity is against process crashes and kills; durability across power
loss is not promised (zarr does not fsync).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any, Literal

import numpy as np
import zarr
from zarr.codecs import BloscCodec

from kdil_studio.data.episode import Episode
from kdil_studio.errors import FormatError, InputError, NotFoundError
from kdil_studio.geometry.camera import Camera

SCHEMA_VERSION = 1
"""Version of the layout above, stored in the root attribute ``kdil_dataset``."""

_TIME_CHUNK = 256
"""Frames per chunk of the non-image arrays."""

_IMAGE_DTYPES = {"rgb": np.dtype(np.uint8), "depth": np.dtype(np.uint16), "segmentation": np.dtype(np.int16)}
"""dtype of each per-camera image key ``<cam>/<kind>``."""

_REQUIRED_KEYS = ("state", "action")
"""Frame keys every episode must have."""

_META_FIELDS = ("task", "instance", "seed", "success", "objects", "keypoint_names", "params")
"""Episode fields stored in the per-episode JSON record."""


def _compressor() -> BloscCodec:
    return BloscCodec(cname="zstd", clevel=3, shuffle="bitshuffle")


class EpisodeView:
    """Lazy access to one committed episode; arrays are read from the store on demand."""

    def __init__(self, dataset: EpisodeDataset, index: int, start: int, meta: dict[str, Any]) -> None:
        self._dataset = dataset
        self.index = index
        """Position of the episode in the dataset."""
        self.start = start
        """First frame of the episode in the concatenated ``data`` arrays."""
        self.length = int(meta["length"])
        """Number of frames T."""
        self._meta = meta

    @property
    def meta(self) -> dict[str, Any]:
        """task, instance, seed, success, objects, keypoint_names, params, length (a copy)."""
        return json.loads(json.dumps(self._meta))

    def array(self, key: str) -> np.ndarray:
        """(T, ...) the episode's frames of ``key``; reads only the chunks of this episode."""
        return self._dataset._array(key)[self.start : self.start + self.length]

    def frame(self, t: int) -> dict[str, np.ndarray]:
        """Every key's value at step ``t`` (negative counts from the end), e.g. ``state`` (10,) float32."""
        if not -self.length <= t < self.length:
            raise NotFoundError(f"frame {t} does not exist (episode {self.index} has {self.length} frames)")
        row = self.start + t % self.length
        return {key: self._dataset._array(key)[row] for key in self._dataset.keys}


class EpisodeDataset:
    """A zarr episode store (layout and commit protocol in the module docstring).

    Make one with :meth:`create` or :meth:`open`; do not call the constructor.
    """

    def __init__(self, root: zarr.Group, path: Path, mode: Literal["r", "a"]) -> None:
        self._root = root
        self.path = path
        """The store directory."""
        self.mode = mode
        """"r" (read-only) or "a" (append)."""
        attrs = root.attrs.asdict()
        try:
            self._cameras = [Camera.from_dict(c) for c in attrs["cameras"]]
        except (KeyError, TypeError) as exc:
            raise FormatError(f"{path}: root attribute 'cameras' is missing or not a list") from exc
        self._episodes = self._read_record()
        self._ends = np.cumsum([int(e["length"]) for e in self._episodes], dtype=np.int64)
        self._arrays = {
            name: member
            for name, member in root["data"].members(max_depth=None)
            if isinstance(member, zarr.Array)
        }

    def _read_record(self) -> list[dict[str, Any]]:
        episodes = self._root["meta"].attrs.get("episodes")
        if not isinstance(episodes, list) or not all(
            isinstance(e, dict) and isinstance(e.get("length"), int) and e["length"] > 0 for e in episodes
        ):
            raise FormatError(f"{self.path}: meta attribute 'episodes' must be a list of records with a length > 0")
        return episodes

    @staticmethod
    def create(path: str | Path, cameras: list[Camera]) -> EpisodeDataset:
        """Create an empty dataset at ``path`` for ``cameras``; opened in append mode.

        Raises:
            InputError: ``path`` exists, or the cameras are empty or share a name.
        """
        path = Path(path)
        if path.exists():
            raise InputError(f"{path} already exists; open it with EpisodeDataset.open(path, mode='a') or pick a new path")
        names = [c.name for c in cameras]
        if not names or len(set(names)) != len(names):
            raise InputError(f"a dataset needs at least one camera and unique camera names, got {names}")
        root = zarr.open_group(path, mode="w-", zarr_format=3)
        root.create_group("data")
        meta = root.create_group("meta", attributes={"episodes": []})
        meta.create_array("episode_ends", shape=(0,), chunks=(4096,), dtype=np.int64, compressors=_compressor())
        root.attrs.update({"kdil_dataset": {"schema_version": SCHEMA_VERSION}, "cameras": [c.to_dict() for c in cameras]})
        return EpisodeDataset(root, path, "a")

    @staticmethod
    def open(path: str | Path, mode: Literal["r", "a"] = "r") -> EpisodeDataset:
        """Open an existing dataset; ``mode="a"`` first drops frames no commit covers.

        Raises:
            NotFoundError: nothing at ``path``.
            FormatError: ``path`` is not a kdil-studio dataset (or a newer schema).
            InputError: ``mode`` is not "r" or "a".
        """
        path = Path(path)
        if mode not in ("r", "a"):
            raise InputError(f"mode must be 'r' or 'a', got {mode!r}")
        if not path.exists():
            raise NotFoundError(f"dataset {path} does not exist")
        try:
            root = zarr.open_group(path, mode="r" if mode == "r" else "r+", zarr_format=3)
        except (zarr.errors.GroupNotFoundError, zarr.errors.NodeTypeValidationError, ValueError) as exc:
            raise FormatError(f"{path} is not a kdil-studio dataset (no zarr 3 group there)") from exc
        info = root.attrs.get("kdil_dataset")
        if not isinstance(info, dict) or "data" not in root or "meta" not in root:
            raise FormatError(f"{path} is not a kdil-studio dataset (root attribute 'kdil_dataset' or data/meta missing)")
        if info.get("schema_version") != SCHEMA_VERSION:
            raise FormatError(f"{path}: schema_version {info.get('schema_version')!r} is not supported (need {SCHEMA_VERSION})")
        dataset = EpisodeDataset(root, path, mode)
        dataset._check_ends()
        if mode == "a":
            dataset._truncate_to_record()
        return dataset

    def _check_ends(self) -> None:
        ends = self._root["meta/episode_ends"]
        n = len(self._episodes)
        if ends.shape[0] < n or not np.array_equal(ends[:n], self._ends):
            raise FormatError(f"{self.path}: meta/episode_ends disagrees with the episode lengths in meta")
        short = [k for k, a in self._arrays.items() if a.shape[0] < self.num_frames]
        if short:
            raise FormatError(f"{self.path}: data arrays {short} are shorter than the committed {self.num_frames} frames")

    def _truncate_to_record(self) -> None:
        """Drop what a killed writer left beyond the commit record (idempotent)."""
        if not self._episodes:
            for name in list(self._root["data"].keys()):
                del self._root["data"][name]
            self._arrays = {}
        for array in self._arrays.values():
            if array.shape[0] != self.num_frames:
                array.resize((self.num_frames, *array.shape[1:]))
        ends = self._root["meta/episode_ends"]
        if ends.shape[0] != len(self._episodes):
            ends.resize((len(self._episodes),))

    @property
    def cameras(self) -> list[Camera]:
        """The cameras of every episode, in frame-key order."""
        return list(self._cameras)

    @property
    def keys(self) -> list[str]:
        """Sorted frame keys, e.g. ``["action", "front/depth", ...]``; empty before the first episode."""
        return sorted(self._arrays)

    @property
    def num_frames(self) -> int:
        """Total committed frames over all episodes."""
        return int(self._ends[-1]) if len(self._ends) else 0

    def __len__(self) -> int:
        return len(self._episodes)

    def episode(self, i: int) -> EpisodeView:
        """Episode ``i`` (negative counts from the end)."""
        n = len(self._episodes)
        if not -n <= i < n:
            raise NotFoundError(f"episode {i} does not exist (dataset {self.path} has {n})")
        i %= n
        start = int(self._ends[i - 1]) if i else 0
        return EpisodeView(self, i, start, self._episodes[i])

    def _array(self, key: str) -> zarr.Array:
        if key not in self._arrays:
            raise NotFoundError(f"key {key!r} is not in dataset {self.path}; keys: {self.keys}")
        return self._arrays[key]

    def append(self, episode: Episode) -> None:
        """Append ``episode`` atomically (see the commit protocol in the module docstring).

        Raises:
            InputError: the dataset is read-only, or the episode's cameras, keys, shapes,
                dtypes or metadata do not fit the dataset.
        """
        if self.mode != "a":
            raise InputError(f"dataset {self.path} is open read-only; open it with mode='a' to append")
        frames = self._validate(episode)
        record = {field: getattr(episode, field) for field in _META_FIELDS}
        record["length"] = episode.length
        try:
            record = json.loads(json.dumps(record))
        except (TypeError, ValueError) as exc:
            raise InputError(f"episode metadata is not JSON-serialisable: {exc}") from exc
        start, end = self.num_frames, self.num_frames + episode.length
        data = self._root["data"]
        for key, value in frames.items():
            if key not in self._arrays:
                chunks = (1, *value.shape[1:]) if _image_kind(key) else (_TIME_CHUNK, *value.shape[1:])
                self._arrays[key] = data.create_array(
                    key, shape=(0, *value.shape[1:]), chunks=chunks, dtype=value.dtype, compressors=_compressor()
                )
            array = self._arrays[key]
            array.resize((end, *value.shape[1:]))
            array[start:end] = value
        ends = self._root["meta/episode_ends"]
        ends.resize((len(self._episodes) + 1,))
        ends[len(self._episodes)] = end
        self._root["meta"].attrs["episodes"] = [*self._episodes, record]
        self._episodes = [*self._episodes, record]
        self._ends = np.append(self._ends, np.int64(end))

    def _validate(self, episode: Episode) -> dict[str, np.ndarray]:
        """The episode's frames as arrays, after checking they fit the dataset."""
        mine = [c.to_dict() for c in self._cameras]
        theirs = [c.to_dict() for c in episode.cameras]
        if mine != theirs:
            raise InputError(
                f"episode cameras {[c['name'] for c in theirs]} differ from the dataset's "
                f"{[c['name'] for c in mine]} (names, intrinsics or extrinsics); use one dataset per camera rig"
            )
        frames = {key: np.asarray(value) for key, value in episode.frames.items()}
        missing = [k for k in _REQUIRED_KEYS if k not in frames]
        if missing:
            raise InputError(f"episode frames lack the keys {missing}")
        length = frames["state"].shape[0] if frames["state"].ndim else 0
        if length == 0:
            raise InputError("episode has no frames")
        sizes = {c.name: (c.height, c.width) for c in self._cameras}
        for key, value in frames.items():
            kind = _image_kind(key)
            if kind is not None:
                cam = key.split("/")[0]
                if cam not in sizes:
                    raise InputError(f"frame key {key!r} names no dataset camera; cameras: {list(sizes)}")
                shape = (*sizes[cam], 3) if kind == "rgb" else sizes[cam]
                if value.shape[1:] != shape:
                    raise InputError(f"{key} must be (T, {', '.join(map(str, shape))}), got {value.shape}")
            want = _IMAGE_DTYPES[kind] if kind else np.dtype(np.float32)
            if value.dtype != want:
                raise InputError(f"{key} must be {want}, got {value.dtype}")
            if value.ndim == 0 or value.shape[0] != length:
                raise InputError(f"{key} has {value.shape[0] if value.ndim else 0} frames, state has {length}")
        if self._arrays:
            if sorted(frames) != self.keys:
                raise InputError(f"episode keys {sorted(frames)} differ from the dataset's {self.keys}")
            for key, value in frames.items():
                if value.shape[1:] != self._arrays[key].shape[1:]:
                    raise InputError(
                        f"{key} has frame shape {value.shape[1:]}, the dataset stores {self._arrays[key].shape[1:]}"
                    )
        return frames


def _image_kind(key: str) -> str | None:
    """"rgb", "depth" or "segmentation" for a per-camera key ``<cam>/<kind>``, else None."""
    parts = key.split("/")
    return parts[1] if len(parts) == 2 and parts[1] in _IMAGE_DTYPES else None
