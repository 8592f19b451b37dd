"""The studio session file: ``sessions/<name>/session.json`` (``schema_version`` 1).

One JSON object, written atomically on every change (see :mod:`kdil_studio.studio.state`)::

    {"schema_version": 1, "name": "demo", "revision": 12,
     "datasets": ["mug_seen.zarr", ...],            # relative to the session folder
     "backend": {"name": "kdil-dense", "weights": null | "path", "device": "cpu"},
     "cameras": ["front", "side"],                   # cameras fused into the cloud
     "workspace": {"lower": [x, y, z], "upper": [x, y, z]},   # metres, base frame
     "voxel_size": 0.003,                            # metres
     "current": {"dataset": "mug_seen.zarr", "episode": 0, "frame": 0, "object": "mug"},
     "templates": {"<object role>": {"name": "mug", "source": null | {dataset, episode, frame},
                   "backend": null | {"name", "dim", "weights_hash"},
                   "keypoints": [{"name", "position": [3], "feature": [D],
                                  "pixel": [u, v] | null, "camera": int | null}]}},
     "view": {"color_mode": "rgb" | "pca" | "similarity", "point_size": 0.004,
              "selected_keypoint": null | int, "fps_k": 8, "fps_weights": [1, 0.5, 1], "fps_seed": 0},
     "matches": {"<object role>": "matches/<role>.json"}}

A session holds one template per object role of its task (the paper's code: mug task
-> coaster and mug, tool task -> holder and tool, drawer task -> drawer).
"""

from __future__ import annotations

import copy
import math
from pathlib import Path
from typing import Any

from kdil_studio.errors import FormatError
from kdil_studio.io import read_json

SCHEMA_VERSION = 1
"""The session file version this code writes and reads."""
FILE_NAME = "session.json"
"""Name of the session file inside ``sessions/<name>/``."""
COLOR_MODES = ("rgb", "pca", "similarity")
"""How the cloud can be colored."""
DEFAULT_WORKSPACE = {"lower": [0.25, -0.38, -0.005], "upper": [0.80, 0.38, 0.35]}
"""Workspace box of the simulated rig, metres: the objects' placement range (x 0.35-0.70,
y -0.25-0.25, sim/tasks.py) plus 10 cm, the table top (z = 0) up to 35 cm above it."""
DEFAULT_VOXEL = 0.004
"""Voxel edge of the viewable cloud, metres: ~30-40k points for two 640x480 cameras."""
DEFAULT_VIEW = {
    "color_mode": "rgb",
    "point_size": 0.004,
    "selected_keypoint": None,
    "fps_k": 8,
    "fps_weights": [1.0, 0.5, 1.0],
    "fps_seed": 0,
}


def new_session(name: str, datasets: list[str], backend: dict[str, Any] | None = None,
                cameras: list[str] | None = None) -> dict[str, Any]:
    """A fresh session dict with defaults (``datasets`` relative to the session folder)."""
    return {
        "schema_version": SCHEMA_VERSION,
        "name": name,
        "revision": 0,
        "datasets": list(datasets),
        "backend": dict(backend or {"name": "kdil-dense", "weights": None, "device": "cpu"}),
        "cameras": list(cameras or []),
        "workspace": copy.deepcopy(DEFAULT_WORKSPACE),
        "voxel_size": DEFAULT_VOXEL,
        "current": {"dataset": datasets[0] if datasets else None, "episode": 0, "frame": 0, "object": None},
        "templates": {},
        "view": copy.deepcopy(DEFAULT_VIEW),
        "matches": {},
    }


def empty_template(name: str) -> dict[str, Any]:
    """The draft of a template with no keypoints yet."""
    return {"name": name, "source": None, "backend": None, "keypoints": []}


def load_session(path: Path) -> dict[str, Any]:
    """Read and validate ``path`` (a session.json); FormatError names the bad field."""
    data = read_json(path, "session file")
    try:
        return validate(data)
    except FormatError as e:
        raise FormatError(f"{path}: {e}") from None


