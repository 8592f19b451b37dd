"""Bad-input corpus, the command line: numbers, seeds, names, export targets, damaged datasets and
busy ports are refused with one ``error:`` line, exit 2, and nothing written (tests/_hostile.py)."""

from __future__ import annotations

import json
import shutil
import socket
from collections.abc import Callable
from pathlib import Path

import pytest

from _hostile import assert_refused, build_world, fresh, kdil, tree_digest

HUGE = str(10**30)
S = ("--root", "sessions")

ARGS: dict[str, tuple[str, ...]] = {
    # seeds: negative, past 2**31 - 1, absurd
    "generate_seed_negative": ("sim", "generate", "--task", "mug", "--episodes", "1", "--seed", "-1", "--out", "o/x.zarr"),
    "generate_seed_2_31": ("sim", "generate", "--task", "mug", "--episodes", "1", "--seed", str(2**31), "--out", "x.zarr"),
    "generate_seed_huge": ("sim", "generate", "--task", "mug", "--episodes", "1", "--seed", HUGE, "--out", "x.zarr"),
    "generate_seed_text": ("sim", "generate", "--task", "mug", "--episodes", "1", "--seed", "one", "--out", "x.zarr"),
    "generate_episodes_0": ("sim", "generate", "--task", "mug", "--episodes", "0", "--out", "x.zarr"),
    "generate_episodes_negative": ("sim", "generate", "--task", "mug", "--episodes", "-3", "--out", "x.zarr"),
    "generate_episodes_huge": ("sim", "generate", "--task", "mug", "--episodes", HUGE, "--out", "x.zarr"),
    "generate_task_teapot_nested_out": ("sim", "generate", "--task", "teapot", "--episodes", "1", "--out", "a/b/x.zarr"),
    "generate_instance_unknown": ("sim", "generate", "--task", "mug", "--episodes", "1", "--instances", "nope",
                                  "--out", "a/x.zarr"),
    "generate_out_under_a_file": ("sim", "generate", "--task", "mug", "--episodes", "1", "--out", "mug.json/x.zarr"),
    "generate_out_and_session": ("sim", "generate", "--task", "mug", "--episodes", "1", "--out", "x.zarr",
                                 "--session", "s", *S),
    "generate_session_traversal": ("sim", "generate", "--task", "mug", "--episodes", "1", "--session", "../x", *S),
    "render_seed_negative": ("sim", "render", "--task", "mug", "--seed", "-1", "--out", "f.png"),
    "render_seed_2_40": ("sim", "render", "--task", "mug", "--seed", str(2**40), "--out", "f.png"),
    "render_seed_huge": ("sim", "render", "--task", "mug", "--seed", HUGE, "--out", "f.png"),
    "render_task_teapot": ("sim", "render", "--task", "teapot", "--out", "d/f.png"),
    "render_instance_unknown": ("sim", "render", "--task", "mug", "--instance", "nope", "--out", "d/f.png"),
    "render_not_png": ("sim", "render", "--task", "mug", "--out", "f.jpg"),
    "render_out_folder": ("sim", "render", "--task", "mug", "--out", "sessions"),
    "train_steps_0": ("train", "s", "--steps", "0", "--obs", "oracle", *S),
    "train_steps_negative": ("train", "s", "--steps", "-5", "--obs", "oracle", *S),
    "train_steps_huge": ("train", "s", "--steps", HUGE, "--obs", "oracle", *S),
    "train_seed_negative": ("train", "s", "--seed", "-1", *S),
    "train_seed_2_31": ("train", "s", "--seed", str(2**31), *S),
    "train_demos_0": ("train", "s", "--demos", "0", *S),
    "train_obs_unknown": ("train", "s", "--obs", "telepathy", "--steps", "1", *S),
    "train_device_tpu": ("train", "s", "--device", "tpu", "--steps", "1", "--obs", "oracle", *S),
    "train_run_traversal": ("train", "s", "--run", "../x", "--steps", "1", "--obs", "oracle", *S),
    "train_run_300": ("train", "s", "--run", "r" * 300, "--steps", "1", "--obs", "oracle", *S),
    "train_run_space": ("train", "s", "--run", "a b", "--steps", "1", "--obs", "oracle", *S),
    "train_task_other": ("train", "s", "--task", "tool", "--steps", "1", "--obs", "oracle", *S),
    "train_session_missing": ("train", "nope", "--steps", "1", *S),
    "train_session_traversal": ("train", "../..", "--steps", "1", *S),
    "train_resume_nothing": ("train", "s", "--resume", "--steps", "1", "--obs", "oracle", *S),
    "train_templates_missing": ("train", "s", "--templates", "nowhere", "--steps", "1", "--obs", "oracle", *S),
    "rollout_episodes_0": ("rollout", "sessions/s/runs/r", "--episodes", "0"),
    "rollout_episodes_negative": ("rollout", "sessions/s/runs/r", "--episodes", "-1"),
    "rollout_seed_negative": ("rollout", "sessions/s/runs/r", "--seed", "-1"),
    "rollout_seed_huge": ("rollout", "sessions/s/runs/r", "--seed", HUGE),
    "rollout_time_limit_0": ("rollout", "sessions/s/runs/r", "--time-limit", "0"),
    "rollout_record_every_0": ("rollout", "sessions/s/runs/r", "--record-every", "0"),
    "rollout_no_run": ("rollout", "sessions/s/runs/r"),
    "rollout_runtime_unknown": ("rollout", "sessions/s/runs/r", "--runtime", "tensorrt"),
    "rollout_run_is_a_file": ("rollout", "mug.json"),
    "demo_seed_negative": ("demo", "--seed", "-1"),
    "demo_seed_huge": ("demo", "--seed", HUGE),
    "build_shipped_seed_negative": ("template", "build-shipped", "--seed", "-1", "--out", "t"),
    "template_part_unknown_keypoint": ("template", "part", "mug.json", "rim", "nope"),
    "template_part_missing_file": ("template", "part", "none.json", "rim", "a", "b"),
    "template_part_folder": ("template", "part", "sessions", "rim", "a", "b"),
    "features_train_seed_negative": ("features", "train", "--seed", "-1", "--out", "w.pt"),
    "features_train_minutes_negative": ("features", "train", "--minutes", "-1", "--out", "w.pt"),
    "features_train_minutes_nan": ("features", "train", "--minutes", "nan", "--out", "w.pt"),
    "features_train_out_folder": ("features", "train", "--out", "sessions"),
    "replay_port_0": ("replay", "x.rrd", "--port", "0"),
    "replay_port_70000": ("replay", "x.rrd", "--port", "70000"),
    "replay_image_every_0": ("replay", "s", "--demo", "--image-every", "0", *S),
    "replay_missing_rrd": ("replay", "nothing.rrd", "--save", "out.rrd"),
    "replay_rrd_not_rerun": ("replay", "mug.json", "--save", "out.rrd"),
    "replay_episode_negative": ("replay", "s", "--demo", "--episode", "-1", "--save", "o.rrd", *S),
    "replay_episode_99999": ("replay", "s", "--demo", "--episode", "99999", "--save", "o.rrd", *S),
    "replay_dataset_unknown": ("replay", "s", "--demo", "--dataset", "nope.zarr", "--save", "o.rrd", *S),
    "replay_session_missing": ("replay", "nope", "--episode", "0", *S),
    "replay_run_traversal": ("replay", "s", "--run", "../../x", *S),
    "serve_port_70000": ("serve", "s", "--port", "70000", *S),
    "serve_port_negative": ("serve", "s", "--port", "-1", *S),
    "serve_allow_origin_not_an_origin": ("serve", "s", "--port", "0", "--allow-origin", "evil", *S),
    "serve_allow_origin_with_path": ("serve", "s", "--port", "0", "--allow-origin", "http://a.example/x", *S),
    "serve_session_traversal": ("serve", "../x", "--port", "0", *S),
    "serve_session_300": ("serve", "s" * 300, "--port", "0", *S),
    "session_new_preset_teapot": ("session", "new", "n", "--preset", "teapot", *S),
    "session_new_neither": ("session", "new", "n", *S),
    "session_new_both": ("session", "new", "n", "--preset", "mug", "--roles", "a", *S),
    "session_new_roles_empty": ("session", "new", "n", "--roles", ",", *S),
    "session_new_roles_twice": ("session", "new", "n", "--roles", "a,a", *S),
    "session_new_role_traversal": ("session", "new", "n", "--roles", "../a", *S),
    "session_new_role_300": ("session", "new", "n", "--roles", "r" * 300, *S),
    "session_new_9_roles": ("session", "new", "n", "--roles", ",".join(f"r{i}" for i in range(9)), *S),
    "session_new_yaw_unknown": ("session", "new", "n", "--roles", "a", "--yaw-symmetric", "b", *S),
    "session_new_voxel_negative": ("session", "new", "n", "--roles", "a", "--voxel", "-1", *S),
    "session_new_voxel_inf": ("session", "new", "n", "--roles", "a", "--voxel", "1e400", *S),
    "session_new_voxel_nan": ("session", "new", "n", "--roles", "a", "--voxel", "nan", *S),
    "session_new_pixel_stride_0": ("session", "new", "n", "--roles", "a", "--pixel-stride", "0", *S),
    "session_new_feature_crop_negative": ("session", "new", "n", "--roles", "a", "--feature-crop", "-5", *S),
    "session_new_workspace_short": ("session", "new", "n", "--roles", "a", "--workspace", "1,2,3", *S),
    "session_new_workspace_nan": ("session", "new", "n", "--roles", "a", "--workspace", "nan,0,0,1,1,1", *S),
    "session_new_workspace_huge": ("session", "new", "n", "--roles", "a", "--workspace", f"0,0,0,{HUGE},1,1", *S),
    "session_new_workspace_inverted": ("session", "new", "n", "--roles", "a", "--workspace", "1,1,1,0,0,0", *S),
    "session_new_name_traversal": ("session", "new", "../n", "--roles", "a", *S),
    "session_new_name_300": ("session", "new", "n" * 300, "--roles", "a", *S),
    "session_new_exists": ("session", "new", "s", "--roles", "a", *S),
    "session_new_task_traversal": ("session", "new", "n", "--roles", "a", "--task", "../t", *S),
    "session_show_missing": ("session", "show", "nope", *S),
    "session_show_traversal": ("session", "show", "..", *S),
    "session_show_root_is_file": ("session", "show", "s", "--root", "mug.json"),
    "import_unknown_format": ("import", "nope", "mug.json", "--session", "s", *S),
    "import_missing_source": ("import", "folder", "nowhere", "--session", "s", *S),
    "import_tolerance_negative": ("import", "folder", "sessions", "--session", "s", "--tolerance", "-1", *S),
    "import_fps_0": ("import", "folder", "sessions", "--session", "s", "--fps", "0", *S),
    "import_dataset_traversal": ("import", "folder", "sessions", "--session", "s", "--dataset", "../x", *S),
    "import_quat_unknown": ("import", "folder", "sessions", "--session", "s", "--quat", "zyxw", *S),
    "import_roles_differ": ("import", "folder", "sessions", "--session", "s", "--roles", "a,b", *S),
    "import_session_traversal": ("import", "folder", "sessions", "--session", "../x", *S),
    "export_name_traversal": ("export-template", "s", "--name", "../../..", *S),
    "export_name_300": ("export-template", "s", "--name", "n" * 300, *S),
    "export_name_unknown": ("export-template", "s", "--name", "teapot", *S),
    "export_no_keypoints": ("export-template", "s", "--name", "coaster", *S),
    "export_into_session_json": ("export-template", "s", "--name", "mug", "--out", "sessions/s/session.json", *S),
    "export_into_zarr_json": ("export-template", "s", "--name", "mug", "--out", "sessions/s/ds.zarr/zarr.json", *S),
    "export_into_zarr_folder": ("export-template", "s", "--name", "mug", "--out", "sessions/s/ds.zarr", *S),
    "export_into_zarr_data": ("export-template", "s", "--name", "mug", "--out", "sessions/s/ds.zarr/data/x.json", *S),
    "export_into_the_session_folder": ("export-template", "s", "--name", "mug", "--out", "sessions/s", *S),
    "export_into_the_session_runs": ("export-template", "s", "--name", "mug", "--out", "sessions/s/runs/r/mug.json", *S),
    "export_into_another_session": ("export-template", "s", "--name", "mug", "--out", "sessions/s/../s/new", *S),
    "export_over_a_non_template": ("export-template", "s", "--name", "mug", "--out", "notes.json", *S),
    "export_session_missing": ("export-template", "nope", "--name", "mug", *S),
    "dataset_verify_missing": ("dataset", "verify", "nowhere.zarr"),
    "dataset_verify_a_file": ("dataset", "verify", "mug.json"),
    "dataset_verify_not_a_dataset": ("dataset", "verify", "sessions"),
    "template_validate_no_arg": ("template", "validate"),
    "bench_matching_scenes_0": ("bench", "matching", "--scenes", "0"),
    "bench_speed_repeats_0": ("bench", "matching-speed", "--repeats", "0"),
    "bench_import_frames_1": ("bench", "import", "--frames", "1"),
    "bench_import_workers_0": ("bench", "import", "--workers", "0"),
    "bench_features_threads_0": ("bench", "features", "--threads", "0"),
    "bench_latency_missing_run": ("bench", "latency", "nowhere"),
    "bench_latency_repeats_0": ("bench", "latency", "nowhere", "--repeats", "0"),
    "bench_sim_seeds_0": ("bench", "sim", "--seeds", "0"),
    "bench_json_under_a_file": ("bench", "sim", "--json", "mug.json/x.json"),
    "bench_studio_session_missing": ("bench", "studio", "--session", "nope"),
    "bench_policy_steps_negative": ("bench", "policy", "--steps", "-1"),
    "bench_policy_seed_negative": ("bench", "policy", "--seed", "-1"),
    "unknown_command": ("frobnicate",),
    "unknown_option": ("session", "show", "s", "--colour"),
}


