"""The episode dataset: a zarr 3 store in the Diffusion Policy replay-buffer convention.

Layout, schema version 2 (``<path>`` is a directory, zarr format 3, local store)::

    <path>/
      zarr.json                 root attributes:
                                  kdil_dataset: {"schema_version": 2}
                                  cameras: [Camera.to_dict(), ...]  the rig: names and image sizes of
                                    every episode, and the calibration of those that record none
      data/<key>                one array per frame key, episodes concatenated on axis 0; all optional
        state                   (N, 10) float32   EE position (m) + 6D rotation + gripper (m)
        action                  (N, 10) float32   target state, same layout
        timestamp               (N,) float64 seconds on the recording's clock, strictly increasing
                                  within an episode (absent: frames are 1 / CONTROL_HZ apart)
        object_pose             (N, n_objects, 4, 4) float32, base frame (simulator)
        keypoints_gt            (N, n_keypoints, 3) float32, base frame (simulator)
        <cam>/rgb               (N, H, W, 3) uint8,  chunks (1, H, W, 3)
        <cam>/depth             (N, H, W) uint16 millimetres (0 = invalid), chunks (1, H, W)
        <cam>/segmentation      (N, H, W) int16 object index (-1 = none), chunks (1, H, W)
      meta/episode_ends         (E,) int64 cumulative frame ends: episode i spans
                                data[ends[i-1]:ends[i]], episode 0 data[0:ends[0]]
      meta/zarr.json            attribute "episodes": one JSON object per episode, in order:
                                  length (required), objects (the task's role names; [] when unknown),
                                  and when known: task, instance, seed, success, keypoint_names,
                                  params (the simulator's), source (an import's provenance),
                                  cameras (this episode's calibration when it differs from the rig's:
                                  same names and sizes, other intrinsics or T_base_cam)

N is the total number of committed frames. Every array is Blosc(zstd, level 3,
bitshuffle) compressed; non-image arrays are chunked 256 frames along time. The frame
keys are fixed by the first episode; every later episode must have the same keys,
trailing shapes and dtypes (rgb uint8, depth uint16, segmentation int16, timestamp
float64, others float32) and the same camera names and sizes. An episode with images but
no ``state``/``action`` is a set of static frames: it can be annotated and matched, not
trained on.

Version 1 (before imports) is version 2 with every simulator field, ``state`` and
``action`` present and no per-episode cameras: it is read as it is, and opening it with
``mode="a"`` migrates it by rewriting the version number (nothing else changes).

Every chunk is written, including those equal to the fill value (``write_empty_chunks``),
so a missing chunk is damage: reading it raises :class:`FormatError` naming the array and
frame, as does a chunk that does not decode (:mod:`kdil_studio.data.verify` checks a whole
store). Version-1 stores were written without that option; a chunk their writer skipped
(all zeros: a black image, an all-zero state block) reads as an error too.

Commit protocol (atomic append, one writer at a time): :meth:`EpisodeDataset.append`
validates the episode, then (1) grows each ``data/<key>`` and writes the new frames,
(2) grows ``meta/episode_ends`` and writes the new end, and (3) commits by rewriting the
``episodes`` attribute of ``meta`` — a single ``meta/zarr.json`` key. zarr's
``LocalStore`` writes every key to a temporary file and renames it over the old one
(``zarr/storage/_local.py``, ``_atomic_write``), so step 3 is atomic: a killed writer
leaves either the old record or the new one. The record is the source of truth:
readers use only its episodes (``data`` and ``meta/episode_ends`` may run longer after a
crash, and are ignored beyond it), and opening with ``mode="a"`` truncates every array to
the record. :meth:`EpisodeDataset.truncate` drops committed episodes the same way (one
record rewrite, then the arrays): an import that meets bad input takes back what it
appended. Atomicity is against process crashes and kills; durability across power
loss is not promised (zarr does not fsync).
"""

from __future__ import annotations

import json
from collections.abc import Iterable, Iterator, Mapping
from contextlib import contextmanager
from pathlib import Path
from typing import Any, Literal

import numpy as np
import zarr
from zarr.codecs import BloscCodec
from zarr.storage import LocalStore

from kdil_studio.data.episode import CONTROL_HZ, Episode
from kdil_studio.errors import FormatError, InputError, NotFoundError, first_line
from kdil_studio.geometry.camera import Camera

SCHEMA_VERSION = 2
"""Version of the layout above, stored in the root attribute ``kdil_dataset``."""
READABLE_VERSIONS = (1, 2)
"""Schema versions this code opens (1 is migrated on ``mode="a"``)."""

