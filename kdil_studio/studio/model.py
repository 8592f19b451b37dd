"""The studio's model, without a browser: the current frame's scene, the template drafts and
their files, undo/redo, path confinement, and every action the UI offers, each a call into
the library.

:class:`Studio` is what :mod:`kdil_studio.studio.app` wires to viser and what the tests
drive directly. All of its public methods are thread-safe (viser runs callbacks in a
thread pool) and every change is saved (``session.json`` through a
:class:`~kdil_studio.session.store.SessionStore`) before the method returns, so killing the
server at any moment loses nothing that was acknowledged.

What you annotate is what trains: every edit of a role's draft rewrites
``templates/<role>.json`` from it (:func:`~kdil_studio.session.templates.write_draft`), the
file ``kdil-studio train``, "Match all" and the Train tab read. The roles are the session
task's (:class:`~kdil_studio.session.task.TaskSpec`), or, in a session that declares none,
the objects of the frame.
"""

from __future__ import annotations

import copy
import json
import threading
from collections import OrderedDict
from collections.abc import Callable, Sequence
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

import numpy as np

from kdil_studio.errors import InputError, KdilError, NotFoundError
from kdil_studio.io import atomic_write_json, atomic_write_text, read_json
from kdil_studio.geometry.scene import CloudConfig, FeatureCache, frame_cloud
from kdil_studio.matching.dataset import DatasetMatcher, FrameMatch, failure
import kdil_studio.session.format as fmt
from kdil_studio.session.store import SessionStore
from kdil_studio.session.task import TaskSpec, check_name
from kdil_studio.session.templates import (DIR_NAME, draft_from_template, draft_template, file_hash,
                                           same_template, template_path, write_draft)
from kdil_studio.template.model import MAX_VIEWS, MIN_KEYPOINTS, json_floats
from kdil_studio.template.surface import object_surface
from kdil_studio.studio.events import Change
from kdil_studio.studio.scene import FrameKey, FrameScene, nearest_point, pick

MATCHED_VIEWS = 4
"""Episodes *Add views by matching* matches on: three or four views settle a view's bias (docs/studio.md)."""
HISTORY_LIMIT = 100
"""Undo steps kept (in memory and in ``studio/history.jsonl``)."""
EXPORTS = "exports"
"""Folder of exported copies inside the session's templates folder."""
STATE_DIR = "studio"
"""Folder of the studio's own state inside the session: ``history.jsonl`` (undo/redo) and
``last_match.json`` (the match result shown), so both survive a restart or reload."""
PER_VIEW = ("selected_keypoint", "color_mode")
"""View settings each browser has for itself (the others are the session's)."""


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


class History:
    """Undo/redo of template drafts: each entry is (object role, draft before, draft after).

    With ``path`` every change is appended to that log (one JSON line: a new entry, an undo,
    a redo), so the undo history survives a server restart and an edit costs one line, not a
    rewrite; a new History replays the log. A torn last line (a crash while appending) is
    skipped; the log is compacted (rewritten atomically) once it holds 4 times ``limit`` lines.
    """

    def __init__(self, limit: int = HISTORY_LIMIT, path: Path | None = None) -> None:
        self.limit = limit
        self.path = path
        self._undo: list[tuple[str, dict, dict]] = []
        self._redo: list[tuple[str, dict, dict]] = []
        self._lines = 0
        self._torn = False
        if path is not None and path.is_file():
            text = path.read_text(encoding="utf-8", errors="replace")
            self._torn = bool(text) and not text.endswith("\n")
            for line in text.splitlines():
                try:
                    self._apply(json.loads(line))
                except (ValueError, KeyError, TypeError, IndexError):
                    continue  # a torn or foreign line
                self._lines += 1

    def _apply(self, op: dict) -> None:
        kind = op["op"]
        if kind == "record":
            self._undo.append((str(op["role"]), dict(op["before"]), dict(op["after"])))
            del self._undo[: -self.limit]
            self._redo.clear()
        elif kind == "undo" and self._undo:
            self._redo.append(self._undo.pop())
        elif kind == "redo" and self._redo:
            self._undo.append(self._redo.pop())

    def _log(self, op: dict) -> None:
        if self.path is None:
            return
        self._lines += 1
        if self._lines > 4 * self.limit:  # compact: the stacks as records, then the undos that made the redo stack
            ops = [{"op": "record", "role": r, "before": b, "after": a} for r, b, a in (*self._undo, *reversed(self._redo))]
            ops += [{"op": "undo"}] * len(self._redo)
            atomic_write_text(self.path, "".join(json.dumps(o) + "\n" for o in ops))
            self._lines = len(ops)
            return
        self.path.parent.mkdir(parents=True, exist_ok=True)
        with open(self.path, "a", encoding="utf-8") as f:
            f.write(("\n" if self._torn else "") + json.dumps(op) + "\n")
        self._torn = False

    def record(self, role: str, before: dict, after: dict) -> None:
        if before == after:
            return
        op = {"op": "record", "role": role, "before": copy.deepcopy(before), "after": copy.deepcopy(after)}
        self._apply(op)
        self._log(op)

    def undo(self) -> tuple[str, dict] | None:
        """(role, draft to restore) or None when there is nothing to undo."""
        if not self._undo:
            return None
        self._apply({"op": "undo"})
        self._log({"op": "undo"})
        entry = self._redo[-1]
        return entry[0], copy.deepcopy(entry[1])

    def redo(self) -> tuple[str, dict] | None:
        if not self._redo:
            return None
        self._apply({"op": "redo"})
        self._log({"op": "redo"})
        entry = self._undo[-1]
        return entry[0], copy.deepcopy(entry[2])

    @property
    def can_undo(self) -> bool:
        return bool(self._undo)

    @property
    def can_redo(self) -> bool:
        return bool(self._redo)


# --------------------------------------------------------------------------- the studio


