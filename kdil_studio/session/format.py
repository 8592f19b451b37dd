"""The session file ``sessions/<name>/session.json``, ``schema_version`` 2 (version 1 is migrated on read).

One JSON object, written atomically on every change (:mod:`kdil_studio.session.store`)::

    {"schema_version": 2, "name": "demo", "revision": 12,
     "task": null | {"name": "mug", "roles": [{"name": "coaster", "yaw_symmetric": true},
                                               {"name": "mug", "yaw_symmetric": false}],
                     "state_layout": "tcp_pos_rot6d_gripper", "simulator": "mug" | null},
     "split": {"held_out_episodes": [{"dataset": "a.zarr", "episode": 3}], "held_out_instances": [...]},
     "datasets": ["mug_seen.zarr", ...],          # relative to the session folder (every *.zarr
                                                  # in the folder belongs to the session as well)
     "backend": {"name": "kdil-dense", "weights": null | "path", "device": "cpu"},
     "cloud": {"workspace": {"lower": [x, y, z], "upper": [x, y, z]}, "voxel": 0.004,
               "cameras": ["front", "side"] | [], "table": "auto",
               "pixel_stride": 2, "feature_crop": 32},                # CloudConfig; the last two optional
     "current": {"dataset": "mug_seen.zarr", "episode": 0, "frame": 0, "object": "mug"},
     "templates": {"<role>": {"name": "mug", "source": null | {"dataset", "episode", "frame", "created"}
                                                        | {"template": "shipped:mug.json", "created"},
                              "backend": null | {"name", "dim", "weights_hash"},
                              "keypoints": [{"name", "position": [3], "feature": [D],
                                             "pixel": [u, v] | null, "camera": int | null,
                                             "point": int | null, "part": "rim",   # part optional
                                             "prior_views": 8,                     # optional
                                             "views": [{"dataset", "episode", "frame", "point",
                                                        "position": [3], "feature": [D]}]}]}},  # optional
     "view": {"color_mode": "rgb" | "pca" | "similarity", "point_size": 0.004,
              "selected_keypoint": null | int, "fps_k": 8, "fps_weights": [1, 0.5, 1], "fps_seed": 0,
              "camera": null | {"position": [3], "look_at": [3]}}}

A keypoint's ``views`` are the same point clicked on other frames (the studio's *Add view*);
its template feature is their mean with its own (``prior_views``: how many observations its own
feature already averages, for a draft started from a template file; see
:func:`kdil_studio.session.templates.draft_feature`).

``task`` (:class:`~kdil_studio.session.task.TaskSpec`) is null until the session declares
one (``kdil-studio session new``, a simulator preset, or ``train --task`` on a session
migrated from version 1). ``templates`` holds the studio's drafts; the files matching
and training read are ``templates/<role>.json`` beside this one
(:mod:`kdil_studio.session.templates`).

Version 1 (before the session owned its task) kept ``cameras``, ``workspace`` and
``voxel_size`` at the top level and a ``matches`` map; :func:`migrate` moves the first
three into ``cloud`` and drops ``matches`` (match results live in the matches cache now).

Every user-supplied value is bounded where it enters (:data:`LIMITS`): names are short,
numbers finite and of plausible size, lists of bounded length.
"""

from __future__ import annotations

import copy
import math
from pathlib import Path
from typing import Any

from kdil_studio.errors import FormatError, InputError
from kdil_studio.geometry.scene import CloudConfig
from kdil_studio.io import read_json
from kdil_studio.session.task import Split, TaskSpec, check_name
from kdil_studio.template.model import MAX_SURFACE, MAX_VIEWS

SCHEMA_VERSION = 2
"""The session file version this code writes."""
READABLE_VERSIONS = (1, 2)
"""Versions this code reads (1 is migrated)."""
FILE_NAME = "session.json"
"""Name of the session file inside ``sessions/<name>/``."""
COLOR_MODES = ("rgb", "pca", "similarity")
"""How the cloud can be coloured."""
DEFAULT_CLOUD = {"workspace": {"lower": [0.25, -0.38, -0.005], "upper": [0.80, 0.38, 0.35]}, "voxel": 0.004,
                 "cameras": [], "table": "auto"}