_TIME_CHUNK = 256
"""Frames per chunk of the non-image arrays."""

_IMAGE_DTYPES = {"rgb": np.dtype(np.uint8), "depth": np.dtype(np.uint16), "segmentation": np.dtype(np.int16)}
"""dtype of each per-camera image key ``<cam>/<kind>``."""

_KEY_DTYPES = {"timestamp": np.dtype(np.float64)}
"""dtype of the non-image keys that are not float32."""

_META_FIELDS = ("task", "instance", "seed", "success", "keypoint_names", "params", "source")
"""Optional episode fields stored in the per-episode JSON record when not None."""

_DECODE_ERRORS = (ValueError, RuntimeError, TypeError, OSError, KeyError)
"""What zarr and its codecs raise on a chunk that does not decode."""


def _compressor() -> BloscCodec:
    return BloscCodec(cname="zstd", clevel=3, shuffle="bitshuffle")


MAX_FRAMES = 10**9
"""Most frames of one episode a record may claim."""


def _drain_writes(timeout: float = 60.0) -> None:
    """Wait for the chunk writes still in flight in zarr's event loop: when one write of an array
    assignment fails (a full disk), zarr raises at once and its sibling writes run on; taking the
    episode back before they end would let them put chunks back afterwards."""
    import asyncio

    from zarr.core.sync import loop

    if loop[0] is None or not loop[0].is_running():
        return

    async def others() -> None:
        me = asyncio.current_task()
        await asyncio.gather(*(t for t in asyncio.all_tasks() if t is not me), return_exceptions=True)
    try:
        asyncio.run_coroutine_threadsafe(others(), loop[0]).result(timeout)
    except Exception:  # a loop that is shutting down: nothing left to wait for
        pass


def key_dtype(key: str) -> np.dtype:
    """The dtype the layout prescribes for frame key ``key``."""
    kind = image_kind(key)
    return _IMAGE_DTYPES[kind] if kind else _KEY_DTYPES.get(key, np.dtype(np.float32))


class StrictStore(LocalStore):
    """A zarr ``LocalStore`` on which reading a missing chunk raises :class:`FormatError`
    instead of yielding the fill value; :meth:`lenient` lifts that while a writer fills a
    chunk it is growing into."""

    strict: bool = True

    async def get(self, key: str, prototype: Any = None, byte_range: Any = None) -> Any:
        value = await super().get(key, prototype, byte_range)
        if value is None and self.strict and "/c/" in key:
            raise FormatError(f"{self.root}: chunk {key} is missing (the store is damaged; "
                              f"`kdil-studio dataset verify {self.root}` lists every problem)")
        return value

    @contextmanager
    def lenient(self) -> Iterator[None]:
        """Missing chunks read as the fill value inside the block (a partial chunk write)."""
        self.strict = False
        try:
            yield
        finally:
            self.strict = True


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
        """The episode's record (module docstring; a copy): length, objects, and the optional fields."""
        return json.loads(json.dumps(self._meta))

    @property
    def cameras(self) -> list[Camera]:
        """The cameras (intrinsics and ``T_base_cam``) this episode was recorded with, in frame-key order."""
        own = self._meta.get("cameras")
        return self._dataset.cameras if own is None else [Camera.from_dict(c) for c in own]

    def array(self, key: str) -> np.ndarray:
        """(T, ...) the episode's frames of ``key``; reads only the chunks of this episode.

        Raises:
            FormatError: a chunk is missing or does not decode.
        """
        return self._dataset._read(key, slice(self.start, self.start + self.length), self.index)

    def timestamps(self) -> np.ndarray:
        """(T,) float64 seconds of each frame from the episode's first: the recorded ``timestamp``
        when there is one, else ``t / CONTROL_HZ``."""
        if "timestamp" in self._dataset.keys:
            stamps = self.array("timestamp")
            return stamps - stamps[0]
        return np.arange(self.length, dtype=np.float64) / CONTROL_HZ

    def frame(self, t: int) -> dict[str, np.ndarray]:
        """Every key's value at step ``t`` (negative counts from the end), e.g. ``state`` (10,) float32."""
        if not -self.length <= t < self.length:
            raise NotFoundError(f"frame {t} does not exist (episode {self.index} has {self.length} frames)")
        row = self.start + t % self.length
        return {key: self._dataset._read(key, row, self.index) for key in self._dataset.keys}


