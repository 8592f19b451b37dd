"""The studio's state, without a browser: the session file (atomic, locked autosave),
undo/redo, path confinement and every action the UI offers, each a call into the library.

:class:`Studio` is what :mod:`kdil_studio.studio.app` wires to viser and what the tests
drive directly. All of its public methods are thread-safe (viser runs callbacks in a
thread pool) and every change is saved before the method returns, so killing the server
at any moment loses nothing that was acknowledged.

Multi-process safety: :class:`SessionStore` takes an exclusive ``fcntl`` lock on
``.session.lock`` around each read-modify-write, re-reads the file when another process
bumped its ``revision`` and applies the change on top, then writes atomically (temp file
+ rename). Two servers (or a server and the CLI) on one session never corrupt it; the
later edit wins field by field.
"""

from __future__ import annotations

import copy
import fcntl
import json
import math
import os
import threading
import time
from collections import OrderedDict
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np

from kdil_studio.errors import FormatError, InputError, NotFoundError
from kdil_studio.geometry.cloud import Box
from kdil_studio.io import atomic_write_json
from kdil_studio.studio import session as fmt
from kdil_studio.studio.scene import FeatureCache, FrameKey, FrameScene, build_scene, nearest_point, pick

HISTORY_LIMIT = 200
"""Undo steps kept per server."""
MANY_INFERRED = 1.0 / 3.0
"""A match counts as a failure when more than this fraction of its keypoints are inferred."""


# --------------------------------------------------------------------------- paths


def confine(base: Path, user_path: str, roots: Sequence[Path] = ()) -> Path:
    """The path ``user_path`` (typed in the UI) relative to ``base``, if it stays inside.

    Refused with :class:`InputError`: absolute paths, any ``..`` component, and paths
    that resolve (through symbolic links) outside ``base`` and every one of ``roots``.
    """
    if not isinstance(user_path, str) or not user_path.strip():
        raise InputError("empty path; give a path inside the session folder")
    p = Path(user_path.strip())
    if p.is_absolute() or user_path.strip().startswith("~"):
        raise InputError(f"{user_path!r} is absolute; give a path relative to the session folder")
    if ".." in p.parts:
        raise InputError(f"{user_path!r} leaves the session folder ('..' is not allowed)")
    resolved = (base / p).resolve()
    for root in (base, *roots):
        if resolved.is_relative_to(Path(root).resolve()):
            return base / p
    raise InputError(f"{user_path!r} resolves outside the session and its datasets (a link out?); refused")


# --------------------------------------------------------------------------- storage


class SessionStore:
    """``<folder>/session.json`` with locked read-modify-write and atomic saves."""

    def __init__(self, folder: Path) -> None:
        self.folder = Path(folder)
        self.path = self.folder / fmt.FILE_NAME
        self.lock_path = self.folder / ".session.lock"
        self._thread_lock = threading.RLock()
        self.data: dict[str, Any] = fmt.load_session(self.path)

    @staticmethod
    def create(folder: Path, data: dict[str, Any]) -> SessionStore:
        """Write a new session (refuses to overwrite one) and open it."""
        folder = Path(folder)
        try:
            folder.mkdir(parents=True, exist_ok=True)
        except OSError as exc:  # e.g. --root names a file
            raise InputError(f"cannot create the session folder {folder}: {exc.strerror or exc}") from None
        with _file_lock(folder / ".session.lock"):
            if not (folder / fmt.FILE_NAME).exists():
                atomic_write_json(folder / fmt.FILE_NAME, fmt.validate(data))
        return SessionStore(folder)

    def update(self, change: Callable[[dict[str, Any]], Any]) -> Any:
        """Apply ``change(data)`` (mutating it) under the lock, bump ``revision``, save; returns its result."""
        with self._thread_lock, _file_lock(self.lock_path):
            disk = fmt.load_session(self.path)
            if disk["revision"] != self.data["revision"]:
                self.data = disk  # another process wrote: apply our change on top of theirs
            work = copy.deepcopy(self.data)
            result = change(work)
            work["revision"] = max(disk["revision"], self.data["revision"]) + 1
            fmt.validate(work)
            atomic_write_json(self.path, work)
            self.data = work
            return result

    def refresh(self) -> bool:
        """Re-read the file if another process changed it; True when it did."""
        with self._thread_lock:
            try:
                disk = fmt.load_session(self.path)
            except (FormatError, NotFoundError):
                return False
            if disk["revision"] != self.data["revision"]:
                self.data = disk
                return True
            return False