"""Cloud of a new session that names none, metres: the simulated rig's objects (x 0.35-0.70,
y -0.25-0.25) plus 10 cm, from the table top (z = 0) to 35 cm above it; ~30-40k points for
two 640x480 cameras at 4 mm voxels. The simulator presets set their own (:mod:`kdil_studio.sim.presets`)."""
DEFAULT_VIEW = {
    "color_mode": "rgb",
    "point_size": 0.004,
    "selected_keypoint": None,
    "fps_k": 8,
    "fps_weights": [1.0, 0.5, 1.0],
    "fps_seed": 0,
    "camera": None,
}
LIMITS = {"name": 64, "datasets": 256, "path": 255, "keypoints": 64, "feature_dim": 4096, "abs": 1e6,
          "fps_k": 64, "seed": 2**31 - 1}
"""Bounds on user-supplied values: text lengths, list lengths, the magnitude of a number."""


def new_session(name: str, datasets: list[str], backend: dict[str, Any] | None = None,
                cloud: CloudConfig | None = None, task: TaskSpec | None = None,
                split: Split | None = None) -> dict[str, Any]:
    """A fresh session dict (``datasets`` relative to the session folder)."""
    return {
        "schema_version": SCHEMA_VERSION,
        "name": name,
        "revision": 0,
        "task": None if task is None else task.to_dict(),
        "split": (split or Split()).to_dict(),
        "datasets": list(datasets),
        "backend": dict(backend or {"name": "kdil-dense", "weights": None, "device": "cpu"}),
        "cloud": copy.deepcopy(DEFAULT_CLOUD) if cloud is None else cloud.to_dict(),
        "current": {"dataset": datasets[0] if datasets else None, "episode": 0, "frame": 0, "object": None},
        "templates": {},
        "view": copy.deepcopy(DEFAULT_VIEW),
    }


def empty_template(name: str) -> dict[str, Any]:
    """The draft of a template with no keypoints yet."""
    return {"name": name, "source": None, "backend": None, "keypoints": []}


def load_session(path: Path) -> dict[str, Any]:
    """Read, migrate and validate ``path`` (a session.json); FormatError names the bad field."""
    data = read_json(path, "session file")
    try:
        return validate(migrate(data))
    except FormatError as e:
        raise FormatError(f"{path}: {e}") from None


def migrate(data: Any) -> Any:
    """A version-1 session dict in version 2's form (module docstring); others unchanged."""
    if not isinstance(data, dict) or data.get("schema_version") != 1:
        return data
    out = {k: copy.deepcopy(v) for k, v in data.items() if k not in ("cameras", "workspace", "voxel_size", "matches")}
    out["schema_version"] = SCHEMA_VERSION
    cloud = copy.deepcopy(DEFAULT_CLOUD)
    if "workspace" in data:
        cloud["workspace"] = copy.deepcopy(data["workspace"])
    if "voxel_size" in data:
        cloud["voxel"] = data["voxel_size"]
    if "cameras" in data:
        cloud["cameras"] = copy.deepcopy(data["cameras"])
    out["cloud"] = cloud
    out.setdefault("task", None)
    return out