class EpisodeDataset:
    """A zarr episode store (layout and commit protocol in the module docstring).

    Make one with :meth:`create` or :meth:`open`; do not call the constructor.
    """

    def __init__(self, root: zarr.Group, store: StrictStore, path: Path, mode: Literal["r", "a"]) -> None:
        self._root = root
        self._store = store
        self.path = path
        """The store directory."""
        self.mode = mode
        """"r" (read-only) or "a" (append)."""
        self.version = SCHEMA_VERSION
        """The schema version of the store (1: an old store opened read-only)."""
        attrs = root.attrs.asdict()
        try:
            self._cameras = [Camera.from_dict(c) for c in attrs["cameras"]]
        except (KeyError, TypeError) as exc:
            raise FormatError(f"{path}: root attribute 'cameras' is missing or not a list") from exc
        self._episodes = self._read_record()
        self._ends = np.cumsum([int(e["length"]) for e in self._episodes], dtype=np.int64)
        self._arrays = {
            name: member.with_config({"write_empty_chunks": True})
            for name, member in root["data"].members(max_depth=None)
            if isinstance(member, zarr.Array)
        }
        for name, array in self._arrays.items():
            if any(n > MAX_FRAMES for n in array.shape):
                raise FormatError(f"{path}: data/{name} claims the shape {str(array.shape)[:60]}; its metadata is damaged")

    def _read_record(self) -> list[dict[str, Any]]:
        episodes = self._root["meta"].attrs.get("episodes")
        if not isinstance(episodes, list) or not all(
            isinstance(e, dict) and isinstance(e.get("length"), int) and 0 < e["length"] <= MAX_FRAMES for e in episodes
        ):
            raise FormatError(f"{self.path}: meta attribute 'episodes' must be a list of records with a length in "
                              f"[1, {MAX_FRAMES}]")
        for i, e in enumerate(episodes):
            if "objects" in e and not (isinstance(e["objects"], list) and all(isinstance(o, str) for o in e["objects"])):
                raise FormatError(f"{self.path}: episode {i} field 'objects' must be a list of names")
            if "cameras" in e:
                try:
                    self._check_rig([Camera.from_dict(c) for c in e["cameras"]])
                except (InputError, FormatError, TypeError) as exc:
                    raise FormatError(f"{self.path}: episode {i} field 'cameras': {exc}") from None
        return episodes

    @staticmethod
    def _open_store(path: Path, read_only: bool) -> StrictStore:
        return StrictStore(path, read_only=read_only)

    @staticmethod
    def create(path: str | Path, cameras: list[Camera]) -> EpisodeDataset:
        """Create an empty dataset at ``path`` for ``cameras`` (the rig); opened in append mode.

        Raises:
            InputError: ``path`` exists, or the cameras are empty or share a name.
        """
        path = Path(path)
        if path.exists():
            raise InputError(f"{path} already exists; open it with EpisodeDataset.open(path, mode='a') or pick a new path")
        names = [c.name for c in cameras]
        if not names or len(set(names)) != len(names):
            raise InputError(f"a dataset needs at least one camera and unique camera names, got {names}")
        store = EpisodeDataset._open_store(path, read_only=False)
        root = zarr.open_group(store, mode="w-", zarr_format=3)
        root.create_group("data")
        meta = root.create_group("meta", attributes={"episodes": []})
        meta.create_array("episode_ends", shape=(0,), chunks=(4096,), dtype=np.int64, compressors=_compressor(),
                          config={"write_empty_chunks": True})
        root.attrs.update({"kdil_dataset": {"schema_version": SCHEMA_VERSION}, "cameras": [c.to_dict() for c in cameras]})
        return EpisodeDataset(root, store, path, "a")

    @staticmethod
    def open(path: str | Path, mode: Literal["r", "a"] = "r") -> EpisodeDataset:
        """Open an existing dataset; ``mode="a"`` first drops frames no commit covers (and migrates version 1).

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
        store = EpisodeDataset._open_store(path, read_only=mode == "r")
        try:
            root = zarr.open_group(store, mode="r" if mode == "r" else "r+", zarr_format=3)
            info = root.attrs.get("kdil_dataset")
            has_parts = "data" in root and "meta" in root
        except (zarr.errors.GroupNotFoundError, zarr.errors.NodeTypeValidationError, ValueError, TypeError,
                RecursionError, OverflowError, KeyError) as exc:
            raise FormatError(f"{path} is not a kdil-studio dataset, or its metadata is damaged "
                              f"({first_line(exc)})") from None
        if not isinstance(info, dict) or not has_parts:
            raise FormatError(f"{path} is not a kdil-studio dataset (root attribute 'kdil_dataset' or data/meta missing)")
        version = info.get("schema_version")
        if version not in READABLE_VERSIONS:
            raise FormatError(f"{path}: schema_version {version!r} is not supported "
                              f"(this kdil-studio reads {', '.join(map(str, READABLE_VERSIONS))})")
        try:
            dataset = EpisodeDataset(root, store, path, mode)
        except (zarr.errors.NodeTypeValidationError, ValueError, TypeError, KeyError, RecursionError,
                OverflowError) as exc:
            raise FormatError(f"{path}: the store's metadata is damaged ({first_line(exc)})") from None
        dataset.version = version
        dataset._check_ends()
        if mode == "a":
            dataset._truncate_to_record()
            if version != SCHEMA_VERSION:
                root.attrs["kdil_dataset"] = {**info, "schema_version": SCHEMA_VERSION}
                dataset.version = SCHEMA_VERSION
        return dataset

    def _check_ends(self) -> None:
        try:
            ends = self._root["meta/episode_ends"]
            n = len(self._episodes)
            stored = ends[:n]
        except (FormatError, *_DECODE_ERRORS) as exc:
            raise FormatError(f"{self.path}: meta/episode_ends cannot be read ({first_line(exc)})") from None
        if ends.shape[0] < n or not np.array_equal(stored, self._ends):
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

    def truncate(self, n_episodes: int) -> None:
        """Keep only the first ``n_episodes`` committed episodes: one atomic rewrite of the record,
        then the arrays are cut to it (what :meth:`open` does after a killed writer)."""
        if self.mode != "a":
            raise InputError(f"dataset {self.path} is open read-only; open it with mode='a' to truncate")
        if not 0 <= n_episodes <= len(self._episodes):
            raise InputError(f"cannot keep {n_episodes} of {len(self._episodes)} episodes")
        self._episodes = self._episodes[:n_episodes]
        self._ends = self._ends[:n_episodes]
        self._root["meta"].attrs["episodes"] = self._episodes
        self._truncate_to_record()

    @property
    def cameras(self) -> list[Camera]:
        """The rig, in frame-key order: every episode's camera names and image sizes, and the
        calibration of the episodes that record none of their own (:attr:`EpisodeView.cameras`
        is an episode's own; one-rig datasets have only these)."""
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

    def _read(self, key: str, rows: slice | int, episode: int) -> np.ndarray:
        """``data/<key>[rows]``; a missing or undecodable chunk is a :class:`FormatError` naming it."""
        array = self._array(key)
        try:
            return array[rows]
        except FormatError as exc:
            raise FormatError(f"episode {episode}, data/{key}: {exc}") from None
        except _DECODE_ERRORS as exc:
            raise FormatError(f"{self.path}: episode {episode}, data/{key}: a chunk does not decode "
                              f"({first_line(exc)}); `kdil-studio dataset verify {self.path}` lists every "
                              "problem") from None

    def append(self, episode: Episode, more: Iterable[Mapping[str, np.ndarray]] = ()) -> None:
        """Append ``episode`` atomically (see the commit protocol in the module docstring).

        Args:
            episode: the episode, with its first (or only) frames.
            more: further batches of the same episode's frames (same keys, shapes and dtypes;
                ``timestamp`` continuing to increase), written as they come and committed with
                the rest: a long episode never has to be in memory at once.

        Raises:
            InputError: the dataset is read-only, or the episode's cameras, keys, shapes,
                dtypes or metadata do not fit the dataset. An error in a later batch (or any
                exception ``more`` raises) leaves the dataset as it was.
        """
        if self.mode != "a":
            raise InputError(f"dataset {self.path} is open read-only; open it with mode='a' to append")
        frames = self._validate(episode)
        record: dict[str, Any] = {"objects": list(episode.objects)}
        record.update({f: getattr(episode, f) for f in _META_FIELDS if getattr(episode, f) is not None})
        own = [c.to_dict() for c in episode.cameras]
        if own != [c.to_dict() for c in self._cameras]:
            record["cameras"] = own
        try:
            record = json.loads(json.dumps(record, allow_nan=False))
        except (TypeError, ValueError) as exc:
            raise InputError(f"episode metadata is not JSON-serialisable: {exc}") from exc
        start = end = self.num_frames
        data = self._root["data"]
        with self._store.lenient():
            try:
                batch: Mapping[str, np.ndarray] = frames
                batches = iter(more)
                while True:
                    n = len(next(iter(batch.values())))
                    for key, value in batch.items():
                        if key not in self._arrays:
                            chunks = (1, *value.shape[1:]) if image_kind(key) else (_TIME_CHUNK, *value.shape[1:])
                            self._arrays[key] = data.create_array(
                                key, shape=(0, *value.shape[1:]), chunks=chunks, dtype=value.dtype,
                                compressors=_compressor(), config={"write_empty_chunks": True},
                            )
                        array = self._arrays[key]
                        array.resize((end + n, *value.shape[1:]))
                        array[end:end + n] = value
                    end += n
                    last = batch.get("timestamp")
                    nxt = next(batches, None)
                    if nxt is None:
                        break
                    batch = self._validate(Episode(cameras=episode.cameras, frames=dict(nxt)))
                    if last is not None and batch["timestamp"][0] <= last[-1]:
                        raise InputError(f"timestamp must be strictly increasing: frame {end - start} at "
                                         f"{batch['timestamp'][0]!r} s follows {last[-1]!r} s")
                ends = self._root["meta/episode_ends"]
                ends.resize((len(self._episodes) + 1,))
                ends[len(self._episodes)] = end
            except BaseException:
                _drain_writes()
                self._truncate_to_record()
                raise
        record["length"] = end - start
        self._root["meta"].attrs["episodes"] = [*self._episodes, record]
        self._episodes = [*self._episodes, record]
        self._ends = np.append(self._ends, np.int64(end))

    def _check_rig(self, cameras: list[Camera]) -> None:
        """Refuse cameras whose names (in order) or image sizes differ from the rig's."""
        mine = [(c.name, c.width, c.height) for c in self._cameras]
        theirs = [(c.name, c.width, c.height) for c in cameras]
        if mine != theirs:
            raise InputError(
                f"episode cameras {[f'{n} {w}x{h}' for n, w, h in theirs]} differ from the dataset's "
                f"{[f'{n} {w}x{h}' for n, w, h in mine]} (names or image sizes); use one dataset per camera rig"
            )

    def _validate(self, episode: Episode) -> dict[str, np.ndarray]:
        """The episode's frames as arrays, after checking they fit the dataset."""
        self._check_rig(episode.cameras)
        frames = {key: np.asarray(value) for key, value in episode.frames.items()}
        if not frames:
            raise InputError("episode has no frame keys")
        if not all(isinstance(o, str) and o for o in episode.objects):
            raise InputError(f"episode objects must be non-empty names, got {episode.objects!r}")
        length = episode.length
        if length == 0:
            raise InputError("episode has no frames")
        sizes = {c.name: (c.height, c.width) for c in self._cameras}
        for key, value in frames.items():
            kind = image_kind(key)
            if kind is not None:
                cam = key.split("/")[0]
                if cam not in sizes:
                    raise InputError(f"frame key {key!r} names no dataset camera; cameras: {list(sizes)}")
                shape = (*sizes[cam], 3) if kind == "rgb" else sizes[cam]
                if value.shape[1:] != shape:
                    raise InputError(f"{key} must be (T, {', '.join(map(str, shape))}), got {value.shape}")
            want = key_dtype(key)
            if value.dtype != want:
                raise InputError(f"{key} must be {want}, got {value.dtype}")
            if value.ndim == 0 or value.shape[0] != length:
                raise InputError(f"{key} has {value.shape[0] if value.ndim else 0} frames, "
                                 f"{next(iter(frames))} has {length}")
        if "timestamp" in frames:
            stamps = frames["timestamp"]
            if stamps.ndim != 1 or not np.all(np.isfinite(stamps)) or np.any(np.diff(stamps) <= 0):
                raise InputError("timestamp must be (T,) finite seconds, strictly increasing")
        if self._arrays:
            if sorted(frames) != self.keys:
                raise InputError(f"episode keys {sorted(frames)} differ from the dataset's {self.keys}")
            for key, value in frames.items():
                if value.shape[1:] != self._arrays[key].shape[1:]:
                    raise InputError(
                        f"{key} has frame shape {value.shape[1:]}, the dataset stores {self._arrays[key].shape[1:]}"
                    )
        return frames


def image_kind(key: str) -> str | None:
    """"rgb", "depth" or "segmentation" for a per-camera key ``<cam>/<kind>``, else None."""
    parts = key.split("/")
    return parts[1] if len(parts) == 2 and parts[1] in _IMAGE_DTYPES else None