class Studio:
    """One session being edited: the current frame's scene, the template drafts, matching.

    A Studio is one *view* of the session: its own current frame, object, selected keypoint
    and colour mode (one per browser, :meth:`view`), over state all views share: the
    session file, the template drafts, the undo history, the datasets and the scene cache.
    A view starts where the session was last viewed, and writes its moves back there (so a
    restarted server opens where the user was); it never reads another view's moves.

    Args:
        store: the session file.
        extractor: a feature extractor to use instead of building the session's backend
            (tests and benchmarks pass one).
        shared: the view whose shared state this one uses (see :meth:`view`).
        ray: "Match all" matches the episodes the cache lacks one Ray task each
            (:class:`~kdil_studio.fanout.RaySpec`; ``serve --ray``), or here (None).
    """

    def __init__(self, store: SessionStore, extractor: Any = None, shared: Studio | None = None,
                 ray: Any = None) -> None:
        self.store = store
        self.folder = store.folder
        root = shared._root if shared is not None else self
        self._root: Studio = root
        self.ray = ray if shared is None else shared.ray
        if shared is None:
            self.history = History(path=self.folder / STATE_DIR / "history.jsonl")
            self._lock = threading.RLock()
            self._datasets: dict[str, Any] = {}
            self._extractor = extractor
            self._features: FeatureCache | None = None
            self._scenes: OrderedDict[tuple, FrameScene] = OrderedDict()
            self._scenes_lock = threading.Lock()
            self._clusters: dict[tuple[FrameKey, str], int] = {}
            self._views: list[Studio] = []
        else:
            self.history, self._lock, self._datasets = root.history, root._lock, root._datasets
            self._scenes, self._scenes_lock, self._clusters = root._scenes, root._scenes_lock, root._clusters
        with root._lock:
            root._views.append(self)
        self._scene: FrameScene | None = None
        self.scene_cache_size = 12
        """Built scenes kept in memory (a 40k-point scene with D = 32 features is ~6 MB)."""
        self._listeners: list[Callable[[Change], None]] = []
        self.current: dict[str, Any] = {**copy.deepcopy(self.data["current"]),
                                        **{k: self.data["view"][k] for k in PER_VIEW}}
        """This view's dataset, episode, frame, object, selected_keypoint and color_mode."""
        self._open_on_task_dataset()
        self.last_match: Any = None
        """The :class:`~kdil_studio.matching.pipeline.MatchResult` shown (the last :meth:`run_match` or a stored one)."""
        self.last_match_key: FrameKey | None = None
        self.last_match_template: Any = None
        """The :class:`~kdil_studio.template.model.KnowledgeTemplate` :attr:`last_match` matched."""
        self._load_last_match()

    def view(self) -> Studio:
        """A new view of the same session (another browser): its own frame, object and selection."""
        return Studio(self.store, shared=self)

    def close(self) -> None:
        """Forget this view (its browser left); the shared state stays."""
        with self._lock:
            if self in self._root._views:
                self._root._views.remove(self)

    # ---- plumbing

    @property
    def data(self) -> dict[str, Any]:
        """The session dict (read it; change it only through the methods)."""
        return self.store.data

    @property
    def name(self) -> str:
        return self.data["name"]

    @property
    def task(self) -> TaskSpec | None:
        """The session's task, or None when it declares none."""
        return None if self.data["task"] is None else TaskSpec.from_dict(self.data["task"])

    @property
    def cloud(self) -> CloudConfig:
        return CloudConfig.from_dict(self.data["cloud"])

    @property
    def templates_dir(self) -> Path:
        return self.folder / DIR_NAME

    def on_change(self, listener: Callable[[Change], None]) -> None:
        """Call ``listener(change)`` after every change this view sees (:class:`~kdil_studio.studio.events.Change`)."""
        self._listeners.append(listener)

    def _emit(self, what: Change) -> None:
        """Tell this view's listeners; a change of shared state (:attr:`Change.shared`) tells every view's."""
        with self._lock:
            views = list(self._root._views) if what.shared else [self]
        for view in views:
            for listener in list(view._listeners):
                listener(what)

    @property
    def extractor(self) -> Any:
        root = self._root
        if root._extractor is None:
            from kdil_studio.policy.observe import make_extractor

            root._extractor = make_extractor(self.data["backend"], device=self.data["backend"].get("device", "cpu"),
                                             folder=self.folder)
        return root._extractor

    @property
    def features(self) -> FeatureCache:
        root = self._root
        if root._features is None:
            root._features = FeatureCache(self.extractor)
        return root._features

    def backend_dict(self) -> dict[str, Any]:
        b = self.extractor.backend()
        return {"name": b.name, "dim": b.dim, "weights_hash": b.weights_hash}

    def datasets(self) -> list[str]:
        """The session's datasets, relative to its folder: those listed in ``session.json`` and
        every ``*.zarr`` folder inside it, sorted."""
        found = {p.name for p in self.folder.glob("*.zarr") if p.is_dir()}
        return sorted(found | set(self.data["datasets"]))

    def dataset(self, rel: str) -> Any:
        """The open dataset ``rel`` (a path inside the session folder)."""
        from kdil_studio.data.dataset import EpisodeDataset

        with self._lock:
            if rel not in self._datasets:
                if rel not in self.datasets():
                    raise InputError(f"dataset {rel!r} is not in session {self.name}; "
                                     f"datasets: {', '.join(self.datasets()) or 'none'}")
                # Listed datasets may be links to a dataset elsewhere (the session owner put them
                # there); they must still be plain relative names.
                if Path(rel).is_absolute() or ".." in Path(rel).parts:
                    raise InputError(f"dataset path {rel!r} must be relative to the session folder, without '..'")
                path = self.folder / rel
                if not path.exists():
                    raise NotFoundError(f"dataset {rel} does not exist in session {self.name}")
                self._datasets[rel] = EpisodeDataset.open(path)
            return self._datasets[rel]

    def dataset_roots(self) -> list[Path]:
        return [(self.folder / d).resolve() for d in self.datasets()]

    # ---- frame and view

    @property
    def key(self) -> FrameKey | None:
        """This view's frame; None when the session has no dataset."""
        cur = self.current
        ds = cur.get("dataset")
        names = self.datasets()
        if ds not in names:
            ds = self.task_datasets()[0] if names else None  # the file names no dataset of the session
            if ds is None:
                return None
            return FrameKey(ds, 0, 0)
        return FrameKey(ds, int(cur["episode"]), int(cur["frame"]))

    def task_datasets(self) -> list[str]:
        """The session's datasets, those recorded for its task first (:meth:`records_task`), each
        group sorted by name."""
        return sorted(self.datasets(), key=lambda rel: not self.records_task(rel))

    def records_task(self, rel: str) -> bool:
        """True when dataset ``rel`` was recorded for the session's task (episode 0's objects are
        the task's roles); True for every dataset of a session that declares no task."""
        task = self.task
        if task is None:
            return True
        try:
            ds = self.dataset(rel)
            return len(ds) > 0 and ds.episode(0).meta.get("objects") == task.role_names
        except KdilError:
            return False

    def _open_on_task_dataset(self) -> None:
        """Where a view opens: the session's last frame, unless that is no dataset of the session,
        or the session is untouched (no keypoint yet) and it is not a dataset of the task (a new
        session lists its datasets by name: the drawer's before the mug's)."""
        firsts = self.task_datasets()
        ds = self.current.get("dataset")
        if firsts and (ds not in firsts or self._is_fresh() and not self.records_task(ds)):
            self.current.update(dataset=firsts[0], episode=0, frame=0, object=None)

    def _is_fresh(self) -> bool:
        """True while no template of the session has a keypoint (nobody has worked in it yet)."""
        return not any(t["keypoints"] for t in self.data["templates"].values())

    def scene(self) -> FrameScene:
        """The current frame's scene (built on first use)."""
        with self._lock:
            key = self.key
            if key is None:
                raise NotFoundError(f"session {self.name} has no dataset; import recordings with `kdil-studio "
                                    f"import ... --session {self.name}` or generate some with `kdil-studio sim "
                                    f"generate --session {self.name}`")
            if self._scene is None or self._scene.key != key:
                self._scene = self._build(key)
            return self._scene

    def _build(self, key: FrameKey, ensure: bool = True) -> FrameScene:
        cloud = self.cloud
        ck = (key, cloud.key())
        with self._scenes_lock:
            scene = self._scenes.get(ck)
            if scene is not None:
                self._scenes.move_to_end(ck)
        if scene is None:
            ds = self.dataset(key.dataset)
            if not 0 <= key.episode < len(ds):
                raise InputError(f"episode {key.episode} does not exist ({key.dataset} has {len(ds)} episodes)")
            ep = ds.episode(key.episode)
            if not 0 <= key.frame < ep.length:
                raise InputError(f"frame {key.frame} does not exist (episode {key.episode} has {ep.length} frames)")
            built = frame_cloud(ep.frame(key.frame), ep.cameras, cloud, roles=ep.meta.get("objects", ()),
                                features=self.features, key=(key.dataset, key.episode, key.frame))
            scene = FrameScene(key, built)
            with self._scenes_lock:
                self._scenes[ck] = scene
                while len(self._scenes) > self.scene_cache_size:
                    self._scenes.popitem(last=False)
        if ensure:
            self._ensure_templates(self.roles(scene))
        return scene

    def roles(self, scene: FrameScene | None = None) -> list[str]:
        """The roles templates are made for: the task's, or the frame's objects when the session declares no task."""
        task = self.task
        if task is not None:
            return task.role_names
        return (scene or self.scene()).roles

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
        """The scene of any frame, without making it current."""
        with self._lock:
            if self._scene is not None and self._scene.key == key:
                return self._scene
            return self._build(key)

    def _ensure_templates(self, roles: Sequence[str]) -> None:
        missing = [r for r in roles if r not in self.data["templates"]]
        if self.current.get("object") not in roles and roles:
            self.current["object"] = roles[-1]  # the manipulated object: mug, tool, drawer
        if missing:
            def change(d: dict) -> None:
                for r in missing:
                    d["templates"].setdefault(r, fmt.empty_template(r))
            self.store.update(change)

    def set_frame(self, dataset: str | None = None, episode: int | None = None, frame: int | None = None) -> FrameScene:
        """Switch the current frame (any argument left None stays); returns its scene."""
        with self._lock:
            cur = self.key
            ds_name = (cur.dataset if cur is not None else None) if dataset is None else dataset
            if ds_name not in self.datasets():
                raise InputError(f"dataset {ds_name!r} is not in this session; known: {', '.join(self.datasets())}")
            ds = self.dataset(ds_name)
            ep = (cur.episode if dataset is None else 0) if episode is None else int(episode)
            if not 0 <= ep < len(ds):
                raise InputError(f"episode {ep} does not exist ({ds_name} has {len(ds)} episodes)")
            length = ds.episode(ep).length
            fr = (cur.frame if episode is None and dataset is None else 0) if frame is None else int(frame)
            if not 0 <= fr < length:
                raise InputError(f"frame {fr} does not exist (episode {ep} has {length} frames)")
            key = FrameKey(ds_name, ep, fr)
            scene = self._build(key) if self._scene is None or self._scene.key != key else self._scene
            self._scene = scene
            roles = self.roles(scene)
            self.current.update(dataset=ds_name, episode=ep, frame=fr)
            if self.current.get("object") not in roles and roles:
                self.current["object"] = roles[-1]
            self._save_current()
        self._emit(Change.SCENE)
        return scene

    def _save_current(self) -> None:
        """Write this view's frame and object to the session: where the next server opens."""
        cur = {k: self.current[k] for k in ("dataset", "episode", "frame", "object")}
        if self.data["current"] != cur:
            self.store.update(lambda d: d["current"].update(cur))

    def set_cameras(self, names: Sequence[str]) -> None:
        """Fuse only these cameras (names of the dataset's cameras) into the session's cloud."""
        with self._lock:
            if not names:
                raise InputError("select at least one camera")
            self.store.update(lambda d: d["cloud"].__setitem__("cameras", list(names)))
            self._scene = None
            self.scene()
        self._emit(Change.CLOUD)

    def set_view(self, **values: Any) -> None:
        """Change view settings: color_mode, point_size, selected_keypoint, fps_k, fps_weights, fps_seed, camera."""
        unknown = set(values) - set(fmt.DEFAULT_VIEW)
        if unknown:
            raise InputError(f"unknown view setting {sorted(unknown)[0]!r}")
        if "color_mode" in values and values["color_mode"] not in fmt.COLOR_MODES:
            raise InputError(f"color mode must be one of {', '.join(fmt.COLOR_MODES)}")
        try:
            self.store.update(lambda d: d["view"].update(values))
        except KdilError as exc:  # the session format bounds every value
            raise InputError(str(exc)) from None
        mine = {k: v for k, v in values.items() if k in PER_VIEW}
        self.current.update(mine)
        self._emit(Change.VIEW if len(mine) == len(values) else Change.SHARED_VIEW)

    def save_camera(self, position: Sequence[float], look_at: Sequence[float]) -> None:
        """Remember where a browser looks (``view.camera``): a reloaded page or restarted server opens there."""
        cam = {"position": [float(x) for x in position], "look_at": [float(x) for x in look_at]}
        try:
            self.store.update(lambda d: d["view"].__setitem__("camera", cam))
        except KdilError as exc:  # a camera the session format refuses (not finite, too far)
            raise InputError(str(exc)) from None

    @property
    def selected(self) -> int | None:
        """This view's selected keypoint (an index into the current object's draft), or None."""
        return self.current.get("selected_keypoint")

    @property
    def color_mode(self) -> str:
        return self.current["color_mode"]

    def set_object(self, role: str) -> None:
        """Make ``role`` the object this view annotates (its template is the one edited)."""
        roles = self.roles()
        if role not in roles:
            raise InputError(f"object {role!r} is not a role of this session; roles: {', '.join(roles)}")
        self.current["object"] = role
        self._save_current()
        self._emit(Change.VIEW)

    def select_object_at(self, origin: Sequence[float], direction: Sequence[float]) -> str | None:
        """The object under a click ray becomes the one annotated; None when the ray hits no object.

        An object the frame knows by a role's name (segmentation) selects that role; a cluster
        (a frame without segmentation) becomes the current role's points on this frame.
        """
        scene = self.scene()
        i = pick(scene.cloud.points, origin, direction)
        if i is None or scene.labels[i] < 0:
            return None
        found = scene.roles[int(scene.labels[i])]
        if found in self.roles(scene):
            self.set_object(found)
            return found
        with self._lock:
            self._clusters[(scene.key, self.role)] = int(scene.labels[i])
        self._emit(Change.VIEW)
        return self.role

    @property
    def role(self) -> str:
        """The object this view annotates."""
        role = self.current.get("object")
        if role is None or role not in self.roles():
            self._ensure_templates(self.roles(self.scene()))
            role = self.current.get("object")
        if role is None:
            raise NotFoundError("no object to annotate in this frame")
        return role

    def object_mask(self, role: str | None = None) -> np.ndarray:
        """(N,) bool: ``role``'s points (default the current object's) in the current scene: by
        the segmentation, or the cluster picked for it on this frame, else every object point."""
        scene = self.scene()
        role = role or self.role
        if role in scene.roles:
            return scene.object_mask(role)
        cluster = self._clusters.get((scene.key, role))
        return scene.labels == cluster if cluster is not None else scene.labels >= 0

    # ---- template editing

    def draft(self, role: str | None = None) -> dict[str, Any]:
        """The template draft of ``role`` (default: the current object), a copy."""
        role = role or self.role
        return copy.deepcopy(self.data["templates"].get(role, fmt.empty_template(role)))

    def _sync_file(self, role: str, draft: dict[str, Any]) -> None:
        """Rewrite ``templates/<role>.json`` from the draft (removed when it has < 3 keypoints)."""
        write_draft(self.templates_dir, role, draft, self.name)

    def _edit(self, change: Callable[[dict[str, Any]], Any], role: str | None = None) -> Any:
        """Apply ``change(draft)`` to a template draft, record it for undo, save, write its file, notify."""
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
                    tpl.pop("surface", None)
                holder["after"] = copy.deepcopy(tpl)
            self.store.update(apply)
            self.history.record(role, before, holder["after"])
            self._sync_file(role, holder["after"])
        self._emit(Change.TEMPLATE)
        return holder["result"]

    def _check_source(self, tpl: dict[str, Any]) -> None:
        key = self.key
        src = tpl["source"]
        if tpl["keypoints"] and src is not None:
            if "template" in src:
                raise InputError(f"template {tpl['name']!r} was started from {src['template']}, made on another "
                                 "frame; rename, reorder or delete its keypoints, or clear it to annotate this frame")
            if not key.names(src):
                raise InputError(
                    f"template {tpl['name']!r} is built on {src['dataset']} episode {src['episode']} frame "
                    f"{src['frame']}; go to that frame to edit it, or clear it first")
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
            "feature": json_floats(c.features[index]),
            "pixel": [u, v] if has_pixel else None,
            "camera": cam if has_pixel else None,
            "point": int(index),
        }

    def _stamp(self, tpl: dict[str, Any]) -> None:
        """Mark the draft as made on the current frame (keeping its creation time if it already was)."""
        key = self.key
        src = tpl.get("source") or {}
        created = src.get("created") if key.names(src) and tpl["keypoints"] else None
        tpl["source"] = {**key.to_dict(), "created": created or datetime.now(timezone.utc).isoformat(timespec="seconds")}
        tpl["backend"] = self.backend_dict()

    def _record_surface(self, tpl: dict[str, Any], role: str | None = None) -> None:
        """Record the object's surface around the draft's keypoints on the current frame, the one it
        is made on (:func:`~kdil_studio.template.surface.object_surface` of ``role``'s mask, default
        the current object's); none below 3 keypoints. Deleting keypoints keeps it (it is then a
        superset, which aligns as well). None while the draft's ``align_surface`` is false."""
        positions = [kp["position"] for kp in tpl["keypoints"]]
        surface = None
        if len(positions) >= MIN_KEYPOINTS and tpl.get("align_surface", True):
            surface = object_surface(self.scene().cloud.points, self.object_mask(role), np.asarray(positions))
        if surface is None:
            tpl.pop("surface", None)
        else:
            tpl["surface"] = [json_floats(p) for p in surface]

    @staticmethod
    def _free_name(tpl: dict[str, Any]) -> str:
        used = {kp["name"] for kp in tpl["keypoints"]}
        i = len(tpl["keypoints"])
        while f"kp{i:02d}" in used:
            i += 1
        return f"kp{i:02d}"

    def add_keypoint(self, point_index: int, name: str | None = None, role: str | None = None) -> int:
        """Add the current scene's point ``point_index`` as a keypoint of ``role`` (default the current
        object); returns its position in the list."""
        scene = self.scene()
        if isinstance(point_index, bool) or not isinstance(point_index, (int, np.integer)) \
                or not 0 <= point_index < len(scene.cloud):
            raise InputError(f"point {point_index!r} does not exist (the cloud has {len(scene.cloud)} points)")
        if name is not None:
            name = _keypoint_name(name)

        def change(tpl: dict) -> int:
            self._check_source(tpl)
            if len(tpl["keypoints"]) >= fmt.LIMITS["keypoints"]:
                raise InputError(f"a template holds at most {fmt.LIMITS['keypoints']} keypoints")
            kp_name = name or self._free_name(tpl)
            if any(kp["name"] == kp_name for kp in tpl["keypoints"]):
                raise InputError(f"keypoint name {kp_name!r} is already used")
            self._stamp(tpl)
            tpl["keypoints"].append(self._keypoint(scene, int(point_index), kp_name))
            self._record_surface(tpl, role)
            return len(tpl["keypoints"]) - 1
        return self._edit(change, role=role)

    def add_keypoint_at(self, origin: Sequence[float], direction: Sequence[float], role: str | None = None) -> int | None:
        """Add a keypoint at the point of object ``role`` (default the current one) nearest the click
        ray; None when the ray hits none of its points (a click on the table, the background or
        another object adds nothing)."""
        role = role or self.role
        idx = np.flatnonzero(self.object_mask(role))
        i = pick(self.scene().cloud.points[idx], origin, direction)
        return None if i is None else self.add_keypoint(int(idx[i]), role=role)

    def add_view(self, point_index: int, i: int, role: str | None = None, expect: str | None = None) -> int:
        """Record the current scene's point ``point_index`` as keypoint ``i`` seen on this frame: the
        template's feature for ``i`` becomes the mean of its own and its views'
        (:func:`~kdil_studio.session.templates.draft_feature`). A frame holds one view per keypoint
        (a second click replaces it); the template's own frame holds none. Returns ``i``'s position."""
        scene = self.scene()
        if isinstance(point_index, bool) or not isinstance(point_index, (int, np.integer)) \
                or not 0 <= point_index < len(scene.cloud):
            raise InputError(f"point {point_index!r} does not exist (the cloud has {len(scene.cloud)} points)")
        key = self.key

        def change(tpl: dict) -> int:
            k = self._index(tpl, i, expect)
            kp = tpl["keypoints"][k]
            if key.names(tpl["source"] or {}):
                raise InputError(f"this is the frame template {tpl['name']!r} is made on; a view is the same point "
                                 "clicked on another frame (another episode shows it from another side)")
            if tpl.get("backend") != self.backend_dict():
                raise InputError(f"template {tpl['name']!r} was made with another feature backend; its views must "
                                 "come from the same one")
            views = [v for v in kp.get("views", []) if not key.names(v)]
            if kp.get("prior_views", 1) + len(views) + 1 > MAX_VIEWS:
                raise InputError(f"keypoint {kp['name']!r} already averages {MAX_VIEWS} views")
            views.append(_view(key, scene, int(point_index)))
            kp["views"] = views
            return k
        return self._edit(change, role=role)

    def add_views_by_matching(self, count: int = MATCHED_VIEWS, role: str | None = None) -> list[FrameKey]:
        """Give ``role``'s template (default the current object's) views without clicks: match it on the
        first frame of ``count`` training episodes other than its own (spread over the session's; never a
        held-out one) and record each keypoint matched onto a point there as a view of it on that frame,
        as :meth:`add_view` records a click (replacing that frame's earlier view). A frame where coarse
        matching fails gives none. Worth it for a template whose surface fine matching aligns: the
        matched points are then placed by the object's shape, not by the biased features alone
        (docs/appearance.md, section 5i). Returns the frames that gave views; check them there.

        Raises:
            InputError: ``count`` outside [1, 16], no template file yet, or no other training episode.
        """
        from kdil_studio.matching.pipeline import match
        from kdil_studio.session.task import EpisodeRef, Split
        from kdil_studio.template.model import FeatureBackend

        if isinstance(count, bool) or not isinstance(count, int) or not 1 <= count <= 16:
            raise InputError(f"the number of episodes must be in [1, 16], got {count!r}")
        role = role or self.role
        template = self.template(role)
        src = self.draft(role).get("source") or {}
        split = Split.from_dict(self.data["split"])
        episodes = [(rel, e) for ds, rel, e in self.match_episodes()
                    if (rel, e) != (src.get("dataset"), src.get("episode"))
                    and not split.holds_out(EpisodeRef(rel, e), ds.episode(e).meta)]
        if not episodes:
            raise InputError("the session has no other training episode to match the template on")
        picked = sorted({int(round(x)) for x in np.linspace(0, len(episodes) - 1, min(count, len(episodes)))})
        backend = FeatureBackend(**self.backend_dict())
        found: list[tuple[FrameKey, list[dict[str, Any] | None]]] = []
        for rel, e in (episodes[j] for j in picked):
            key = FrameKey(rel, e, 0)
            scene = self._build(key)
            result = match(template, self._match_cloud(scene), backend=backend)
            if not result.ok:
                continue
            found.append((key, [None if index < 0 else _view(key, scene, nearest_point(scene.cloud.points, position))
                                 for position, index in zip(result.positions, result.point_index)]))

        def change(tpl: dict) -> None:
            if tpl.get("backend") != self.backend_dict():
                raise InputError(f"template {tpl['name']!r} was made with another feature backend; its views must "
                                 "come from the same one")
            if [kp["name"] for kp in tpl["keypoints"]] != template.names:
                raise InputError(f"template {tpl['name']!r} changed while it was matched; try again")
            for k, kp in enumerate(tpl["keypoints"]):
                views = [v for v in kp.get("views", []) if not any(key.names(v) for key, _ in found)]
                views += [vs[k] for _, vs in found if vs[k] is not None]
                if kp.get("prior_views", 1) + len(views) > MAX_VIEWS:
                    raise InputError(f"keypoint {kp['name']!r} would average more than {MAX_VIEWS} views")
                if views:
                    kp["views"] = views
        if found:
            self._edit(change, role=role)
        return [key for key, _ in found]

    def add_view_at(self, origin: Sequence[float], direction: Sequence[float], i: int, role: str | None = None,
                    expect: str | None = None) -> int | None:
        """:meth:`add_view` at the point of object ``role`` nearest the click ray; None when the ray
        hits none of its points."""
        role = role or self.role
        idx = np.flatnonzero(self.object_mask(role))
        j = pick(self.scene().cloud.points[idx], origin, direction)
        return None if j is None else self.add_view(int(idx[j]), i, role=role, expect=expect)

    def drop_views(self, i: int, role: str | None = None, expect: str | None = None) -> int:
        """Forget keypoint ``i``'s views (its feature is its own frame's again); returns how many there were."""
        def change(tpl: dict) -> int:
            return len(tpl["keypoints"][self._index(tpl, i, expect)].pop("views", []))
        return self._edit(change, role=role)

    def _index(self, tpl: dict, i: int, expect: str | None = None) -> int:
        """The position of the keypoint an edit targets: ``i``, or, with ``expect`` (the name the
        editor saw at ``i``), wherever the keypoint of that name is now (another browser may have
        reordered); InputError when it no longer exists."""
        n = len(tpl["keypoints"])
        if isinstance(i, bool) or not isinstance(i, (int, np.integer)) or not 0 <= i < max(n, 1) and expect is None:
            raise InputError(f"keypoint {i!r} does not exist (the template has {n})")
        if expect is not None:
            names = [kp["name"] for kp in tpl["keypoints"]]
            if not (0 <= i < n and names[i] == expect):
                if expect not in names:
                    raise InputError(f"keypoint {expect!r} no longer exists in {tpl['name']!r} (changed meanwhile, "
                                     "perhaps in another browser); select a keypoint again")
                return names.index(expect)
        if not 0 <= i < n:
            raise InputError(f"keypoint {i!r} does not exist (the template has {n})")
        return int(i)

    def rename_keypoint(self, i: int, name: str, role: str | None = None, expect: str | None = None) -> None:
        """Rename keypoint ``i`` of ``role`` (default the current object); ``expect``: see :meth:`_index`."""
        name = _keypoint_name(name)

        def change(tpl: dict) -> None:
            k = self._index(tpl, i, expect)
            if any(kp["name"] == name for j, kp in enumerate(tpl["keypoints"]) if j != k):
                raise InputError(f"keypoint name {name!r} is already used")
            tpl["keypoints"][k]["name"] = name
        self._edit(change, role=role)

    def set_part(self, i: int, part: str | None, role: str | None = None, expect: str | None = None) -> None:
        """Put keypoint ``i`` in ``part`` (None or blank: in no part); keypoints sharing a part keep
        the template's rotation in fine matching but scale and move on their own
        (:attr:`kdil_studio.template.model.Keypoint.part`); ``expect``: see :meth:`_index`."""
        part = part.strip() if isinstance(part, str) else part
        part = check_name(part, "a part name") if part else None

        def change(tpl: dict) -> None:
            kp = tpl["keypoints"][self._index(tpl, i, expect)]
            if part is None:
                kp.pop("part", None)
            else:
                kp["part"] = part
        self._edit(change, role=role)

    def delete_keypoint(self, i: int, role: str | None = None, expect: str | None = None) -> None:
        self._edit(lambda tpl: tpl["keypoints"].pop(self._index(tpl, i, expect)), role=role)

    def reorder_keypoint(self, i: int, j: int, role: str | None = None, expect: str | None = None) -> int:
        """Move keypoint ``i`` to position ``j`` (the order is the policy's input order); returns ``j``."""
        def change(tpl: dict) -> int:
            k = self._index(tpl, i, expect)
            self._index(tpl, j)
            tpl["keypoints"].insert(j, tpl["keypoints"].pop(k))
            return j
        return self._edit(change, role=role)

    def move_keypoint(self, i: int, position: Sequence[float], role: str | None = None,
                      expect: str | None = None) -> int:
        """Move keypoint ``i`` to the cloud point nearest ``position`` (snap); returns that point's index.
        Its part stays; its views, clicks of the point it was, are dropped (undo brings them back)."""
        scene = self.scene()
        p = nearest_point(scene.cloud.points, position)

        def change(tpl: dict) -> int:
            k = self._index(tpl, i, expect)
            self._check_source(tpl)
            part = tpl["keypoints"][k].get("part")
            tpl["keypoints"][k] = self._keypoint(scene, p, tpl["keypoints"][k]["name"])
            if part is not None:
                tpl["keypoints"][k]["part"] = part
            self._record_surface(tpl, role)
            return p
        return self._edit(change, role=role)

    def set_align_surface(self, on: bool, role: str | None = None) -> None:
        """Whether ``role``'s template (default the current object's) records its object's surface,
        which fine matching then aligns (docs/studio.md). Off drops the surface: for a template used on
        other instances of its category, whose shapes it is not. On records it again, on the draft's frame.

        Raises:
            InputError: ``on`` not a bool; turned on away from the frame the draft is made on.
        """
        if not isinstance(on, bool):
            raise InputError(f"align surface must be true or false, got {on!r}")

        def change(tpl: dict) -> None:
            if on:
                self._check_source(tpl)
                tpl.pop("align_surface", None)
                self._record_surface(tpl, role)
            else:
                tpl["align_surface"] = False
                tpl.pop("surface", None)
        self._edit(change, role=role)

    def clear_template(self, role: str | None = None) -> None:
        self._edit(lambda tpl: tpl["keypoints"].clear(), role=role)

    def rename_template(self, name: str, role: str | None = None) -> None:
        name = check_name(name.strip() if isinstance(name, str) else name, "template name")
        self._edit(lambda tpl: tpl.__setitem__("name", name), role=role)

    def sample(self, k: int | None = None, weights: Sequence[float] | None = None, seed: int | None = None) -> list[int]:
        """Replace the current object's keypoints by FPS over position + color + feature inside its mask."""
        from kdil_studio.template.sampling import sample_keypoints

        view = self.data["view"]
        k = int(view["fps_k"] if k is None else k)
        if not 3 <= k <= fmt.LIMITS["fps_k"]:
            raise InputError(f"K must be in [3, {fmt.LIMITS['fps_k']}], got {k}")
        weights = tuple(float(w) for w in (view["fps_weights"] if weights is None else weights))
        seed = int(view["fps_seed"] if seed is None else seed)
        if not 0 <= seed <= fmt.LIMITS["seed"]:
            raise InputError(f"the FPS seed must be in [0, {fmt.LIMITS['seed']}], got {seed}")
        scene = self.scene()
        mask = self.object_mask()
        if not mask.any():
            raise InputError(f"object {self.role!r} has no points in this frame; pick another frame or camera")
        picked = sample_keypoints(scene.cloud, k, mask=mask, weights=weights, seed=seed)

        def change(tpl: dict) -> list[int]:
            backend = self.backend_dict()
            if tpl["keypoints"] and tpl.get("backend") not in (None, backend):
                raise InputError(f"template {tpl['name']!r} was made with another feature backend; clear it first")
            tpl["keypoints"] = []
            self._stamp(tpl)
            tpl["keypoints"] = [self._keypoint(scene, int(p), f"kp{j:02d}") for j, p in enumerate(picked)]
            self._record_surface(tpl)
            return [int(p) for p in picked]
        out = self._edit(change)
        self.store.update(lambda d: d["view"].update(fps_k=k, fps_weights=list(weights), fps_seed=seed))
        return out

    def start_from_template(self, name: str | None = None, role: str | None = None) -> None:
        """Replace a role's draft (default the current object's) by the shipped template ``name``
        (default the role's name); its keypoints can then be renamed, reordered, deleted."""
        from kdil_studio.template.packaged import load_shipped

        role = role or self.role
        name = name or role
        template = load_shipped(name)
        backend = self.backend_dict()
        if {"name": template.backend.name, "dim": template.backend.dim,
                "weights_hash": template.backend.weights_hash} != backend:
            raise InputError(f"the shipped {name} template was made with {template.backend.name} weights "
                             f"{template.backend.weights_hash[:19]}…; this session's features are {backend['name']} "
                             f"weights {backend['weights_hash'][:19]}…")
        draft = draft_from_template(template, f"shipped:{name}.json")

        def change(tpl: dict) -> None:
            tpl.clear()
            tpl.update(draft)
        self._edit(change, role=role)

    def undo(self) -> bool:
        """Restore the draft before the last edit; False with nothing to undo."""
        return self._restore(self.history.undo)

    def redo(self) -> bool:
        """Apply the last undone edit again; False with nothing to redo."""
        return self._restore(self.history.redo)

    def _restore(self, step: Callable[[], tuple[str, dict] | None]) -> bool:
        """Take a history ``step`` and save the draft it gives, under the edit lock: another
        client's edit that is saved but not yet recorded finishes first, and cannot clear the
        redo stack between the step and its draft."""
        with self._lock:
            entry = step()
            if entry is None:
                return False
            role, draft = entry
            self.store.update(lambda d: d["templates"].__setitem__(role, draft))
            self._sync_file(role, draft)
        self._emit(Change.TEMPLATE)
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
        raise NotFoundError(f"no template {name!r} in session {self.name}; templates: "
                            + ", ".join(f"{t['name']} ({r})" for r, t in tpls.items()))

    def template(self, role: str | None = None) -> Any:
        """The draft of ``role`` as a validated :class:`~kdil_studio.template.model.KnowledgeTemplate`."""
        role = role or self.role
        return draft_template(self.draft(role), role, self.name)

    def templates_status(self) -> list[dict[str, Any]]:
        """Per role: ``{"role", "name", "keypoints", "sha256" (None without a file), "in_sync"}``:
        what a training run would use, and whether the file holds the draft."""
        out = []
        for role in self.roles():
            draft = self.data["templates"].get(role, fmt.empty_template(role))
            path = template_path(self.templates_dir, role)
            has = path.is_file()
            out.append({"role": role, "name": draft["name"], "keypoints": len(draft["keypoints"]),
                        "sha256": file_hash(path) if has else None,
                        "in_sync": has and same_template(draft, path) or (not has and len(draft["keypoints"]) < 3)})
        return out

    def export(self, name: str | None = None, out: str | Path | None = None, confined: bool = True) -> Path:
        """Write a copy of a template (draft ``name`` or the current object's), validated by reading it back.

        The UI (``confined``) writes only ``templates/exports/<template name>.json`` inside the
        session; ``out`` (the command line's): a folder (``<template name>.json`` inside) or a
        ``.json`` path; default the session's ``templates/exports/``.
        """
        from kdil_studio.template.model import KnowledgeTemplate

        role = self.find_draft(name) if name else self.role
        template = self.template(role)
        file_name = f"{check_name(template.name, 'template name')}.json"
        if confined:
            if out is not None:
                raise InputError("the studio exports only into the session's templates/exports/ folder")
            target = confine(self.folder, f"{DIR_NAME}/{EXPORTS}/{file_name}")
        else:
            target = self.templates_dir / EXPORTS if out is None else Path(out)
            if target.suffix != ".json":
                target = target / file_name
            _check_export_target(target)
        template.save(target)
        KnowledgeTemplate.load(target)  # the file on disk validates
        return target

    # ---- inspect

    def heatmap(self, keypoint: int | None = None, role: str | None = None) -> np.ndarray:
        """(N,) float32 similarity in [0, 1] of the current cloud to a template keypoint's feature."""
        from kdil_studio.features.similarity import similarity

        tpl = self.draft(role)
        i = self.selected if keypoint is None else keypoint
        if i is None or not 0 <= i < len(tpl["keypoints"]):
            raise InputError("select a template keypoint first (the heatmap shows how much each point looks like it)")
        scene = self.scene()
        if tpl.get("backend") not in (None, self.backend_dict()):
            raise InputError(f"template {tpl['name']!r} has features of another backend than this cloud")
        return similarity(np.asarray(tpl["keypoints"][i]["feature"], np.float32), scene.cloud.features)

    def run_match(self, method: str = "fine", seed: int = 0, role: str | None = None) -> Any:
        """Match the current object's template on the current frame's object points (the cloud
        training matches in); keeps and returns the MatchResult."""
        from kdil_studio.matching.pipeline import match
        from kdil_studio.template.model import FeatureBackend

        template = self.template(role)
        scene = self.scene()
        result = match(template, self._match_cloud(scene), method=method, seed=seed,
                       backend=FeatureBackend(**self.backend_dict()))
        self._show(result, scene.key, template)
        return result

    def _match_cloud(self, scene: FrameScene) -> Any:
        """The cloud training matches in on ``scene``'s frame: the shown cloud's object points
        (the same bit for bit), or with ``cloud.feature_crop`` set the frame's own matching
        cloud, whose features come from the windows around the objects."""
        cloud = self.cloud
        if cloud.feature_crop is None:
            return scene.scene.match_cloud()
        key = scene.key
        ep = self.dataset(key.dataset).episode(key.episode)
        return frame_cloud(ep.frame(key.frame), ep.cameras, cloud, roles=ep.meta.get("objects", ()),
                           features=self.features, key=(key.dataset, key.episode, key.frame),
                           object_features=True).match_cloud()

    def _show(self, result: Any, key: FrameKey, template: Any) -> None:
        with self._lock:
            self.last_match, self.last_match_key, self.last_match_template = result, key, template
            atomic_write_json(self.folder / STATE_DIR / "last_match.json",
                              {"key": {"dataset": key.dataset, "episode": key.episode, "frame": key.frame},
                               "template": template.to_dict(), "result": result.to_dict()})
        self._emit(Change.MATCH)

    def _load_last_match(self) -> None:
        """Show again the match result shown last (``studio/last_match.json``), if it reads back."""
        from kdil_studio.matching.pipeline import MatchResult
        from kdil_studio.template.model import KnowledgeTemplate

        path = self.folder / STATE_DIR / "last_match.json"
        if not path.is_file():
            return
        try:
            data = read_json(path, "last match")
            key = FrameKey(str(data["key"]["dataset"]), int(data["key"]["episode"]), int(data["key"]["frame"]))
            template = KnowledgeTemplate.from_dict(data["template"])
            result = MatchResult.from_dict(data["result"])
        except (KdilError, KeyError, TypeError, ValueError):
            return  # a stale or damaged file: show nothing rather than something wrong
        if len(result.positions) == len(template.keypoints):
            self.last_match, self.last_match_key, self.last_match_template = result, key, template

    def truth(self, key: FrameKey | None = None, template: Any = None, role: str | None = None) -> np.ndarray | None:
        """(K, 3) float32 where ``template``'s keypoints truly are on frame ``key`` (defaults: the shown
        match), metres; None when the dataset cannot say.

        Known where both the template's source frame and ``key`` record ``object_pose`` (the
        simulator does) and the object is the same rigid body: the same episode, or an episode
        of the same instance with the same parameters (then only for the manipulated object).
        Each keypoint is carried from its source frame by the object's pose change.
        """
        key = key or self.last_match_key
        template = template or self.last_match_template
        role = role or self.role
        draft = self.draft(role)
        src = draft.get("source") or {}
        if key is None or template is None or "dataset" not in src or len(draft["keypoints"]) != len(template.names) \
                or not np.allclose([kp["position"] for kp in draft["keypoints"]], template.positions, atol=1e-6):
            return None  # the draft (whose source frame is known) is not the template matched
        try:
            src_ds, dst_ds = self.dataset(src["dataset"]), self.dataset(key.dataset)
            if "object_pose" not in src_ds.keys or "object_pose" not in dst_ds.keys:
                return None
            src_ep, dst_ep = src_ds.episode(int(src["episode"])), dst_ds.episode(key.episode)
            src_meta, dst_meta = src_ep.meta, dst_ep.meta
            objects = src_meta.get("objects") or []
            if role not in objects or dst_meta.get("objects") != objects:
                return None
            same_body = (src["dataset"], int(src["episode"])) == (key.dataset, key.episode) or (
                role == objects[-1] and src_meta.get("instance") is not None
                and (src_meta.get("instance"), src_meta.get("params")) == (dst_meta.get("instance"), dst_meta.get("params")))
            if not same_body:
                return None
            j = objects.index(role)
            t_src = src_ep.array("object_pose")[int(src["frame"]), j].astype(np.float64)
            t_dst = dst_ep.array("object_pose")[key.frame, j].astype(np.float64)
        except (KdilError, IndexError, ValueError):
            return None
        rel = t_dst @ np.linalg.inv(t_src)
        pts = np.asarray(template.positions, np.float64)
        return (pts @ rel[:3, :3].T + rel[:3, 3]).astype(np.float32)

    def matcher(self, roles: Sequence[str] | None = None) -> DatasetMatcher:
        """The dataset matcher of ``roles`` (default all) over the session's template files, cache
        and cloud: the one ``kdil-studio train --obs fine`` uses."""
        from kdil_studio.session.templates import load_templates, template_hashes

        roles = list(self.roles() if roles is None else roles)
        templates = load_templates(self.templates_dir, roles)
        return DatasetMatcher(dict(zip(roles, templates)), template_hashes(self.templates_dir, roles), self.cloud,
                              self.extractor, method="fine", seed=0, cache_dir=self.folder / "matches")

    def match_episodes(self) -> list[tuple[Any, str, int]]:
        """``(dataset, name, episode)`` of every episode "Match all" visits: the task's (every
        episode whose recorded objects, when recorded, are the task's roles), else all."""
        task, out = self.task, []
        for rel in self.datasets():
            ds = self.dataset(rel)
            for e in range(len(ds)):
                objects = ds.episode(e).meta.get("objects")
                if task is None or objects is None or objects == task.role_names:
                    out.append((ds, rel, e))
        return out

    def match_all(self, role: str | None = None, progress: Callable[[int, int], None] | None = None,
                  cached_only: bool = False) -> dict[str, Any]:
        """Match ``role``'s template (default the current object's) on the first frame of every
        episode (:meth:`match_episodes`) through the session's matches cache, as training does.

        ``cached_only`` reports only what the cache already holds (a restarted server's table).
        Otherwise the episodes the cache lacks are matched here, or one Ray task each when the
        studio has a ``ray`` spec (:meth:`~kdil_studio.matching.dataset.DatasetMatcher.match_episodes`).
        Returns ``{"role", "template" (the file's KnowledgeTemplate), "sha256", "rows": [{"dataset",
        "episode", "frame", "ok", "inliers", "keypoints", "inferred", "failure", "result"}], "count", "failures"}``.
        """
        role = role or self.role
        if not template_path(self.templates_dir, role).is_file():
            raise InputError(f"role {role!r} has no template yet (at least 3 keypoints); annotate it first")
        matcher = self.matcher([role])
        jobs = self.match_episodes()
        if cached_only:
            found = []
            for ds, rel, e in jobs:
                hit = matcher.cached(role, rel, e, 0, _identity(ds, e))
                if hit is not None:
                    found.append(FrameMatch(rel, e, 0, (role,), (hit,)))
                    if progress is not None:
                        progress(len(found), len(jobs))
        else:
            found = matcher.match_episodes(jobs, 0, progress, ray=self.ray)
        rows = []
        for fm in found:
            (result,) = fm.results
            rows.append({"dataset": fm.dataset, "episode": fm.episode, "frame": fm.frame, "ok": result.ok,
                         "inliers": int(result.inliers.sum()), "keypoints": len(result.status),
                         "inferred": sum(s.value == "inferred" for s in result.status), "failure": failure(result),
                         "result": result})
        out = {"role": role, "template": matcher.templates[role], "sha256": matcher.hashes[role], "rows": rows, "count": len(rows), "failures": sum(r["failure"] is not None for r in rows)}
        if not cached_only:
            self._emit(Change.MATCH)
        return out

    def show_stored(self, row: dict[str, Any], template: Any) -> None:
        """Show a stored match (a "Match all" row, or one a run trained on) on its frame."""
        key = FrameKey(row["dataset"], int(row["episode"]), int(row["frame"]))
        self.set_frame(key.dataset, key.episode, key.frame)
        self._show(row["result"], key, template)

    def run_matches(self, run: str) -> dict[str, Any]:
        """The first-frame matches run ``runs/<run>`` trained (and was evaluated) on, with its templates:
        ``{"run", "source", "roles", "templates": {role: KnowledgeTemplate}, "rows": [{dataset, episode, frame,
        results: {role: MatchResult}}]}``."""
        from kdil_studio.matching.pipeline import MatchResult
        from kdil_studio.policy.run import TEMPLATES, read_run_info
        from kdil_studio.session.templates import load_templates

        run_dir = confine(self.folder, f"runs/{check_name(run, 'run name')}")
        info = read_run_info(run_dir)
        path = run_dir / "matches.json"
        if not path.is_file():
            raise NotFoundError(f"run {run} kept no matches (an oracle run, or trained before runs kept them)")
        data = json.loads(path.read_text())
        rows = [{**r, "results": {role: MatchResult.from_dict(d) for role, d in r["results"].items()}}
                for r in data["episodes"]]
        templates = dict(zip(info["roles"], load_templates(run_dir / TEMPLATES, info["roles"])))
        return {"run": run, "source": data["source"], "roles": info["roles"], "templates": templates, "rows": rows}