@contextmanager
def _file_lock(path: Path) -> Iterator[None]:
    path.parent.mkdir(parents=True, exist_ok=True)
    fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX)
        yield
    finally:
        fcntl.flock(fd, fcntl.LOCK_UN)
        os.close(fd)


class History:
    """Undo/redo of template drafts: each entry is (object role, draft before, draft after)."""

    def __init__(self, limit: int = HISTORY_LIMIT) -> None:
        self.limit = limit
        self._undo: list[tuple[str, dict, dict]] = []
        self._redo: list[tuple[str, dict, dict]] = []

    def record(self, role: str, before: dict, after: dict) -> None:
        if before == after:
            return
        self._undo.append((role, copy.deepcopy(before), copy.deepcopy(after)))
        del self._undo[: -self.limit]
        self._redo.clear()

    def undo(self) -> tuple[str, dict] | None:
        """(role, draft to restore) or None when there is nothing to undo."""
        if not self._undo:
            return None
        entry = self._undo.pop()
        self._redo.append(entry)
        return entry[0], copy.deepcopy(entry[1])

    def redo(self) -> tuple[str, dict] | None:
        if not self._redo:
            return None
        entry = self._redo.pop()
        self._undo.append(entry)
        return entry[0], copy.deepcopy(entry[2])

    @property
    def can_undo(self) -> bool:
        return bool(self._undo)

    @property
    def can_redo(self) -> bool:
        return bool(self._redo)


# --------------------------------------------------------------------------- sessions on disk


def session_folder(name: str, root: Path) -> Path:
    """``root/<name>``; refuses names that are not a single plain folder name."""
    if not name or "/" in name or "\\" in name or name in (".", "..") or name.startswith("."):
        raise InputError(f"session name {name!r} must be a plain folder name (no '/', not '..')")
    return Path(root) / name


def open_or_create(name: str, root: Path, backend: dict[str, Any] | None = None) -> SessionStore:
    """Open ``root/<name>/session.json``, or create it listing every ``*.zarr`` in the folder."""
    folder = session_folder(name, root)
    if (folder / fmt.FILE_NAME).exists():
        return SessionStore(folder)
    datasets = sorted(p.name for p in folder.glob("*.zarr") if p.is_dir()) if folder.is_dir() else []
    return SessionStore.create(folder, fmt.new_session(name, datasets, backend=backend))


# --------------------------------------------------------------------------- the studio