def _zarr_json(rel: str, change: Callable[[dict], object]) -> Callable[[Path], None]:
    def spoil(ds: Path) -> None:
        path = ds / rel
        data = json.loads(path.read_text())
        out = change(data)
        path.write_text(json.dumps(data if out is None else out))
    return spoil


def _write(rel: str, data: bytes) -> Callable[[Path], None]:
    return lambda ds: (ds / rel).write_bytes(data)


def _truncate(rel: str, keep: int) -> Callable[[Path], None]:
    return lambda ds: (ds / rel).write_bytes((ds / rel).read_bytes()[:keep])


DATASET_DAMAGE: dict[str, Callable[[Path], None]] = {
    "meta_zarr_json_truncated": _truncate("meta/zarr.json", 100),
    "root_zarr_json_truncated": _truncate("zarr.json", 50),
    "root_zarr_json_missing": lambda ds: (ds / "zarr.json").unlink(),
    "root_metadata_a_list": _write("zarr.json", b"[1, 2]"),
    "root_cameras_not_a_list": _zarr_json("zarr.json", lambda d: d["attributes"].__setitem__("cameras", "front")),
    "root_camera_width_text": _zarr_json("zarr.json", lambda d: d["attributes"]["cameras"][0].__setitem__("width", "w")),
    "root_schema_99": _zarr_json("zarr.json", lambda d: d["attributes"]["kdil_dataset"].__setitem__("schema_version", 99)),
    "meta_episodes_a_list_of_text": _zarr_json("meta/zarr.json", lambda d: d["attributes"].__setitem__("episodes", ["x"])),
    "episode_without_objects": _zarr_json("meta/zarr.json", lambda d: d["attributes"]["episodes"][1].pop("objects")),
    "episode_length_wrong": _zarr_json("meta/zarr.json", lambda d: d["attributes"]["episodes"][1].__setitem__("length", 70)),
    "episode_length_huge": _zarr_json("meta/zarr.json", lambda d: d["attributes"]["episodes"][1].__setitem__(
        "length", 10**400)),
    "meta_nested_deep": _write("meta/zarr.json", b"[" * 100_000 + b"]" * 100_000),
    "state_chunk_deleted": lambda ds: (ds / "data/state/c/0/0").unlink(),
    "state_chunk_garbage": _write("data/state/c/0/0", b"\x00garbage" * 8),
    "rgb_chunk_deleted": lambda ds: (ds / "data/front/rgb/c/6/0/0/0").unlink(),
    "rgb_chunk_garbage": _write("data/front/rgb/c/6/0/0/0", b"\x07" * 64),
    "episode_ends_chunk_deleted": lambda ds: (ds / "meta/episode_ends/c/0").unlink(),
    "episode_ends_chunk_garbage": _write("meta/episode_ends/c/0", b"junk"),
    "state_dtype_edited": _zarr_json("data/state/zarr.json", lambda d: d.__setitem__("data_type", "int8")),
    "state_dtype_unknown": _zarr_json("data/state/zarr.json", lambda d: d.__setitem__("data_type", "float128x")),
    "state_shape_edited": _zarr_json("data/state/zarr.json", lambda d: d.__setitem__("shape", [12, 7])),
    "state_shape_huge": _zarr_json("data/state/zarr.json", lambda d: d.__setitem__("shape", [10**400, 10])),
    "state_zarr_json_missing": lambda ds: (ds / "data/state/zarr.json").unlink(),
    "state_array_deleted": lambda ds: shutil.rmtree(ds / "data/state"),
    "rgb_shape_edited": _zarr_json("data/front/rgb/zarr.json", lambda d: d.__setitem__("shape", [12, 32, 40])),
    "codec_unknown": _zarr_json("data/state/zarr.json", lambda d: d["codecs"][1].__setitem__("name", "lzma9000")),
}
DATASET_COMMANDS = {
    "verify": ("dataset", "verify", "sessions/s/ds.zarr"),
    "train": ("train", "s", "--obs", "oracle", "--steps", "1", "--tiny", *S),
}