def _check_export_target(target: Path) -> None:
    """Refuse an export path that could damage a session or a dataset: a session file, anything
    inside a dataset (``*.zarr``), anything inside a session folder (one holding ``session.json``)
    but outside its ``templates/`` folder, or an existing file that does not read as a knowledge
    template. Folders of the user's own, outside every session, are theirs to export into."""
    from kdil_studio.template.model import KnowledgeTemplate

    resolved = target.resolve()
    if any(p.suffix == ".zarr" for p in (resolved, *resolved.parents)):
        raise InputError(f"{target} is inside a dataset (a .zarr folder); export somewhere else")
    if resolved.name in (fmt.FILE_NAME, ".session.lock"):
        raise InputError(f"{target} is a session file; export somewhere else")
    for folder in resolved.parents:
        if (folder / fmt.FILE_NAME).is_file() and not resolved.is_relative_to(folder / DIR_NAME):
            raise InputError(f"{target} is inside session {folder} but not in its {DIR_NAME}/ folder; "
                             f"export into {folder / DIR_NAME / EXPORTS} or outside the session")
    if resolved.exists():
        if not resolved.is_file():
            raise InputError(f"{target} exists and is not a file")
        try:
            KnowledgeTemplate.load(resolved)
        except KdilError:
            raise InputError(f"{target} exists and is not a knowledge template; refusing to overwrite it") from None


def _view(key: FrameKey, scene: FrameScene, point: int) -> dict[str, Any]:
    """A keypoint's view in a draft: ``scene``'s point ``point`` on frame ``key`` (its position, metres,
    and its feature)."""
    c = scene.cloud
    return {**key.to_dict(), "point": point, "position": [float(x) for x in c.points[point]],
            "feature": json_floats(c.features[point])}


def _identity(ds: Any, episode: int) -> str:
    from kdil_studio.matching.dataset import episode_identity

    return episode_identity(ds.episode(episode).meta)


def _keypoint_name(name: Any) -> str:
    """A keypoint name typed by a user, stripped; InputError unless 1-64 printable characters."""
    if not isinstance(name, str) or not name.strip():
        raise InputError("a keypoint name must not be empty")
    name = name.strip()
    if len(name) > fmt.LIMITS["name"] or not name.isprintable():
        raise InputError(f"a keypoint name has at most {fmt.LIMITS['name']} printable characters")
    return name
