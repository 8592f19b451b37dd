"""Bad-input corpus, session files: every spoiled ``session.json`` is refused by ``session show``,
``export-template`` and ``serve`` with one ``error:`` line, exit 2, nothing written (tests/_hostile.py)."""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path

import pytest

from _hostile import assert_refused, build_world, fresh, kdil, tree_digest

KP = "templates.mug.keypoints.0"


def _walk(d: dict, path: str) -> tuple[dict, str | int]:
    *head, last = [int(p) if p.isdigit() else p for p in path.split(".")]
    for p in head:
        d = d[p]
    return d, last


def _set(path: str, value: object) -> Callable[[dict], None]:
    def change(d: dict) -> None:
        parent, key = _walk(d, path)
        parent[key] = value
    return change


def _drop(path: str) -> Callable[[dict], None]:
    def change(d: dict) -> None:
        parent, key = _walk(d, path)
        del parent[key]
    return change


CASES: dict[str, Callable[[dict], None] | bytes] = {
    "not_json": b"{",
    "empty": b"",
    "a_list": b"[]",
    "nested_100k": b"[" * 100_000 + b"]" * 100_000,
    "nested_in_view": b'{"schema_version": 2, "name": "s", "view": ' + b"[" * 50_000 + b"]" * 50_000 + b"}",
    "int_10_400": b'{"schema_version": 2, "name": "s", "revision": 1' + b"0" * 400 + b"}",
    "int_5000_digits": b'{"schema_version": 2, "name": "s", "revision": 1' + b"0" * 5000 + b"}",
    "binary": bytes(range(256)),
    "schema_version_missing": _drop("schema_version"),
    "schema_version_3": _set("schema_version", 3),
    "schema_version_huge": _set("schema_version", 10**400),
    "unknown_field": _set("hello", 1),
    "name_number": _set("name", 7),
    "name_300": _set("name", "n" * 300),
    "revision_negative": _set("revision", -1),
    "revision_text": _set("revision", "1"),
    "revision_10_400": _set("revision", 10**400),
    "task_list": _set("task", []),
    "task_roles_text": _set("task.roles", "mug"),
    "task_role_traversal": _set("task.roles.1.name", "../../x"),
    "task_name_traversal": _set("task.name", "../x"),
    "task_role_20k": _set("task.roles.1.name", "r" * 20_000),
    "task_9_roles": _set("task.roles", [{"name": f"r{i}", "yaw_symmetric": False} for i in range(9)]),
    "split_text": _set("split", "none"),
    "split_episode_negative": _set("split.held_out_episodes", [{"dataset": "ds.zarr", "episode": -1}]),
    "split_episode_huge": _set("split.held_out_episodes", [{"dataset": "ds.zarr", "episode": 10**400}]),
    "datasets_absolute": _set("datasets", ["/etc/passwd"]),
    "datasets_traversal": _set("datasets", ["../../x.zarr"]),
    "datasets_home": _set("datasets", ["~/x.zarr"]),
    "datasets_number": _set("datasets", [3]),
    "datasets_missing_folder": _set("datasets", ["ds.zarr", "gone.zarr"]),
    "datasets_nul": _set("datasets", ["ds\x00.zarr"]),
    "datasets_1000": _set("datasets", [f"d{i}.zarr" for i in range(1000)]),
    "backend_list": _set("backend", []),
    "backend_unknown_name": _set("backend.name", "no-such-backend"),
    "backend_weights_missing_file": _set("backend.weights", "/nonexistent/w.pt"),
    "backend_weights_not_weights": _set("backend.weights", "ds.zarr/zarr.json"),
    "backend_device_tpu": _set("backend.device", "tpu"),
    "backend_device_number": _set("backend.device", 0),
    "cloud_voxel_text": _set("cloud.voxel", "big"),
    "cloud_voxel_negative": _set("cloud.voxel", -0.01),
    "cloud_voxel_huge": _set("cloud.voxel", 10**400),
    "cloud_workspace_inverted": _set("cloud.workspace", {"lower": [1, 1, 1], "upper": [0, 0, 0]}),
    "cloud_cameras_unknown": _set("cloud.cameras", ["no_such_camera"]),
    "cloud_cameras_text": _set("cloud.cameras", "front"),
    "current_dataset_traversal": _set("current.dataset", "../../ds.zarr"),
    "current_episode_text": _set("current.episode", "zero"),
    "current_episode_99999": _set("current.episode", 99_999),
    "current_frame_negative": _set("current.frame", -3),
    "current_object_unknown_role": _set("current.object", "teapot"),
    "current_object_300": _set("current.object", "o" * 300),
    "templates_list": _set("templates", []),
    "templates_role_traversal": lambda d: d["templates"].__setitem__("../../x", d["templates"]["mug"]),
    "template_name_traversal": _set("templates.mug.name", "../../.."),
    "template_name_slash": _set("templates.mug.name", "a/b"),
    "template_name_session_json": _set("templates.mug.name", "session.json/.."),
    "template_name_300": _set("templates.mug.name", "t" * 300),
    "template_backend_without_dim": _set("templates.mug.backend", {"name": "kdil-dense", "weights_hash": "x"}),
    "template_backend_dim_text": _set("templates.mug.backend", {"name": "kdil-dense", "dim": "16", "weights_hash": "x"}),
    "template_keypoints_text": _set("templates.mug.keypoints", "many"),
    "template_100_keypoints": lambda d: d["templates"]["mug"].__setitem__(
        "keypoints", [dict(d["templates"]["mug"]["keypoints"][0], name=f"k{i}") for i in range(100)]),
    "keypoint_name_20MB": _set(f"{KP}.name", "k" * 20_000_000),
    "keypoint_name_300": _set(f"{KP}.name", "k" * 300),
    "keypoint_name_control": _set(f"{KP}.name", "k\x1b[31m"),
    "keypoint_name_duplicate": lambda d: d["templates"]["mug"]["keypoints"][0].__setitem__(
        "name", d["templates"]["mug"]["keypoints"][1]["name"]),
    "keypoint_pixel_zz": lambda d: d["templates"]["mug"]["keypoints"][0].update(pixel="zz", camera=0),
    "keypoint_pixel_huge": lambda d: d["templates"]["mug"]["keypoints"][0].update(pixel=[10**400, 0], camera=0),
    "keypoint_camera_text": lambda d: d["templates"]["mug"]["keypoints"][0].update(pixel=[1, 1], camera="front"),
    "keypoint_position_1e400": _set(f"{KP}.position", [10**400, 0, 0]),
    "keypoint_position_nan": _set(f"{KP}.position", [float("nan"), 0, 0]),
    "keypoint_feature_1e400": _set(f"{KP}.feature", [10**400] * 16),
    "keypoint_feature_empty": _set(f"{KP}.feature", []),
    "keypoint_feature_10k": _set(f"{KP}.feature", [0.5] * 10_000),
    "keypoint_feature_ragged": _set(f"{KP}.feature", [0.5] * 15),
    "keypoint_point_negative": _set(f"{KP}.point", -1),
    "keypoint_views_text": _set(f"{KP}.views", "many"),
    "keypoint_views_100": _set(f"{KP}.views", [{"dataset": "mug_seen.zarr", "episode": 0, "frame": f, "point": 0,
                                                 "position": [0, 0, 0], "feature": [0.5] * 16} for f in range(100)]),
    "keypoint_view_traversal": _set(f"{KP}.views", [{"dataset": "../../x.zarr", "episode": 0, "frame": 1, "point": 0,
                                                     "position": [0, 0, 0], "feature": [0.5] * 16}]),
    "keypoint_view_feature_ragged": _set(f"{KP}.views", [{"dataset": "mug_seen.zarr", "episode": 0, "frame": 1,
                                                          "point": 0, "position": [0, 0, 0], "feature": [0.5] * 15}]),
    "keypoint_view_twice": _set(f"{KP}.views", [{"dataset": "mug_seen.zarr", "episode": 0, "frame": 1, "point": 0,
                                                 "position": [0, 0, 0], "feature": [0.5] * 16}] * 2),
    "keypoint_prior_views_zero": _set(f"{KP}.prior_views", 0),
    "template_surface_text": _set("templates.mug.surface", "dense"),
    "template_surface_point_nan": _set("templates.mug.surface", [[0, 0, 0], [1, 1, 1], [float("nan"), 0, 0]]),
    "template_align_surface_text": _set("templates.mug.align_surface", "no"),
    "template_surface_while_align_off": lambda d: d["templates"]["mug"].update(
        align_surface=False, surface=[[0, 0, 0], [1, 1, 1], [0, 1, 0]]),
    "view_text": _set("view", "none"),
    "view_fps_k_abc": _set("view.fps_k", "abc"),
    "view_fps_k_huge": _set("view.fps_k", 10**400),
    "view_fps_k_1000": _set("view.fps_k", 1000),
    "view_fps_seed_negative": _set("view.fps_seed", -1),
    "view_fps_seed_2_40": _set("view.fps_seed", 2**40),
    "view_selected_keypoint_99999": _set("view.selected_keypoint", 99_999),
    "view_selected_keypoint_negative": _set("view.selected_keypoint", -1),
    "view_point_size_zero": _set("view.point_size", 0),
    "view_point_size_1e400": _set("view.point_size", 10**400),
    "view_color_mode": _set("view.color_mode", "ultraviolet"),
    "view_fps_weights_text": _set("view.fps_weights", ["a", "b", "c"]),
    "view_camera_text": _set("view.camera", "front"),
    "view_unknown": _set("view.zoom", 2),
}