class Studio:
    """One session being edited: the current frame's scene, the template drafts, matching.

    Args:
        store: the session file.
        extractor: a feature extractor to use instead of building the session's backend
            (tests and benchmarks pass one).
    """

    def __init__(self, store: SessionStore, extractor: Any = None) -> None:
        self.store = store
        self.folder = store.folder
        self.history = History()
        self._lock = threading.RLock()
        self._datasets: dict[str, Any] = {}
        self._extractor = extractor
        self._features: FeatureCache | None = None
        self._scene: FrameScene | None = None
        self._scenes: OrderedDict[tuple, FrameScene] = OrderedDict()
        self._scenes_lock = threading.Lock()
        self.scene_cache_size = 12
        """Built scenes kept in memory (a 40k-point scene with D = 32 features is ~6 MB)."""
        self._listeners: list[Callable[[str], None]] = []
        self.last_match: Any = None
        """The :class:`~kdil_studio.matching.pipeline.MatchResult` of the last :meth:`run_match`."""
        self.last_match_key: FrameKey | None = None

    # ---- plumbing

    @property
    def data(self) -> dict[str, Any]:
        """The session dict (read it; change it only through the methods)."""
        return self.store.data

    def on_change(self, listener: Callable[[str], None]) -> None:
        """Call ``listener(what)`` after every change; ``what`` is "scene", "template", "view" or "match"."""
        self._listeners.append(listener)

    def _emit(self, what: str) -> None:
        for listener in list(self._listeners):
            listener(what)

    @property
    def extractor(self) -> Any:
        if self._extractor is None:
            from kdil_studio.features.registry import get_extractor

            b = self.data["backend"]
            weights = None if b.get("weights") is None else (self.folder / b["weights"])
            self._extractor = get_extractor(b["name"], device=b.get("device", "cpu"), weights=weights)
        return self._extractor

    @property
    def features(self) -> FeatureCache:
        if self._features is None:
            self._features = FeatureCache(self.extractor)
        return self._features

    def backend_dict(self) -> dict[str, Any]:
        b = self.extractor.backend()
        return {"name": b.name, "dim": b.dim, "weights_hash": b.weights_hash}

    def dataset(self, rel: str) -> Any:
        """The open dataset ``rel`` (a path inside the session folder)."""
        from kdil_studio.data.dataset import EpisodeDataset

        with self._lock:
            if rel not in self._datasets:
                if rel not in self.data["datasets"]:
                    raise InputError(f"dataset {rel!r} is not in session {self.data['name']}; "
                                     f"datasets: {', '.join(self.data['datasets'])}")
                # Listed datasets may be links to a dataset elsewhere (the session owner put them
                # there); they must still be plain relative names.
                path = self.folder / rel
                if Path(rel).is_absolute() or ".." in Path(rel).parts:
                    raise InputError(f"dataset path {rel!r} must be relative to the session folder, without '..'")
                if not path.exists():
                    raise NotFoundError(f"dataset {rel} does not exist in session {self.data['name']}")
                self._datasets[rel] = EpisodeDataset.open(path)
            return self._datasets[rel]

    def dataset_roots(self) -> list[Path]:
        return [(self.folder / d).resolve() for d in self.data["datasets"]]

    # ---- frame and view

    @property
    def key(self) -> FrameKey | None:
        cur = self.data["current"]
        if cur.get("dataset") is None:
            return None
        return FrameKey(cur["dataset"], int(cur["episode"]), int(cur["frame"]))

    def scene(self) -> FrameScene:
        """The current frame's scene (built on first use)."""
        with self._lock:
            key = self.key
            if key is None:
                raise NotFoundError(f"session {self.data['name']} has no dataset; add a .zarr to {self.folder}")
            if self._scene is None or self._scene.key != key:
                self._scene = self._build(key)
            return self._scene

    def _cache_key(self, key: FrameKey) -> tuple:
        d = self.data
        return (key, tuple(d["cameras"]), tuple(d["workspace"]["lower"]), tuple(d["workspace"]["upper"]),
                float(d["voxel_size"]))

    def _build(self, key: FrameKey, ensure: bool = True) -> FrameScene:
        ck = self._cache_key(key)
        with self._scenes_lock:
            scene = self._scenes.get(ck)
            if scene is not None:
                self._scenes.move_to_end(ck)
        if scene is None:
            ws = self.data["workspace"]
            box = Box(np.asarray(ws["lower"], np.float32), np.asarray(ws["upper"], np.float32))
            scene = build_scene(self.dataset(key.dataset), key, self.data["cameras"], box,
                                float(self.data["voxel_size"]), self.features)
            with self._scenes_lock:
                self._scenes[ck] = scene
                while len(self._scenes) > self.scene_cache_size:
                    self._scenes.popitem(last=False)
        if ensure:
            self._ensure_templates(scene.roles)
        return scene

    def prefetch(self, keys: Sequence[FrameKey]) -> threading.Thread:
        """Build the scenes of ``keys`` in a background thread (e.g. the neighbouring frames)."""
        def work() -> None:
            for key in keys:
                try:
                    self._build(key, ensure=False)
                except Exception:  # a missing frame or a closed dataset: nothing to prefetch
                    pass
        thread = threading.Thread(target=work, daemon=True, name="kdil-prefetch")
        thread.start()
        return thread

    def neighbours(self) -> list[FrameKey]:
        """The frames next to the current one (what a user steps to next)."""
        key = self.key
        if key is None:
            return []
        length = self.dataset(key.dataset).episode(key.episode).length
        return [FrameKey(key.dataset, key.episode, f) for f in (key.frame + 1, key.frame - 1) if 0 <= f < length]

    def build_scene_for(self, key: FrameKey) -> FrameScene:
        """The scene of any frame, without making it current (matching over a dataset)."""
        with self._lock:
            if self._scene is not None and self._scene.key == key:
                return self._scene
            return self._build(key)

    def _ensure_templates(self, roles: Sequence[str]) -> None:
        missing = [r for r in roles if r not in self.data["templates"]]
        obj = self.data["current"].get("object")
        if missing or obj not in roles:
            def change(d: dict) -> None:
                for r in missing:
                    d["templates"][r] = fmt.empty_template(r)
                if d["current"].get("object") not in roles and roles:
                    d["current"]["object"] = roles[-1]  # the manipulated object: mug, tool, drawer
            self.store.update(change)

    def set_frame(self, dataset: str | None = None, episode: int | None = None, frame: int | None = None) -> FrameScene:
        """Switch the current frame (any argument left None stays); returns its scene."""
        with self._lock:
            cur = self.data["current"]
            ds_name = cur["dataset"] if dataset is None else dataset
            if ds_name not in self.data["datasets"]:
                raise InputError(f"dataset {ds_name!r} is not in this session; known: {', '.join(self.data['datasets'])}")
            ds = self.dataset(ds_name)
            ep = (cur["episode"] if dataset is None else 0) if episode is None else int(episode)
            if not 0 <= ep < len(ds):
                raise InputError(f"episode {ep} does not exist ({ds_name} has {len(ds)} episodes)")
            length = ds.episode(ep).length
            fr = (cur["frame"] if episode is None and dataset is None else 0) if frame is None else int(frame)
            if not 0 <= fr < length:
                raise InputError(f"frame {fr} does not exist (episode {ep} has {length} frames)")
            key = FrameKey(ds_name, ep, fr)
            scene = self._build(key) if self._scene is None or self._scene.key != key else self._scene
            self._scene = scene

            def change(d: dict) -> None:
                d["current"].update(dataset=ds_name, episode=ep, frame=fr)
                if d["current"].get("object") not in scene.roles and scene.roles:
                    d["current"]["object"] = scene.roles[-1]
            self.store.update(change)
        self._emit("scene")
        return scene

    def set_cameras(self, names: Sequence[str]) -> None:
        """Fuse only these cameras (names of the dataset's cameras)."""
        with self._lock:
            if not names:
                raise InputError("select at least one camera")
            self.store.update(lambda d: d.__setitem__("cameras", list(names)))
            self._scene = None
            self.scene()
        self._emit("scene")

    def set_view(self, **values: Any) -> None:
        """Change view settings: color_mode, point_size, selected_keypoint, fps_k, fps_weights, fps_seed, camera."""
        unknown = set(values) - set(fmt.DEFAULT_VIEW) - {"camera"}
        if unknown:
            raise InputError(f"unknown view setting {sorted(unknown)[0]!r}")
        if "color_mode" in values and values["color_mode"] not in fmt.COLOR_MODES:
            raise InputError(f"color mode must be one of {', '.join(fmt.COLOR_MODES)}")
        self.store.update(lambda d: d["view"].update(values))
        self._emit("view")

    def set_object(self, role: str) -> None:
        """Make ``role`` the object being annotated (its template is the one edited)."""
        roles = self.scene().roles
        if role not in roles:
            raise InputError(f"object {role!r} is not in this frame; objects: {', '.join(roles)}")
        self.store.update(lambda d: d["current"].__setitem__("object", role))
        self._emit("template")

    def select_object_at(self, origin: Sequence[float], direction: Sequence[float]) -> str | None:
        """Select the object under a click ray (from segmentation or clustering); None if none."""
        scene = self.scene()
        i = pick(scene.cloud.points, origin, direction)
        if i is None or scene.labels[i] < 0:
            return None
        role = scene.roles[int(scene.labels[i])]
        self.set_object(role)
        return role

    @property
    def role(self) -> str:
        role = self.data["current"].get("object")
        if role is None:
            self.scene()
            role = self.data["current"].get("object")
        if role is None:
            raise NotFoundError("no object to annotate in this frame")
        return role

    def object_mask(self) -> np.ndarray:
        """(N,) bool: the current object's points in the current scene."""
        return self.scene().object_mask(self.role)

    # ---- template editing

    def draft(self, role: str | None = None) -> dict[str, Any]:
        """The template draft of ``role`` (default: the current object), a copy."""
        role = role or self.role
        return copy.deepcopy(self.data["templates"].get(role, fmt.empty_template(role)))

    def _edit(self, change: Callable[[dict[str, Any]], Any], role: str | None = None) -> Any:
        """Apply ``change(draft)`` to a template draft, record it for undo, save, notify."""
        with self._lock:
            role = role or self.role
            before = self.draft(role)
            holder: dict[str, Any] = {}

            def apply(d: dict) -> None:
                tpl = d["templates"].setdefault(role, fmt.empty_template(role))
                holder["result"] = change(tpl)
                if not tpl["keypoints"]:
                    tpl["source"] = None
                    tpl["backend"] = None
                holder["after"] = copy.deepcopy(tpl)
            self.store.update(apply)
            self.history.record(role, before, holder["after"])
        self._emit("template")
        return holder["result"]

    def _check_source(self, tpl: dict[str, Any]) -> None:
        key = self.key
        if tpl["keypoints"] and tpl["source"] is not None:
            src = tpl["source"]
            if (src["dataset"], src["episode"], src["frame"]) != (key.dataset, key.episode, key.frame):
                raise InputError(
                    f"template {tpl['name']!r} is built on {src['dataset']} episode {src['episode']} frame "
                    f"{src['frame']}; go to that frame to edit it, or clear it first"
                )
        backend = self.backend_dict()
        if tpl["keypoints"] and tpl.get("backend") not in (None, backend):
            raise InputError(f"template {tpl['name']!r} was made with another feature backend; clear it first")

    def _keypoint(self, scene: FrameScene, index: int, name: str) -> dict[str, Any]:
        c = scene.cloud
        u, v = (int(x) for x in c.pixels[index])
        cam = int(c.camera_index[index])
        has_pixel = u >= 0 and v >= 0 and cam >= 0
        return {
            "name": name,
            "position": [float(x) for x in c.points[index]],
            "feature": [float(f"{x:.9g}") for x in c.features[index]],
            "pixel": [u, v] if has_pixel else None,
            "camera": cam if has_pixel else None,
            "point": int(index),
        }

    def _stamp(self, tpl: dict[str, Any]) -> None:
        key = self.key
        tpl["source"] = {"dataset": key.dataset, "episode": key.episode, "frame": key.frame}
        tpl["backend"] = self.backend_dict()

    @staticmethod
    def _free_name(tpl: dict[str, Any]) -> str:
        used = {kp["name"] for kp in tpl["keypoints"]}
        i = len(tpl["keypoints"])
        while f"kp{i:02d}" in used:
            i += 1
        return f"kp{i:02d}"

    def add_keypoint(self, point_index: int, name: str | None = None) -> int:
        """Add the current scene's point ``point_index`` as a keypoint; returns its position in the list."""
        scene = self.scene()
        if not 0 <= point_index < len(scene.cloud):
            raise InputError(f"point {point_index} does not exist (the cloud has {len(scene.cloud)} points)")

        def change(tpl: dict) -> int:
            self._check_source(tpl)
            kp_name = name or self._free_name(tpl)
            if any(kp["name"] == kp_name for kp in tpl["keypoints"]):
                raise InputError(f"keypoint name {kp_name!r} is already used")
            self._stamp(tpl)
            tpl["keypoints"].append(self._keypoint(scene, point_index, kp_name))
            return len(tpl["keypoints"]) - 1
        return self._edit(change)

    def add_keypoint_at(self, origin: Sequence[float], direction: Sequence[float]) -> int | None:
        """Add a keypoint at the cloud point nearest the click ray; None when the ray hits no point."""
        i = pick(self.scene().cloud.points, origin, direction)
        return None if i is None else self.add_keypoint(i)

    def _index(self, tpl: dict, i: int) -> int:
        if not 0 <= i < len(tpl["keypoints"]):
            raise InputError(f"keypoint {i} does not exist (the template has {len(tpl['keypoints'])})")
        return i

    def rename_keypoint(self, i: int, name: str) -> None:
        name = name.strip()
        if not name:
            raise InputError("a keypoint name must not be empty")

        def change(tpl: dict) -> None:
            self._index(tpl, i)
            if any(kp["name"] == name for j, kp in enumerate(tpl["keypoints"]) if j != i):
                raise InputError(f"keypoint name {name!r} is already used")
            tpl["keypoints"][i]["name"] = name
        self._edit(change)

    def delete_keypoint(self, i: int) -> None:
        self._edit(lambda tpl: tpl["keypoints"].pop(self._index(tpl, i)))

    def reorder_keypoint(self, i: int, j: int) -> None:
        """Move keypoint ``i`` to position ``j`` (the order is the policy's input order)."""
        def change(tpl: dict) -> None:
            self._index(tpl, i)
            self._index(tpl, j)
            tpl["keypoints"].insert(j, tpl["keypoints"].pop(i))
        self._edit(change)

    def move_keypoint(self, i: int, position: Sequence[float]) -> int:
        """Move keypoint ``i`` to the cloud point nearest ``position`` (snap); returns that point's index."""
        scene = self.scene()
        p = nearest_point(scene.cloud.points, position)

        def change(tpl: dict) -> int:
            self._index(tpl, i)
            self._check_source(tpl)
            tpl["keypoints"][i] = self._keypoint(scene, p, tpl["keypoints"][i]["name"])
            return p
        return self._edit(change)

    def clear_template(self) -> None:
        self._edit(lambda tpl: tpl["keypoints"].clear())

    def rename_template(self, name: str) -> None:
        name = name.strip()
        if not name or "/" in name or name.startswith("."):
            raise InputError("a template name must be non-empty, without '/', not starting with '.'")
        self._edit(lambda tpl: tpl.__setitem__("name", name))

    def sample(self, k: int | None = None, weights: Sequence[float] | None = None, seed: int | None = None) -> list[int]:
        """Replace the current object's keypoints by FPS over position + color + feature inside its mask."""
        from kdil_studio.template.sampling import sample_keypoints

        view = self.data["view"]
        k = int(view["fps_k"] if k is None else k)
        weights = tuple(float(w) for w in (view["fps_weights"] if weights is None else weights))
        seed = int(view["fps_seed"] if seed is None else seed)
        scene = self.scene()
        mask = self.object_mask()
        if not mask.any():
            raise InputError(f"object {self.role!r} has no points in this frame; pick another frame or camera")
        picked = sample_keypoints(scene.cloud, k, mask=mask, weights=weights, seed=seed)

        def change(tpl: dict) -> list[int]:
            backend = self.backend_dict()
            if tpl["keypoints"] and tpl.get("backend") not in (None, backend):
                raise InputError(f"template {tpl['name']!r} was made with another feature backend; clear it first")
            self._stamp(tpl)
            tpl["keypoints"] = [self._keypoint(scene, int(p), f"kp{j:02d}") for j, p in enumerate(picked)]
            return [int(p) for p in picked]
        out = self._edit(change)
        self.store.update(lambda d: d["view"].update(fps_k=k, fps_weights=list(weights), fps_seed=seed))
        return out

    def undo(self) -> bool:
        return self._restore(self.history.undo())

    def redo(self) -> bool:
        return self._restore(self.history.redo())

    def _restore(self, entry: tuple[str, dict] | None) -> bool:
        if entry is None:
            return False
        role, draft = entry
        with self._lock:
            self.store.update(lambda d: d["templates"].__setitem__(role, draft))
        self._emit("template")
        return True

    # ---- templates

    def find_draft(self, name: str) -> str:
        """The object role whose draft is called ``name`` (or the role ``name`` itself)."""
        tpls = self.data["templates"]
        if name in tpls:
            return name
        for role, tpl in tpls.items():
            if tpl["name"] == name:
                return role
        raise NotFoundError(f"no template {name!r} in session {self.data['name']}; templates: "
                            + ", ".join(f"{t['name']} ({r})" for r, t in tpls.items()))

    def template(self, role: str | None = None) -> Any:
        """The draft of ``role`` as a validated :class:`~kdil_studio.template.model.KnowledgeTemplate`."""
        from kdil_studio.template.model import FeatureBackend, KnowledgeTemplate, Keypoint, Provenance

        tpl = self.draft(role)
        role = role or self.role
        if len(tpl["keypoints"]) < 3:
            raise InputError(f"template {tpl['name']!r} has {len(tpl['keypoints'])} keypoints; "
                             "click on the object or press Sample (matching needs at least 3)")
        src = tpl["source"] or {}
        keypoints = tuple(
            Keypoint(name=kp["name"], position=kp["position"], feature=kp["feature"],
                     pixel=None if kp.get("pixel") is None else tuple(kp["pixel"]), camera=kp.get("camera"))
            for kp in tpl["keypoints"]
        )
        return KnowledgeTemplate(
            name=tpl["name"], category=role, backend=FeatureBackend(**tpl["backend"]), keypoints=keypoints,
            provenance=Provenance.now(session=self.data["name"], episode=src.get("episode"), frame=src.get("frame")),
        )

    def export(self, name: str | None = None, out: str | Path | None = None, confined: bool = True) -> Path:
        """Write the template (draft ``name`` or the current object's) and validate it by reading it back.

        ``out``: a folder (file ``<name>.json`` inside) or a ``.json`` path; default
        ``<session>/templates/``. With ``confined`` (the UI) it must lie inside the session.
        """
        from kdil_studio.template.model import KnowledgeTemplate

        role = self.find_draft(name) if name else self.role
        template = self.template(role)
        if out is None:
            target = self.folder / "templates"
        elif confined:
            target = confine(self.folder, str(out), self.dataset_roots())
        else:
            target = Path(out)
        if target.suffix != ".json":
            target = target / f"{template.name}.json"
        template.save(target)
        KnowledgeTemplate.load(target)  # the file on disk validates
        return target

    # ---- inspect

    def heatmap(self, keypoint: int | None = None, role: str | None = None) -> np.ndarray:
        """(N,) float32 similarity in [0, 1] of the current cloud to a template keypoint's feature."""
        from kdil_studio.features.similarity import similarity

        tpl = self.draft(role)
        i = self.data["view"].get("selected_keypoint") if keypoint is None else keypoint
        if i is None or not 0 <= i < len(tpl["keypoints"]):
            raise InputError("select a template keypoint first (the heatmap shows how much each point looks like it)")
        scene = self.scene()
        if tpl.get("backend") not in (None, self.backend_dict()):
            raise InputError(f"template {tpl['name']!r} has features of another backend than this cloud")
        return similarity(np.asarray(tpl["keypoints"][i]["feature"], np.float32), scene.cloud.features)

    def run_match(self, method: str = "fine", seed: int = 0, role: str | None = None) -> Any:
        """Match the current object's template on the current frame; keeps and returns the MatchResult."""
        from kdil_studio.matching.pipeline import match
        from kdil_studio.template.model import FeatureBackend

        template = self.template(role)
        scene = self.scene()
        result = match(template, scene.cloud, method=method, seed=seed,
                       backend=FeatureBackend(**self.backend_dict()))
        with self._lock:
            self.last_match, self.last_match_key = result, scene.key
        self._emit("match")
        return result

    def match_all(self, role: str | None = None, frame: int = 0,
                  progress: Callable[[int, int], None] | None = None) -> dict[str, Any]:
        """Match the template on ``frame`` (default the first, as the paper's policy observes)
        of every episode of every session dataset holding the object; saves the results in
        ``<session>/matches/<role>.json`` for training. Returns the summary."""
        from kdil_studio.matching.pipeline import KeypointStatus, match
        from kdil_studio.template.model import FeatureBackend

        role = role or self.role
        template = self.template(role)
        backend = FeatureBackend(**self.backend_dict())
        jobs = []
        for rel in self.data["datasets"]:
            ds = self.dataset(rel)
            for e in range(len(ds)):
                if role in ds.episode(e).meta.get("objects", []):
                    jobs.append(FrameKey(rel, e, min(frame, ds.episode(e).length - 1)))
        rows = []
        for n, key in enumerate(jobs):
            t0 = time.perf_counter()
            scene = self.build_scene_for(key)
            result = match(template, scene.cloud, method="fine", seed=0, backend=backend)
            inferred = sum(s == KeypointStatus.INFERRED for s in result.status)
            failure = None
            if not result.ok:
                failure = "no transform"
            elif inferred > MANY_INFERRED * len(result.status):
                failure = f"{inferred} of {len(result.status)} keypoints inferred"
            rows.append({"dataset": key.dataset, "episode": key.episode, "frame": key.frame,
                         "ok": result.ok, "inliers": int(result.inliers.sum()), "inferred": inferred,
                         "failure": failure, "ms": 1000 * (time.perf_counter() - t0), "result": result.to_dict()})
            if progress is not None:
                progress(n + 1, len(jobs))
        out = {"template": template.to_dict(), "role": role, "rows": rows,
               "failures": sum(r["failure"] is not None for r in rows), "count": len(rows)}
        rel = f"matches/{role}.json"
        atomic_write_json(self.folder / rel, _json_safe(out))
        self.store.update(lambda d: d["matches"].__setitem__(role, rel))
        self._emit("match")
        return out

    def load_matches(self, role: str | None = None) -> dict[str, Any] | None:
        """The stored results of :meth:`match_all` for ``role``, or None."""
        rel = self.data["matches"].get(role or self.role)
        if rel is None or not (self.folder / rel).exists():
            return None
        return json.loads((self.folder / rel).read_text())


def _json_safe(obj: Any) -> Any:
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    if isinstance(obj, dict):
        return {k: _json_safe(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_json_safe(v) for v in obj]
    return obj
