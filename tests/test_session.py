"""The session owns its task and templates: what is annotated is what trains.

- session.json version 2 (task, split, cloud) and the migration from version 1;
- ``session new`` / ``session show`` on the command line;
- a session whose roles are no preset's, annotated through the studio model on its own
  (simulator-free) dataset, trains and is evaluated offline on its held-out episode; the
  run names the session templates' hashes; an edited keypoint changes the hash and the
  cached matches;
- a version-1 session opens and trains as version 1 did: the shipped templates, the rig's
  cloud, the table left out by the segmentation, RANSAC seed 0.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import kdil_studio.session.format as fmt
from kdil_studio.data.dataset import EpisodeDataset
from kdil_studio.data.episode import Episode
from kdil_studio.errors import FormatError, InputError, NotFoundError
from kdil_studio.policy.config import tiny_config
from kdil_studio.policy.train_session import train_session
from kdil_studio.session import Session, SessionStore
from kdil_studio.session.task import EpisodeRef, Role, Split, TaskSpec
from kdil_studio.session.templates import file_hash
from kdil_studio.studio.model import Studio
from test_studio_state import extractor, studio_data  # noqa: F401  (shared fixtures)

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def kdil(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "kdil_studio.cli", *args], capture_output=True, text=True, timeout=300)


def one_line_error(result: subprocess.CompletedProcess, needle: str) -> None:
    lines = result.stderr.strip().splitlines()
    assert result.returncode == 2 and len(lines) == 1 and lines[0].startswith("error: ") and needle in lines[0], \
        result.stderr
    assert "Traceback" not in result.stderr + result.stdout


V1 = {"schema_version": 1, "name": "old", "revision": 3, "datasets": ["mug_seen.zarr"],
      "backend": {"name": "kdil-dense", "weights": None, "device": "cpu"}, "cameras": [],
      "workspace": {"lower": [0.25, -0.38, -0.005], "upper": [0.80, 0.38, 0.35]}, "voxel_size": 0.004,
      "current": {"dataset": "mug_seen.zarr", "episode": 0, "frame": 0, "object": "mug"},
      "templates": {"coaster": {"name": "coaster", "source": None, "backend": None, "keypoints": []},
                    "mug": {"name": "mug", "source": None, "backend": None, "keypoints": []}},
      "view": {"color_mode": "rgb", "point_size": 0.004, "selected_keypoint": None, "fps_k": 8,
               "fps_weights": [1.0, 0.5, 1.0], "fps_seed": 0},
      "matches": {"mug": "matches/mug.json"}}
"""A session file as version 1 wrote it (the studio's defaults)."""


# --------------------------------------------------------------------------- the format


def test_version_1_migrates_and_the_first_change_writes_version_2(tmp_path):
    migrated = fmt.validate(fmt.migrate(json.loads(json.dumps(V1))))
    assert migrated["schema_version"] == 2 and migrated["task"] is None and "matches" not in migrated
    assert migrated["cloud"] == {**fmt.DEFAULT_CLOUD, "workspace": V1["workspace"]}
    assert migrated["templates"] == V1["templates"] and migrated["current"] == V1["current"]
    (tmp_path / "old").mkdir()
    (tmp_path / "old" / "session.json").write_text(json.dumps(V1))
    store = SessionStore(tmp_path / "old")
    assert store.data["schema_version"] == 2
    assert json.loads((tmp_path / "old" / "session.json").read_text())["schema_version"] == 1  # read only
    store.update(lambda d: d["view"].__setitem__("fps_k", 9))
    on_disk = json.loads((tmp_path / "old" / "session.json").read_text())
    assert on_disk["schema_version"] == 2 and on_disk["view"]["fps_k"] == 9 and on_disk["revision"] == 4


def test_task_and_split_validation():
    task = TaskSpec("pour", (Role("saucer", True), Role("cup")))
    assert TaskSpec.from_dict(task.to_dict()) == task
    assert task.role_names == ["saucer", "cup"] and task.yaw_symmetric == ["saucer"] and task.state_dim == 10
    for bad, needle in (({"name": "x", "roles": []}, "1 to 8"), ({"name": "x", "roles": [{"name": "a/b"}]}, "a/b"),
                        ({"name": "x", "roles": [{"name": "a"}, {"name": "a"}]}, "differ"),
                        ({"name": "x", "roles": [{"name": "a"}], "state_layout": "joints"}, "state layout"),
                        ({"name": "x", "roles": [{"name": "a", "yaw_symmetric": "yes"}]}, "yaw_symmetric")):
        with pytest.raises(FormatError, match=needle):
            TaskSpec.from_dict(bad)
    split = Split((EpisodeRef("a.zarr", 2),), ("mug_tall",))
    assert split.holds_out(EpisodeRef("a.zarr", 2), {}) and split.holds_out(EpisodeRef("b.zarr", 0),
                                                                              {"instance": "mug_tall"})
    assert not split.holds_out(EpisodeRef("a.zarr", 1), {"instance": "mug_classic"})
    assert Split.from_dict(split.to_dict()) == split


def test_session_new_and_show_on_the_command_line(tmp_path):
    root = str(tmp_path)
    made = kdil("session", "new", "pour", "--roles", "saucer,cup", "--yaw-symmetric", "saucer",
                "--workspace", "0.2,-0.4,-0.01,0.9,0.4,0.3", "--root", root)
    assert made.returncode == 0, made.stderr
    shown = json.loads(kdil("session", "show", "pour", "--json", "--root", root).stdout)
    assert shown["task"]["roles"] == [{"name": "saucer", "yaw_symmetric": True}, {"name": "cup", "yaw_symmetric": False}]
    assert shown["task"]["simulator"] is None and shown["cloud"]["workspace"]["upper"] == [0.9, 0.4, 0.3]
    assert shown["templates"] == {"saucer": {"file": None}, "cup": {"file": None}} and shown["datasets"] == []
    preset = kdil("session", "new", "m", "--preset", "mug", "--root", root)
    assert preset.returncode == 0 and "mug: coaster (yaw-symmetric), mug" in preset.stdout
    shown = json.loads(kdil("session", "show", "m", "--json", "--root", root).stdout)
    assert shown["task"]["simulator"] == "mug" and "mug_tall_red" in shown["split"]["held_out_instances"]
    one_line_error(kdil("session", "new", "m", "--preset", "mug", "--root", root), "already exists")
    one_line_error(kdil("session", "new", "x", "--roles", "a/b", "--root", root), "role 'a/b'")
    one_line_error(kdil("session", "new", "x", "--preset", "teapot", "--root", root), "unknown preset")
    one_line_error(kdil("session", "new", "x", "--root", root), "either --preset")
    one_line_error(kdil("session", "new", "x", "--roles", "a", "--yaw-symmetric", "b", "--root", root), "not among")
    one_line_error(kdil("session", "new", "x", "--roles", "a", "--workspace", "1,2,3", "--root", root), "6 numbers")
    one_line_error(kdil("session", "show", "nosuch", "--root", root), "no session")
    assert not (tmp_path / "x").exists()
    fast = kdil("session", "new", "f", "--preset", "tool", "--pixel-stride", "3", "--feature-crop", "32", "--root", root)
    assert fast.returncode == 0 and "pixel stride 3, features within 32 px of the objects" in fast.stdout
    cloud = json.loads(kdil("session", "show", "f", "--json", "--root", root).stdout)["cloud"]
    assert (cloud["pixel_stride"], cloud["feature_crop"], cloud["voxel"]) == (3, 32, 0.004)
    assert "pixel_stride" not in json.loads(kdil("session", "show", "m", "--json", "--root", root).stdout)["cloud"]


# --------------------------------------------------------------------------- your own task


def _recordings(path: Path, source: Path, starts: list[int], length: int = 12) -> None:
    """A dataset of ``len(starts)`` recordings cut from the simulated mug episode at ``source``,
    as an importer would write them: objects "saucer" and "cup", no simulator fields."""
    src = EpisodeDataset.open(source).episode(0)
    keys = [k for k in EpisodeDataset.open(source).keys if k not in ("keypoints_gt", "object_pose")]
    ds = EpisodeDataset.create(path, EpisodeDataset.open(source).cameras)
    for s in starts:
        frames = {k: np.ascontiguousarray(src.array(k)[s:s + length]) for k in keys}
        ds.append(Episode(task="pour", instance=None, seed=s, cameras=ds.cameras, objects=["saucer", "cup"],
                          keypoint_names=[], frames=frames, success=True))


def test_your_own_roles_annotated_in_the_studio_train_and_evaluate_offline(tmp_path, studio_data, extractor):
    root = tmp_path
    assert kdil("session", "new", "pour", "--roles", "saucer,cup", "--yaw-symmetric", "saucer", "--task", "pour",
                "--root", str(root)).returncode == 0
    sess = Session.open("pour", root)
    sess.store.update(lambda d: d["backend"].update(weights=str(studio_data["weights"])))
    _recordings(sess.folder / "rec.zarr", studio_data["dataset"], [0, 4, 8])
    sess.store.update(lambda d: d["split"].__setitem__("held_out_episodes", [{"dataset": "rec.zarr", "episode": 2}]))

    studio = Studio(SessionStore(sess.folder), extractor=extractor)
    assert studio.roles() == ["saucer", "cup"] and studio.role == "cup"
    with pytest.raises(NotFoundError, match="role 'saucer' has no template"):
        train_session("pour", obs="fine", steps=2, root=root, config=tiny_config())
    studio.sample(k=6, seed=0)
    studio.set_object("saucer")
    studio.sample(k=4, seed=0)
    templates = sess.folder / "templates"
    hashes = {r: file_hash(templates / f"{r}.json") for r in ("saucer", "cup")}

    run = train_session("pour", obs="fine", steps=2, root=root, config=tiny_config(), run="a")
    info = json.loads((run / "run.json").read_text())
    assert info["templates"] == hashes  # the run names the session's templates...
    assert {r: file_hash(run / "templates" / f"{r}.json") for r in hashes} == hashes  # ...and keeps them
    assert info["task"]["name"] == "pour" and info["roles"] == ["saucer", "cup"]
    assert info["episodes"] == [{"dataset": "rec.zarr", "episode": 0}, {"dataset": "rec.zarr", "episode": 1}]
    assert info["held_out"] == [{"dataset": "rec.zarr", "episode": 2}]
    config = json.loads((run / "config.json").read_text())["config"]
    assert config["n_keypoints"] == 10 and len(config["yaw_symmetric"]) == 1
    assert sorted(config["yaw_symmetric"][0]) == [0, 1, 2, 3]  # the saucer's four keypoints come first
    evaluation = json.loads((run / "checkpoints" / "eval.json").read_text())
    assert evaluation["episodes"] == 1 and evaluation["step"] == 2
    for key in ("heldout_pos_mm", "heldout_rot_deg", "heldout_grip_mm", "heldout_t0_pos_mm", "heldout_t0_rot_deg"):
        assert np.isfinite(evaluation[key]) and evaluation[key] >= 0
    last = json.loads((run / "metrics.jsonl").read_text().splitlines()[-1])
    assert last["heldout_pos_mm"] == evaluation["heldout_pos_mm"]  # the Train tab plots these
    matched = json.loads((run / "matches.json").read_text())["episodes"]
    assert [(m["dataset"], m["episode"]) for m in matched] == [("rec.zarr", 0), ("rec.zarr", 1), ("rec.zarr", 2)]
    assert studio.run_matches("a")["rows"][0]["results"]["cup"].positions.shape == (6, 3)

    from kdil_studio.sim.rollouts import rollout_run

    with pytest.raises(InputError, match="no simulator"):
        rollout_run(run, episodes=1)

    # Editing a keypoint changes the template's hash, so the next run observes afresh.
    studio.set_object("cup")
    studio.rename_keypoint(0, "lip")
    assert file_hash(templates / "cup.json") != hashes["cup"]
    assert file_hash(templates / "saucer.json") == hashes["saucer"]
    run_b = train_session("pour", obs="fine", steps=2, root=root, config=tiny_config(), run="b")
    assert json.loads((run_b / "run.json").read_text())["templates"]["cup"] == file_hash(templates / "cup.json")
    assert len(list((sess.folder / "matches" / "cup").iterdir())) == 2  # two cache keys: before and after
    assert len(list((sess.folder / "matches" / "saucer").iterdir())) == 1  # unchanged: reused

    # An empty draft has no file: training is refused, naming the role.
    studio.clear_template()
    assert not (templates / "cup.json").exists()
    with pytest.raises(NotFoundError, match="role 'cup'"):
        train_session("pour", obs="fine", steps=2, root=root, config=tiny_config(), run="c")
    assert not (run.parent / "c").exists()


# --------------------------------------------------------------------------- version 1


def test_a_version_1_session_trains_as_version_1_did(tmp_path, studio_data):
    from kdil_studio.features.registry import get_extractor
    from kdil_studio.geometry.cloud import View, lift_views
    from kdil_studio.geometry.scene import extract_view
    from kdil_studio.matching.pipeline import match
    from kdil_studio.bench.scenes import VOXEL_M, WORKSPACE
    from kdil_studio.template.packaged import load_shipped, shipped_path

    folder = tmp_path / "old"
    folder.mkdir()
    (folder / "mug_seen.zarr").symlink_to(studio_data["dataset"], target_is_directory=True)
    (folder / "session.json").write_text(json.dumps(V1))
    one_line_error(kdil("train", "old", "--steps", "2", "--root", str(tmp_path)), "declares no task")
    done = kdil("train", "old", "--task", "mug", "--obs", "fine", "--steps", "2", "--tiny", "--root", str(tmp_path))
    assert done.returncode == 0, done.stderr
    assert "now declares the mug task" in done.stdout and "the shipped mug template" in done.stdout
    sess = Session(folder)
    assert sess.task.role_names == ["coaster", "mug"] and sess.task.yaw_symmetric == ["coaster"]
    for role in ("coaster", "mug"):  # seeded with what version 1 trained on, byte for byte
        assert (folder / "templates" / f"{role}.json").read_bytes() == shipped_path(role).read_bytes()
    np.testing.assert_allclose(sess.data["cloud"]["workspace"]["lower"], WORKSPACE.lower, atol=1e-7)
    np.testing.assert_allclose(sess.data["cloud"]["workspace"]["upper"], WORKSPACE.upper, atol=1e-7)
    assert sess.cloud.workspace.lower.tolist() == WORKSPACE.lower.tolist() and sess.cloud.voxel == VOXEL_M

    # The observation version 1 made: both cameras lifted into the evaluation box, 4 mm voxels,
    # the table and background left out by the segmentation, each shipped template matched (fine, seed 0).
    ds = EpisodeDataset.open(studio_data["dataset"])
    frame = ds.episode(0).frame(0)
    ext = get_extractor()
    views = [View(frame[f"{c.name}/rgb"], frame[f"{c.name}/depth"], c, i,
                  features=extract_view(ext, frame[f"{c.name}/rgb"], frame[f"{c.name}/depth"], c, None))
             for i, c in enumerate(ds.cameras)]
    cloud = lift_views(views, WORKSPACE, VOXEL_M)
    labels = np.full(len(cloud), -1)
    for i, c in enumerate(ds.cameras):
        sel = cloud.camera_index == i
        labels[sel] = frame[f"{c.name}/segmentation"][cloud.pixels[sel, 1], cloud.pixels[sel, 0]]
    objects = cloud.select(np.flatnonzero(labels >= 0))
    expected = np.concatenate([match(load_shipped(r), objects, method="fine", seed=0).positions
                               for r in ("coaster", "mug")])
    run = folder / "runs" / "mug_fine_s0"
    got = json.loads((run / "matches.json").read_text())["episodes"][0]["results"]
    np.testing.assert_array_equal(np.concatenate([np.asarray(got[r]["positions"], np.float32)
                                                  for r in ("coaster", "mug")]), expected)
    config = json.loads((run / "config.json").read_text())["config"]
    assert config["n_keypoints"] == 12 and config["obs_source"] == "fine"
    assert sorted(config["yaw_symmetric"][0]) == [0, 1, 2, 3, 4]  # the coaster's five keypoints
    one_line_error(kdil("train", "old", "--task", "tool", "--steps", "2", "--root", str(tmp_path)),
                   "declares task 'mug'")