SERVE_ONLY = {"backend_unknown_name", "backend_weights_missing_file", "backend_weights_not_weights",
              "cloud_cameras_unknown", "current_episode_99999"}
"""What only ``serve`` needs to be right (the backend loads, the current frame exists, the cameras
are the dataset's); ``session show`` and ``export-template`` work without."""
NOT_EXPORT = {"datasets_missing_folder"}
"""A listed dataset that is gone: ``export-template`` needs none."""

COMMANDS = {
    "show": ("session", "show", "s", "--root", "sessions"),
    "export": ("export-template", "s", "--name", "mug", "--root", "sessions"),
    "serve": ("serve", "s", "--port", "0", "--root", "sessions"),
}


@pytest.fixture(scope="module")
def pristine(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return build_world(tmp_path_factory.mktemp("pristine"))


@pytest.fixture(autouse=True)
def serve_returns(monkeypatch) -> None:
    """A server that did start stops at once (the case then fails on exit status 0, not by hanging)."""
    import kdil_studio.studio.app as app

    def interrupt(_seconds: float) -> None:
        raise KeyboardInterrupt
    monkeypatch.setattr(app.time, "sleep", interrupt)


@pytest.mark.parametrize(("case", "command"), [
    (case, command) for case in sorted(CASES) for command in sorted(COMMANDS)
    if not (case in SERVE_ONLY and command != "serve") and not (case in NOT_EXPORT and command == "export")])
def test_spoiled_session(case: str, command: str, pristine: Path, tmp_path: Path) -> None:
    world = fresh(pristine, tmp_path)
    path = world / "sessions" / "s" / "session.json"
    spoil = CASES[case]
    if isinstance(spoil, bytes):
        path.write_bytes(spoil)
    else:
        data = json.loads(path.read_text())
        spoil(data)
        path.write_text(json.dumps(data))
    before = tree_digest(world)
    assert_refused(kdil(*COMMANDS[command], cwd=world), before, world)