def validate(data: Any) -> dict[str, Any]:
    """``data`` if it is a valid version-2 session dict (missing optional sections get defaults)."""
    if not isinstance(data, dict):
        raise FormatError("session: expected a JSON object")
    version = data.get("schema_version")
    if version != SCHEMA_VERSION:
        raise FormatError(f"schema_version: {_short(version)} is not supported (this kdil-studio reads "
                          f"{', '.join(map(str, READABLE_VERSIONS))})")
    known = {"schema_version", "name", "revision", "task", "split", "datasets", "backend", "cloud", "current",
             "templates", "view"}
    extra = sorted(set(data) - known)
    if extra:
        raise FormatError(f"{_cut(extra[0])}: unknown field (expected one of {', '.join(sorted(known))})")
    out = new_session(_text(data, "name", "name"), [])
    out.update({k: copy.deepcopy(v) for k, v in data.items()})
    if not _is_int(out["revision"]) or out["revision"] < 0:
        raise FormatError("revision: expected an integer >= 0")
    if out["task"] is not None:
        TaskSpec.from_dict(out["task"])
    Split.from_dict(out["split"])
    ds = out["datasets"]
    if not isinstance(ds, list) or len(ds) > LIMITS["datasets"] or not all(_is_path(d) for d in ds):
        raise FormatError(f"datasets: expected a list of at most {LIMITS['datasets']} relative dataset paths "
                          "(no '..', not absolute)")
    _validate_backend(out["backend"])
    CloudConfig.from_dict(out["cloud"])
    _validate_current(out["current"], ds)
    roles = [r["name"] for r in out["task"]["roles"]] if out["task"] is not None else None
    if roles is not None and out["current"]["object"] not in (None, *roles):
        raise FormatError(f"current.object: {_short(out['current']['object'])} is not one of the task's roles "
                          f"{', '.join(roles)}")
    tpls = out["templates"]
    if not isinstance(tpls, dict) or len(tpls) > 64:
        raise FormatError("templates: expected an object (object role -> template draft)")
    for role, tpl in tpls.items():
        try:
            check_name(role, "role")
        except InputError as exc:
            raise FormatError(f"templates: {exc}") from None
        _validate_template(tpl, f"templates.{role}")
    out["view"] = _validate_view(out["view"])
    return out


def _validate_backend(backend: Any) -> None:
    if not isinstance(backend, dict) or set(backend) - {"name", "weights", "device"}:
        raise FormatError("backend: expected an object with name, weights, device")
    _text(backend, "name", "backend.name")
    if backend.get("weights") is not None and not _is_path(backend["weights"], relative=False):
        raise FormatError("backend.weights: expected a path string or null")
    backend.setdefault("weights", None)
    backend.setdefault("device", "cpu")
    if not isinstance(backend["device"], str) or not (backend["device"] == "cpu" or backend["device"].startswith("cuda")):
        raise FormatError("backend.device: expected 'cpu' or 'cuda[:N]'")


def _validate_current(cur: Any, datasets: list[str]) -> None:
    if not isinstance(cur, dict) or set(cur) - {"dataset", "episode", "frame", "object"}:
        raise FormatError("current: expected an object with dataset, episode, frame, object")
    for key in ("episode", "frame"):
        v = cur.get(key, 0)
        if not _is_int(v) or not 0 <= v <= 10**9:
            raise FormatError(f"current.{key}: expected an integer >= 0")
        cur[key] = v
    cur.setdefault("dataset", None)
    cur.setdefault("object", None)
    if cur["dataset"] is not None and not _is_path(cur["dataset"]):
        raise FormatError("current.dataset: expected null or a relative dataset path")
    if cur["object"] is not None and not (isinstance(cur["object"], str) and 0 < len(cur["object"]) <= LIMITS["name"]):
        raise FormatError(f"current.object: expected null or a name of at most {LIMITS['name']} characters")


def _validate_view(view: Any) -> dict[str, Any]:
    if not isinstance(view, dict):
        raise FormatError("view: expected an object")
    extra = sorted(set(view) - set(DEFAULT_VIEW))
    if extra:
        raise FormatError(f"view.{_cut(extra[0])}: unknown field")
    view = {**DEFAULT_VIEW, **view}
    if view["color_mode"] not in COLOR_MODES:
        raise FormatError(f"view.color_mode: expected one of {', '.join(COLOR_MODES)}, got {_short(view['color_mode'])}")
    if not _is_number(view["point_size"]) or not 0 < view["point_size"] <= 0.1:
        raise FormatError("view.point_size: expected a number in (0, 0.1] (metres)")
    sel = view["selected_keypoint"]
    if sel is not None and (not _is_int(sel) or not 0 <= sel < LIMITS["keypoints"]):
        raise FormatError(f"view.selected_keypoint: expected null or an integer in [0, {LIMITS['keypoints']})")
    if not _is_int(view["fps_k"]) or not 3 <= view["fps_k"] <= LIMITS["fps_k"]:
        raise FormatError(f"view.fps_k: expected an integer in [3, {LIMITS['fps_k']}]")
    _numbers(view["fps_weights"], 3, "view.fps_weights")
    if not _is_int(view["fps_seed"]) or not 0 <= view["fps_seed"] <= LIMITS["seed"]:
        raise FormatError(f"view.fps_seed: expected an integer in [0, {LIMITS['seed']}]")
    cam = view["camera"]
    if cam is not None:
        if not isinstance(cam, dict) or set(cam) != {"position", "look_at"}:
            raise FormatError("view.camera: expected null or {position: [3], look_at: [3]}")
        _numbers(cam["position"], 3, "view.camera.position")
        _numbers(cam["look_at"], 3, "view.camera.look_at")
    return view