@pytest.fixture(scope="module")
def pristine(tmp_path_factory: pytest.TempPathFactory) -> Path:
    world = build_world(tmp_path_factory.mktemp("pristine"))
    (world / "notes.json").write_text('{"my": "notes"}')
    return world


@pytest.fixture(autouse=True)
def serve_returns(monkeypatch) -> None:
    """A server that did start stops at once (the case then fails on exit status 0, not by hanging)."""
    import kdil_studio.studio.app as app

    def interrupt(_seconds: float) -> None:
        raise KeyboardInterrupt
    monkeypatch.setattr(app.time, "sleep", interrupt)


@pytest.mark.parametrize("case", sorted(ARGS))
def test_bad_arguments(case: str, pristine: Path, tmp_path: Path) -> None:
    world = fresh(pristine, tmp_path)
    before = tree_digest(world)
    assert_refused(kdil(*ARGS[case], cwd=world), before, world)


@pytest.mark.parametrize("command", sorted(DATASET_COMMANDS))
@pytest.mark.parametrize("case", sorted(DATASET_DAMAGE))
def test_damaged_dataset(case: str, command: str, pristine: Path, tmp_path: Path) -> None:
    world = fresh(pristine, tmp_path)
    DATASET_DAMAGE[case](world / "sessions" / "s" / "ds.zarr")
    before = tree_digest(world)
    assert_refused(kdil(*DATASET_COMMANDS[command], cwd=world), before, world)


def test_a_busy_port_is_refused_unless_port_0(pristine: Path, tmp_path: Path) -> None:
    world = fresh(pristine, tmp_path)
    before = tree_digest(world)
    with socket.socket() as blocker:
        blocker.bind(("127.0.0.1", 0))
        blocker.listen()
        port = blocker.getsockname()[1]
        outcome = kdil("serve", "s", "--port", str(port), *S, cwd=world)
    assert_refused(outcome, before, world, f"port {port}", "--port 0")