def validate(data: Any) -> dict[str, Any]:
    """``data`` if it is a valid session dict (missing optional sections get defaults)."""
    if not isinstance(data, dict):
        raise FormatError("session: expected a JSON object")
    version = data.get("schema_version")
    if version != SCHEMA_VERSION:
        raise FormatError(f"schema_version: {version!r} is not supported (this kdil-studio reads {SCHEMA_VERSION})")
    known = {"schema_version", "name", "revision", "datasets", "backend", "cameras", "workspace",
             "voxel_size", "current", "templates", "view", "matches"}
    extra = sorted(set(data) - known)
    if extra:
        raise FormatError(f"{extra[0]}: unknown field (expected one of {', '.join(sorted(known))})")
    out = new_session(_text(data, "name", "name"), [])
    out.update({k: copy.deepcopy(v) for k, v in data.items()})
    if not isinstance(out["revision"], int) or isinstance(out["revision"], bool) or out["revision"] < 0:
        raise FormatError("revision: expected an integer >= 0")
    if not isinstance(out["datasets"], list) or not all(isinstance(d, str) and d for d in out["datasets"]):
        raise FormatError("datasets: expected a list of dataset paths (strings)")
    backend = out["backend"]
    if not isinstance(backend, dict):
        raise FormatError("backend: expected an object")
    _text(backend, "name", "backend.name")
    if backend.get("weights") is not None and not isinstance(backend["weights"], str):
        raise FormatError("backend.weights: expected a path string or null")
    backend.setdefault("weights", None)
    backend.setdefault("device", "cpu")
    if not isinstance(out["cameras"], list) or not all(isinstance(c, str) for c in out["cameras"]):
        raise FormatError("cameras: expected a list of camera names")
    ws = out["workspace"]
    if not isinstance(ws, dict):
        raise FormatError("workspace: expected an object with lower and upper")
    for key in ("lower", "upper"):
        _numbers(ws.get(key), 3, f"workspace.{key}")
    if any(lo >= hi for lo, hi in zip(ws["lower"], ws["upper"])):
        raise FormatError("workspace: every lower coordinate must be below its upper one")
    if not _is_number(out["voxel_size"]) or out["voxel_size"] <= 0:
        raise FormatError("voxel_size: expected a number > 0 (metres)")
    cur = out["current"]
    if not isinstance(cur, dict):
        raise FormatError("current: expected an object")
    for key in ("episode", "frame"):
        v = cur.get(key, 0)
        if isinstance(v, bool) or not isinstance(v, int) or v < 0:
            raise FormatError(f"current.{key}: expected an integer >= 0")
    cur.setdefault("dataset", None)
    cur.setdefault("object", None)
    if not isinstance(out["templates"], dict):
        raise FormatError("templates: expected an object (object role -> template draft)")
    for role, tpl in out["templates"].items():
        _validate_template(tpl, f"templates.{role}")
    view = out["view"]
    if not isinstance(view, dict):
        raise FormatError("view: expected an object")
    view = {**DEFAULT_VIEW, **view}
    out["view"] = view
    if view["color_mode"] not in COLOR_MODES:
        raise FormatError(f"view.color_mode: expected one of {', '.join(COLOR_MODES)}, got {view['color_mode']!r}")
    if not _is_number(view["point_size"]) or view["point_size"] <= 0:
        raise FormatError("view.point_size: expected a number > 0 (metres)")
    _numbers(view["fps_weights"], 3, "view.fps_weights")
    if not isinstance(out["matches"], dict):
        raise FormatError("matches: expected an object (object role -> results file)")
    return out


def _validate_template(tpl: Any, path: str) -> None:
    if not isinstance(tpl, dict):
        raise FormatError(f"{path}: expected an object")
    _text(tpl, "name", f"{path}.name")
    kps = tpl.get("keypoints")
    if not isinstance(kps, list):
        raise FormatError(f"{path}.keypoints: expected a list")
    names = set()
    for i, kp in enumerate(kps):
        where = f"{path}.keypoints[{i}]"
        if not isinstance(kp, dict):
            raise FormatError(f"{where}: expected an object")
        name = _text(kp, "name", f"{where}.name")
        if name in names:
            raise FormatError(f"{where}.name: {name!r} is used twice")
        names.add(name)
        _numbers(kp.get("position"), 3, f"{where}.position")
        feature = kp.get("feature")
        if not isinstance(feature, list) or not feature:
            raise FormatError(f"{where}.feature: expected a list of numbers")
        _numbers(feature, len(feature), f"{where}.feature")
    source = tpl.get("source")
    if source is not None and not (isinstance(source, dict) and {"dataset", "episode", "frame"} <= set(source)):
        raise FormatError(f"{path}.source: expected null or an object with dataset, episode, frame")
    tpl.setdefault("backend", None)


def _is_number(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def _numbers(v: Any, n: int, path: str) -> None:
    if not isinstance(v, list) or len(v) != n or not all(_is_number(x) for x in v):
        raise FormatError(f"{path}: expected a list of {n} finite numbers")


def _text(d: dict, key: str, path: str) -> str:
    v = d.get(key)
    if not isinstance(v, str) or not v:
        raise FormatError(f"{path}: expected a non-empty string")
    return v