def _validate_views(kp: dict[str, Any], where: str, dim: int) -> None:
    """A draft keypoint's optional ``prior_views`` and ``views`` (see the module docstring)."""
    prior = kp.get("prior_views", 1)
    views = kp.get("views", [])
    if not _is_int(prior) or not 1 <= prior <= MAX_VIEWS:
        raise FormatError(f"{where}.prior_views: expected an integer in [1, {MAX_VIEWS}]")
    if not isinstance(views, list) or prior + len(views) > MAX_VIEWS:
        raise FormatError(f"{where}.views: expected a list; a keypoint averages at most {MAX_VIEWS} views")
    seen = set()
    for j, view in enumerate(views):
        at = f"{where}.views[{j}]"
        if not isinstance(view, dict) or set(view) != {"dataset", "episode", "frame", "point", "position", "feature"}:
            raise FormatError(f"{at}: expected an object with dataset, episode, frame, point, position, feature")
        if not (_is_path(view["dataset"]) and _is_int(view["episode"]) and _is_int(view["frame"])
                and view["episode"] >= 0 and view["frame"] >= 0):
            raise FormatError(f"{at}: dataset must be a relative path, episode and frame integers >= 0")
        frame = (view["dataset"], view["episode"], view["frame"])
        if frame in seen:
            raise FormatError(f"{at}: a second view on {view['dataset']} episode {view['episode']} frame {view['frame']}")
        seen.add(frame)
        if view["point"] is not None and (not _is_int(view["point"]) or not 0 <= view["point"] < 10**9):
            raise FormatError(f"{at}.point: expected null or an integer >= 0")
        _numbers(view["position"], 3, f"{at}.position")
        _numbers(view["feature"], dim, f"{at}.feature")


def _validate_template(tpl: Any, path: str) -> None:
    if not isinstance(tpl, dict) or set(tpl) - {"name", "source", "backend", "keypoints", "surface", "align_surface"}:
        raise FormatError(f"{path}: expected an object with name, source, backend, keypoints and optionally surface "
                          "and align_surface")
    if not isinstance(tpl.get("align_surface", True), bool):
        raise FormatError(f"{path}.align_surface: expected true or false")
    try:
        check_name(tpl.get("name"), f"{path}.name:")
    except InputError as exc:
        raise FormatError(str(exc)) from None
    kps = tpl.get("keypoints")
    if not isinstance(kps, list) or len(kps) > LIMITS["keypoints"]:
        raise FormatError(f"{path}.keypoints: expected a list of at most {LIMITS['keypoints']} keypoints")
    names = set()
    dims = set()
    for i, kp in enumerate(kps):
        where = f"{path}.keypoints[{i}]"
        if not isinstance(kp, dict) or set(kp) - {"name", "position", "feature", "pixel", "camera", "point", "part",
                                                  "prior_views", "views"}:
            raise FormatError(f"{where}: expected an object with name, position, feature, pixel, camera, point "
                              "and optionally part, prior_views and views")
        if kp.get("part") is not None:
            try:
                check_name(kp["part"], f"{where}.part:")
            except InputError as exc:
                raise FormatError(str(exc)) from None
        name = _text(kp, "name", f"{where}.name")
        if name in names:
            raise FormatError(f"{where}.name: {_short(name)} is used twice")
        names.add(name)
        _numbers(kp.get("position"), 3, f"{where}.position")
        feature = kp.get("feature")
        if not isinstance(feature, list) or not 0 < len(feature) <= LIMITS["feature_dim"]:
            raise FormatError(f"{where}.feature: expected a list of 1 to {LIMITS['feature_dim']} numbers")
        _numbers(feature, len(feature), f"{where}.feature")
        dims.add(len(feature))
        pixel, camera = kp.get("pixel"), kp.get("camera")
        if (pixel is None) != (camera is None):
            raise FormatError(f"{where}: pixel and camera must both be set or both be null")
        if pixel is not None and not (isinstance(pixel, list) and len(pixel) == 2 and all(
                _is_int(x) and 0 <= x < 100_000 for x in pixel) and _is_int(camera) and 0 <= camera < 64):
            raise FormatError(f"{where}: pixel must be [u, v] integers >= 0 and camera an integer index")
        point = kp.get("point")
        if point is not None and (not _is_int(point) or not 0 <= point < 10**9):
            raise FormatError(f"{where}.point: expected null or an integer >= 0")
        _validate_views(kp, where, len(feature))
    if len(dims) > 1:
        raise FormatError(f"{path}.keypoints: features have different lengths {sorted(dims)}")
    source = tpl.get("source")
    frame_source = isinstance(source, dict) and {"dataset", "episode", "frame"} <= set(source) <= {
        "dataset", "episode", "frame", "created"}
    file_source = isinstance(source, dict) and "template" in source and set(source) <= {"template", "created"}
    if source is not None and not (frame_source or file_source):
        raise FormatError(f"{path}.source: expected null, {{dataset, episode, frame}} or {{template}}")
    if frame_source and not (_is_path(source["dataset"]) and _is_int(source["episode"]) and _is_int(source["frame"])
                             and source["episode"] >= 0 and source["frame"] >= 0):
        raise FormatError(f"{path}.source: dataset must be a relative path, episode and frame integers >= 0")
    if source is not None and "created" in source and not (isinstance(source["created"], str)
                                                           and len(source["created"]) <= 40):
        raise FormatError(f"{path}.source.created: expected an ISO 8601 time")
    surface = tpl.get("surface")
    if surface is not None:
        if tpl.get("align_surface", True) is False:
            raise FormatError(f"{path}.surface: recorded while align_surface is false")
        if not isinstance(surface, list) or not 3 <= len(surface) <= MAX_SURFACE:
            raise FormatError(f"{path}.surface: expected a list of 3 to {MAX_SURFACE} points")
        for i, point in enumerate(surface):
            _numbers(point, 3, f"{path}.surface[{i}]")
    backend = tpl.setdefault("backend", None)
    if backend is not None and not (isinstance(backend, dict) and set(backend) == {"name", "dim", "weights_hash"}
                                    and isinstance(backend["name"], str) and _is_int(backend["dim"])
                                    and isinstance(backend["weights_hash"], str)):
        raise FormatError(f"{path}.backend: expected null or {{name, dim, weights_hash}}")


def _is_int(v: Any) -> bool:
    return isinstance(v, int) and not isinstance(v, bool) and abs(v) <= LIMITS["abs"] * 1000


def _is_number(v: Any) -> bool:
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        return False
    if isinstance(v, int):
        return abs(v) <= LIMITS["abs"]
    return math.isfinite(v) and abs(v) <= LIMITS["abs"]


def _is_path(v: Any, relative: bool = True) -> bool:
    """A non-empty path string of bounded length; with ``relative``, not absolute and without ``..``."""
    if not isinstance(v, str) or not v or len(v) > LIMITS["path"] * 4 or "\0" in v:
        return False
    p = Path(v)
    return not relative or not (p.is_absolute() or ".." in p.parts or v.startswith("~"))


def _numbers(v: Any, n: int, path: str) -> None:
    if not isinstance(v, list) or len(v) != n or not all(_is_number(x) for x in v):
        raise FormatError(f"{path}: expected a list of {n} finite numbers (|x| <= {LIMITS['abs']:g})")


def _text(d: dict, key: str, path: str) -> str:
    v = d.get(key)
    if not isinstance(v, str) or not v.strip() or len(v) > LIMITS["name"] or not v.isprintable():
        raise FormatError(f"{path}: expected a non-empty printable text of at most {LIMITS['name']} characters")
    return v


def _cut(text: str) -> str:
    """A field name from the file, cut to 40 characters."""
    return text if len(text) <= 40 else text[:40] + "…"


def _short(v: Any) -> str:
    """``repr(v)`` cut to 40 characters, for quoting user input in a one-line error."""
    text = repr(v)
    return text if len(text) <= 40 else text[:40] + "…"
