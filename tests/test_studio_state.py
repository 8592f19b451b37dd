"""The studio without a browser: picking, undo/redo, path confinement, autosave, multi-client
writes, FPS in the mask, heatmaps, matching, and an exported template that matches back
onto its own frame.

A one-episode mug dataset is simulated once per test session (shared with
test_studio_browser.py); features come from a kdil-dense network with random weights
saved in a temp folder, so no test depends on the shipped weights.
"""

from __future__ import annotations

import json
import multiprocessing
import os
import threading
from pathlib import Path

import numpy as np
import pytest
import torch

from kdil_studio.errors import FormatError, InputError, NotFoundError
from kdil_studio.geometry.cloud import SemanticCloud
from kdil_studio.matching.pipeline import match as match_template
import kdil_studio.session.format as fmt
from kdil_studio.geometry.scene import cluster_labels
from kdil_studio.session.store import SessionStore, open_or_create
from kdil_studio.session.templates import file_hash
from kdil_studio.studio.model import Studio, confine
from kdil_studio.studio.scene import FrameKey, nearest_point, pick
from kdil_studio.template.model import KnowledgeTemplate


# --------------------------------------------------------------------------- shared fixtures


@pytest.fixture(scope="session")
def studio_data(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """A simulated mug episode (both cameras) and random kdil-dense weights, built once."""
    from kdil_studio.features.dense import DenseConfig, DenseNet, save_weights
    from kdil_studio.sim.generate import generate

    base = tmp_path_factory.getbasetemp() / "studio-data"
    dataset = base / "mug_seen.zarr"
    weights = base / "w.pt"
    if not weights.exists():
        torch.manual_seed(0)
        save_weights(DenseNet(DenseConfig()), weights, training={})
    if not dataset.exists():
        generate("mug", 1, "seen", 0, base / "partial.zarr")
        (base / "partial.zarr").rename(dataset)
    return {"dataset": dataset, "weights": weights}


@pytest.fixture(scope="session")
def extractor(studio_data):
    from kdil_studio.features.registry import get_extractor

    return get_extractor("kdil-dense", weights=studio_data["weights"])


def make_session(root: Path, name: str, studio_data: dict[str, Path], preset: str | None = None) -> Path:
    """``root/name/`` with the shared dataset linked in (a listed dataset may be a link); with
    ``preset``, the session declares that simulated task (else none)."""
    folder = root / name
    folder.mkdir(parents=True)
    (folder / "mug_seen.zarr").symlink_to(studio_data["dataset"], target_is_directory=True)
    backend = {"name": "kdil-dense", "weights": str(studio_data["weights"]), "device": "cpu"}
    if preset is None:
        open_or_create(name, root, backend=backend)
    else:
        from kdil_studio.sim.presets import create_preset_session

        create_preset_session(name, preset, root, backend=backend)
    return folder


@pytest.fixture
def studio(tmp_path, studio_data, extractor) -> Studio:
    make_session(tmp_path, "s", studio_data)
    return Studio(SessionStore(tmp_path / "s"), extractor=extractor)


def ray_to(point: np.ndarray, eye=(1.2, -0.4, 0.7)) -> tuple[np.ndarray, np.ndarray]:
    eye = np.asarray(eye, np.float32)
    return eye, np.asarray(point, np.float32) - eye


def visible_object_point(studio: Studio, eye=(1.2, -0.4, 0.7)) -> int:
    """Index of a mask point that the ray from ``eye`` picks itself (not occluded)."""
    scene = studio.scene()
    pts = scene.cloud.points
    for i in np.flatnonzero(studio.object_mask())[::7]:
        o, d = ray_to(pts[i], eye)
        if pick(pts, o, d) == i:
            return int(i)
    raise AssertionError("no visible object point")


# --------------------------------------------------------------------------- pure helpers


def test_pick_returns_the_front_point_nearest_the_ray():
    pts = np.array([[0, 0, 1.0], [0, 0, 2.0], [0.003, 0, 0.5], [0.05, 0, 0.3]], np.float32)
    # The ray along +z passes 0, 1 (on it) and 2 (3 mm off): the front one within 6 mm is 2.
    assert pick(pts, (0, 0, 0), (0, 0, 1)) == 2
    assert pick(pts, (0, 0, 0), (0, 0, 1), radius=0.001) == 0
    assert pick(pts, (0, 0, 0), (0, 0, -1)) is None  # behind the origin
    assert pick(pts, (0, 0, 0), (1, 0, 0)) is None
    assert pick(pts[:0], (0, 0, 0), (0, 0, 1)) is None
    assert nearest_point(pts, (0.04, 0, 0.31)) == 3


def test_confine_refuses_paths_out_of_the_session(tmp_path):
    base = tmp_path / "s"
    (base / "templates").mkdir(parents=True)
    outside = tmp_path / "elsewhere"
    outside.mkdir()
    (base / "out").symlink_to(outside, target_is_directory=True)
    assert confine(base, "templates/x.json") == base / "templates" / "x.json"
    for bad, word in (("/etc/passwd", "absolute"), ("../x.json", "'..'"), ("templates/../../x", "'..'"),
                      ("~/x", "absolute"), ("out/x.json", "outside"), ("", "empty")):
        with pytest.raises(InputError, match=word):
            confine(base, bad)
    # A dataset folder of the session (linked from elsewhere) is an allowed root.
    assert confine(base, "out/x.json", roots=[outside]) == base / "out" / "x.json"


def test_session_file_validation_names_the_field(tmp_path):
    good = fmt.new_session("s", ["a.zarr"])
    assert fmt.validate(good)["view"]["color_mode"] == "rgb"
    cloud = good["cloud"]
    cases = [
        ({"schema_version": 9}, "schema_version"),
        ({"cloud": {**cloud, "workspace": {"lower": [0, 0], "upper": [1, 1, 1]}}}, "cloud.workspace.lower"),
        ({"cloud": {**cloud, "workspace": {"lower": [1, 0, 0], "upper": [0, 1, 1]}}}, "cloud: cloud workspace"),
        ({"view": {**good["view"], "color_mode": "rainbow"}}, "view.color_mode"),
        ({"templates": {"mug": {"name": "m", "keypoints": [{"name": "a", "position": [0, 0], "feature": [1.0]}]}}},
         r"templates.mug.keypoints\[0\].position"),
        ({"typo": 1}, "typo: unknown field"),
        ({"cloud": {**cloud, "voxel": 0}}, "cloud voxel"),
        ({"task": {"name": "t", "roles": [{"name": "../x"}]}}, "role '../x'"),
        ({"templates": {"a/b": fmt.empty_template("x")}}, "role 'a/b'"),
        ({"view": {**good["view"], "fps_k": 10**400}}, "view.fps_k"),
        ({"datasets": ["../../etc.zarr"]}, "datasets"),
        ({"templates": {"mug": {"name": "m", "keypoints": [{"name": "a", "position": [0, 0, 0], "feature": [1.0],
                                                            "views": [{"dataset": "a.zarr", "episode": 0}]}]}}},
         r"templates.mug.keypoints\[0\].views\[0\]: expected an object with dataset"),
        ({"templates": {"mug": {"name": "m", "keypoints": [{"name": "a", "position": [0, 0, 0], "feature": [1.0],
                                                            "views": [{"dataset": "a.zarr", "episode": 0, "frame": 1,
                                                                       "point": 3, "position": [0, 0, 0],
                                                                       "feature": [1.0, 2.0]}]}]}}},
         r"templates.mug.keypoints\[0\].views\[0\].feature"),
        ({"templates": {"mug": {"name": "m", "keypoints": [{"name": "a", "position": [0, 0, 0], "feature": [1.0],
                                                            "prior_views": 65}]}}},
         r"templates.mug.keypoints\[0\].prior_views"),
    ]
    for patch, field in cases:
        with pytest.raises(FormatError, match=field):
            fmt.validate({**good, **patch})
    path = tmp_path / "session.json"
    path.write_text("{ not json")
    with pytest.raises(FormatError, match="line 1"):
        fmt.load_session(path)
    with pytest.raises(NotFoundError):
        fmt.load_session(tmp_path / "missing.json")


def test_cluster_labels_without_segmentation_finds_objects_on_a_table():
    rng = np.random.default_rng(0)
    table = np.c_[rng.uniform(0, 0.6, (6000, 2)), rng.normal(0, 0.001, 6000)]
    box_a = rng.uniform([0.1, 0.1, 0.01], [0.16, 0.16, 0.10], (1500, 3))
    box_b = rng.uniform([0.4, 0.4, 0.01], [0.44, 0.44, 0.05], (600, 3))
    pts = np.concatenate([table, box_a, box_b]).astype(np.float32)
    n = len(pts)
    cloud = SemanticCloud(pts, np.zeros((n, 3), np.uint8), None, np.full((n, 2), -1, np.int32),
                          np.full(n, -1, np.int16))
    labels = cluster_labels(cloud)
    assert (labels[:6000] == -1).mean() > 0.95
    assert (labels[6000:7500] == 0).mean() > 0.95  # the larger box is cluster 0
    assert (labels[7500:] == 1).mean() > 0.95


# --------------------------------------------------------------------------- the studio


def test_scene_is_float32_with_features_and_object_masks(studio):
    scene = studio.scene()
    c = scene.cloud
    assert c.points.dtype == np.float32 and c.features.dtype == np.float32
    assert c.features.shape == (len(c), studio.extractor.dim)
    assert 5_000 < len(c) < 150_000
    assert scene.roles == ["coaster", "mug"] and scene.from_segmentation
    assert studio.role == "mug"  # the manipulated object is selected first
    assert set(studio.data["templates"]) == {"coaster", "mug"}  # one template per object of the task
    mug = scene.object_mask("mug")
    assert 300 < mug.sum() < 20_000
    # The mug stands on the table: its points lie above z = 0 and inside a ~0.2 m box.
    extent = c.points[mug].max(0) - c.points[mug].min(0)
    assert np.all(extent < 0.25) and c.points[mug][:, 2].min() > -0.01
    assert scene.pca_colors().shape == (len(c), 3)


def test_click_adds_keypoint_at_the_picked_point_and_undo_redo(studio):
    scene = studio.scene()
    i = visible_object_point(studio)
    o, d = ray_to(scene.cloud.points[i])
    k = studio.add_keypoint_at(o, d)
    assert k == 0
    kp = studio.draft()["keypoints"][0]
    np.testing.assert_allclose(kp["position"], scene.cloud.points[i], atol=1e-6)
    np.testing.assert_allclose(kp["feature"], scene.cloud.features[i], atol=1e-6)
    assert kp["pixel"] is not None and kp["camera"] in (0, 1)
    assert studio.add_keypoint_at(o, -d) is None  # a ray pointing away hits nothing
    # More keypoints, rename, reorder, delete; then undo everything step by step.
    mask_idx = np.flatnonzero(studio.object_mask())
    studio.add_keypoint(int(mask_idx[10]))
    studio.add_keypoint(int(mask_idx[20]), name="rim")
    studio.rename_keypoint(0, "handle")
    with pytest.raises(InputError, match="already used"):
        studio.rename_keypoint(1, "rim")
    studio.reorder_keypoint(2, 0)
    assert [k["name"] for k in studio.draft()["keypoints"]] == ["rim", "handle", "kp01"]
    studio.delete_keypoint(1)
    states = [[k["name"] for k in studio.draft()["keypoints"]]]
    assert states[0] == ["rim", "kp01"]
    expected_back = [["rim", "handle", "kp01"], ["handle", "kp01", "rim"], ["kp00", "kp01", "rim"], ["kp00", "kp01"],
                     ["kp00"], []]
    for names in expected_back:
        assert studio.undo()
        assert [k["name"] for k in studio.draft()["keypoints"]] == names
    assert not studio.undo()
    for names in reversed([states[0], *expected_back[:-1]]):
        assert studio.redo()
        assert [k["name"] for k in studio.draft()["keypoints"]] == names
    assert not studio.redo()


def test_move_snaps_to_the_nearest_cloud_point_and_source_frame_is_enforced(studio):
    pts = studio.scene().cloud.points
    idx = np.flatnonzero(studio.object_mask())
    studio.add_keypoint(int(idx[0]))
    target = pts[idx[50]] + np.float32(0.0004)
    p = studio.move_keypoint(0, target)
    assert p == nearest_point(pts, target)
    np.testing.assert_allclose(studio.draft()["keypoints"][0]["position"], pts[p], atol=1e-7)
    studio.set_frame(frame=3)
    with pytest.raises(InputError, match="frame 0"):
        studio.add_keypoint(0)
    studio.set_frame(frame=0)
    studio.add_keypoint(int(idx[5]))
    assert len(studio.draft()["keypoints"]) == 2


def test_views_on_other_frames_average_into_the_template_and_follow_edits(studio):
    from kdil_studio.template.model import mean_feature

    idx = np.flatnonzero(studio.object_mask())
    for j in (0, 40, 80):
        studio.add_keypoint(int(idx[j]))
    studio.set_part(1, "rim")
    path = studio.templates_dir / f"{studio.role}.json"
    own = KnowledgeTemplate.load(path).keypoints[1].feature
    with pytest.raises(InputError, match="the frame template .* is made on"):
        studio.add_view(int(idx[41]), 1)
    studio.set_frame(frame=3)
    scene = studio.scene()
    other = int(np.flatnonzero(studio.object_mask())[40])
    assert studio.add_view(other, 1, expect="kp01") == 1
    kp = KnowledgeTemplate.load(path).keypoints[1]
    assert kp.views == 2 and kp.part == "rim"
    np.testing.assert_allclose(kp.feature, mean_feature(np.stack([own, scene.cloud.features[other]])), atol=1e-6)
    assert KnowledgeTemplate.load(path).keypoints[0].views == 1
    # a second click on the same frame replaces that frame's view; a click ray picks like add keypoint
    o, d = ray_to(scene.cloud.points[other])
    studio.add_view_at(o, d, 1)
    assert len(studio.draft()["keypoints"][1]["views"]) == 1
    assert studio.add_view_at(np.array([0.5, 0, 5.0]), np.array([0, 0, 1.0]), 1) is None  # a ray into the sky
    with pytest.raises(InputError, match="does not exist"):
        studio.add_view(other, 7)
    with pytest.raises(InputError, match="no longer exists"):
        studio.add_view(other, 1, expect="gone")
    # the session file holds the views: a restarted studio reads them back
    again = Studio(SessionStore(studio.folder), extractor=studio.extractor)
    assert len(again.draft()["keypoints"][1]["views"]) == 1
    # drop the views: the template's feature is its own frame's again; undo brings them back
    assert studio.drop_views(1) == 1
    assert np.array_equal(KnowledgeTemplate.load(path).keypoints[1].feature, own)
    assert studio.undo() and KnowledgeTemplate.load(path).keypoints[1].views == 2
    # moving the keypoint (on its own frame) drops its views: they were clicks of the point it was
    studio.set_frame(frame=0)
    studio.move_keypoint(1, studio.scene().cloud.points[idx[45]])
    assert KnowledgeTemplate.load(path).keypoints[1].views == 1 and "views" not in studio.draft()["keypoints"][1]


def test_fps_samples_only_inside_the_mask(studio):
    picked = studio.sample(k=10, weights=(1.0, 0.5, 1.0), seed=3)
    mask = studio.object_mask()
    assert len(picked) == 10 and len(set(picked)) == 10 and mask[picked].all()
    studio.set_object("coaster")
    picked = studio.sample(k=5, weights=(1.0, 0.0, 0.0), seed=0)
    assert studio.object_mask()[picked].all() and studio.scene().labels[picked].tolist() == [0] * 5
    assert studio.data["view"]["fps_k"] == 5
    assert len(studio.draft("mug")["keypoints"]) == 10  # each object has its own template


def test_the_template_records_the_object_surface_around_its_keypoints(studio, tmp_path, studio_data, extractor):
    """The surface fine matching aligns (kdil_studio.matching.surface): the object's points around the
    keypoints on the template's own frame, in the file and kept across a restart and deletions."""
    path = studio.templates_dir / f"{studio.role}.json"
    points, mask = studio.scene().cloud.points, studio.object_mask()
    picked = studio.sample(k=6, seed=1)
    surface = KnowledgeTemplate.load(path).surface
    low, high = points[picked].min(0) - 0.01, points[picked].max(0) + 0.01
    near = mask & np.all((points >= low) & (points <= high), axis=1)
    assert surface is not None and 3 <= len(surface) <= min(int(near.sum()), 2048)
    assert np.all(surface >= low - 1e-6) and np.all(surface <= high + 1e-6)
    if near.sum() <= 2048:  # not thinned: exactly the object's points there
        assert np.array_equal(surface, points[near])
    studio.delete_keypoint(0)
    assert np.array_equal(KnowledgeTemplate.load(path).surface, surface)
    again = Studio(SessionStore(tmp_path / "s"), extractor=extractor)
    assert again.draft()["surface"] == studio.draft()["surface"]
    far = int(np.flatnonzero(mask)[np.argmax(np.linalg.norm(points[mask] - points[picked].mean(0), axis=1))])
    studio.add_keypoint(far)  # a keypoint at the object's far end grows the box: recorded anew
    grown = KnowledgeTemplate.load(path).surface
    assert not np.array_equal(grown, surface) and len(grown) <= 2048
    assert np.all(grown >= np.minimum(low, points[far] - 0.01) - 1e-6)
    studio.clear_template()
    assert "surface" not in studio.draft() and not path.exists()


def test_align_surface_off_drops_the_surface_and_keeps_it_off_until_turned_on(studio, tmp_path, extractor):
    """*Align surface* off: a template for other instances, whose shapes the surface is not."""
    path = studio.templates_dir / f"{studio.role}.json"
    studio.sample(k=6, seed=1)
    recorded = KnowledgeTemplate.load(path).surface
    assert recorded is not None
    studio.set_align_surface(False)
    assert KnowledgeTemplate.load(path).surface is None and "surface" not in studio.draft()
    studio.add_keypoint(int(np.flatnonzero(studio.object_mask())[0]))  # edits record none while off
    assert KnowledgeTemplate.load(path).surface is None
    again = Studio(SessionStore(tmp_path / "s"), extractor=extractor)  # the choice survives a restart
    assert again.draft()["align_surface"] is False and again.template().surface is None
    studio.set_frame(frame=2)
    with pytest.raises(InputError, match="go to that frame"):
        studio.set_align_surface(True)  # the surface is the draft's own frame's
    assert studio.draft()["align_surface"] is False
    studio.set_frame(frame=0)
    studio.set_align_surface(True)
    assert "align_surface" not in studio.draft() and KnowledgeTemplate.load(path).surface is not None
    studio.undo()
    assert KnowledgeTemplate.load(path).surface is None and studio.draft()["align_surface"] is False
    with pytest.raises(InputError, match="true or false"):
        studio.set_align_surface("yes")


def test_autosave_restart_resumes_exactly(tmp_path, studio_data, extractor):
    make_session(tmp_path, "s", studio_data)
    a = Studio(SessionStore(tmp_path / "s"), extractor=extractor)
    a.set_frame(frame=2)
    a.sample(k=6)
    a.rename_keypoint(1, "rim_front")
    a.set_view(color_mode="pca", point_size=0.006, selected_keypoint=1)
    saved = json.loads((tmp_path / "s" / "session.json").read_text())
    assert saved["current"]["frame"] == 2 and saved["view"]["color_mode"] == "pca"
    # A "killed" server: a new Studio on the same folder sees exactly the same state.
    b = Studio(SessionStore(tmp_path / "s"), extractor=extractor)
    assert b.key == FrameKey("mug_seen.zarr", 0, 2)
    assert b.draft("mug") == a.draft("mug") and b.data["view"] == a.data["view"]
    assert [k["name"] for k in b.draft()["keypoints"]][1] == "rim_front"
    assert not list((tmp_path / "s").glob(".session.json.*.tmp"))  # no temp files left behind


def _hammer(folder: str, tag: str, n: int) -> None:
    store = SessionStore(Path(folder))
    for i in range(n):
        store.update(lambda d: d["datasets"].append(f"{tag}{i}.zarr"))


def test_concurrent_writers_never_corrupt_or_lose_edits(tmp_path):
    store = SessionStore.create(tmp_path / "s", fmt.new_session("s", []))
    start_rev = store.data["revision"]
    ctx = multiprocessing.get_context("spawn")
    procs = [ctx.Process(target=_hammer, args=(str(tmp_path / "s"), f"p{j}-", 25)) for j in range(2)]
    threads = [threading.Thread(target=_hammer, args=(str(tmp_path / "s"), f"t{j}-", 25)) for j in range(2)]
    for w in (*procs, *threads):
        w.start()
    for w in (*procs, *threads):
        w.join(60)
    assert all(p.exitcode == 0 for p in procs)
    final = fmt.load_session(tmp_path / "s" / "session.json")
    assert len(final["datasets"]) == 100  # every edit of every writer is there
    assert final["revision"] == start_rev + 100
    # Two clients of one server share one Studio; a second Studio (another server) sees the edits.
    assert store.refresh() and len(store.data["datasets"]) == 100


def test_heatmap_match_and_export_matches_back_onto_its_frame(studio, tmp_path):
    studio.sample(k=8, seed=1)
    tpl = studio.draft()
    sim = studio.heatmap(0)
    assert sim.shape == (len(studio.scene().cloud),) and sim.dtype == np.float32
    own = tpl["keypoints"][0]["point"]
    assert sim[own] == pytest.approx(1.0, abs=1e-5) and sim.max() <= 1.0
    with pytest.raises(InputError, match="select a template keypoint"):
        studio.heatmap(99)
    result = studio.run_match()
    assert result.ok and result.inliers.all()
    # the template records its surface, whose alignment keeps the coarse fit's scale: on its own
    # frame the keypoints come back within a millimetre (keypoint by keypoint they snap back exactly)
    assert np.abs(result.positions - studio.template().positions).max() < 1e-3
    snapped = match_template(studio.template().with_surface(None), studio._match_cloud(studio.scene()))
    assert np.abs(snapped.positions - studio.template().positions).max() < 1e-6
    # Export (UI: a copy in the session's templates/exports/) and read back.
    path = studio.export()
    assert path == studio.folder / "templates" / "exports" / "mug.json"
    assert path.read_bytes() == (studio.folder / "templates" / "mug.json").read_bytes()  # the file training reads
    template = KnowledgeTemplate.load(path)
    assert template.category == "mug" and len(template.keypoints) == 8
    assert template.backend == studio.extractor.backend()
    assert template.provenance.session == "s" and template.provenance.frame == 0
    with pytest.raises(InputError):
        studio.export(out="../escape")
    with pytest.raises(InputError):
        studio.export(out=str(tmp_path / "abs"))
    # The exported file matches onto a freshly built cloud of its own frame within a millimetre (its
    # surface aligned), with ~zero error keypoint by keypoint.
    fresh = Studio(SessionStore(studio.folder), extractor=studio.extractor).scene().cloud
    again = match_template(template, fresh, method="fine", backend=studio.extractor.backend())
    assert again.ok and 1000 * np.linalg.norm(again.positions - template.positions, axis=1).max() < 1.0
    again = match_template(template.with_surface(None), fresh, method="fine", backend=studio.extractor.backend())
    assert again.ok and 1000 * np.linalg.norm(again.positions - template.positions, axis=1).max() < 1e-3


def test_export_template_function_for_the_cli(studio, tmp_path):
    from kdil_studio.studio.app import export_template

    studio.sample(k=5)
    studio.rename_template("mug-v2")
    out = export_template("s", "mug-v2", tmp_path / "out", root=studio.folder.parent)
    assert out == tmp_path / "out" / "mug-v2.json" and len(KnowledgeTemplate.load(out).keypoints) == 5
    assert export_template("s", "mug", tmp_path / "x.json", root=studio.folder.parent) == tmp_path / "x.json"
    inside = export_template("s", "mug", studio.folder / "templates" / "v2", root=studio.folder.parent)
    assert inside == studio.folder / "templates" / "v2" / "mug-v2.json"  # the session's templates/ folder is fine
    for elsewhere in (studio.folder / "runs", studio.folder / "notes.json", studio.folder):
        with pytest.raises(InputError, match="not in its templates/ folder"):
            export_template("s", "mug", elsewhere, root=studio.folder.parent)
    with pytest.raises(InputError, match="2 keypoints|0 keypoints"):
        export_template("s", "coaster", tmp_path, root=studio.folder.parent)
    with pytest.raises(NotFoundError, match="no template"):
        export_template("s", "teapot", tmp_path, root=studio.folder.parent)
    with pytest.raises(NotFoundError, match="no session"):
        export_template("nope", "mug", tmp_path, root=studio.folder.parent)


def test_match_all_caches_results_that_survive_a_restart_and_follow_the_template(studio, extractor):
    studio.sample(k=6)
    seen = []
    out = studio.match_all(progress=lambda i, n: seen.append((i, n)))
    assert seen == [(1, 1)] and out["count"] == 1
    row = out["rows"][0]
    assert row["ok"] and row["failure"] is None and row["inliers"] == 6
    assert out["sha256"] == file_hash(studio.folder / "templates" / "mug.json")
    # A restarted server finds the same results in the matches cache, without matching again.
    again = Studio(SessionStore(studio.folder), extractor=extractor).match_all(cached_only=True)
    assert again["count"] == 1
    np.testing.assert_array_equal(again["rows"][0]["result"].positions, row["result"].positions)
    assert len(list((studio.folder / "matches" / "mug").rglob("*.json"))) == 1
    # An edited template is another cache key: the cache holds nothing for it yet.
    studio.delete_keypoint(5)
    assert studio.match_all(cached_only=True)["count"] == 0
    assert studio.match_all()["rows"][0]["keypoints"] == 5


def test_bad_input_is_an_error_not_a_crash(studio):
    with pytest.raises(InputError, match="frame 9999"):
        studio.set_frame(frame=9999)
    with pytest.raises(InputError, match="not in this session"):
        studio.set_frame(dataset="../other.zarr")
    with pytest.raises(InputError, match="at least 3"):
        studio.run_match()
    with pytest.raises(InputError, match="object 'teapot'"):
        studio.set_object("teapot")
    with pytest.raises(InputError, match="color mode"):
        studio.set_view(color_mode="rainbow")


# --------------------------------------------------------------------------- views, targets, what survives


def test_views_have_their_own_frame_object_and_selection_and_share_templates(studio):
    other = studio.view()
    seen: list = []
    studio.on_change(seen.append)
    other.set_frame(frame=2)
    other.set_object("coaster")
    other.set_view(selected_keypoint=1, color_mode="pca")
    assert studio.key.frame == 0 and studio.role == "mug" and studio.selected is None and studio.color_mode == "rgb"
    assert other.key.frame == 2 and other.role == "coaster" and other.color_mode == "pca"
    assert seen == []  # another view's moves are not this view's business
    other.set_frame(frame=0)
    other.sample(k=4, seed=0)  # a template edit is every view's
    from kdil_studio.studio.events import Change

    assert Change.TEMPLATE in seen and len(studio.draft("coaster")["keypoints"]) == 4
    # The session remembers the last view's place: a restarted server opens there.
    assert Studio(SessionStore(studio.folder), extractor=studio.extractor).role == "coaster"


def test_an_edit_names_its_keypoint_and_finds_it_after_another_reorder(studio):
    studio.sample(k=4, seed=0)
    other = studio.view()
    other.reorder_keypoint(2, 0)  # another browser moves kp02 to the top
    studio.rename_keypoint(2, "spout", expect="kp02")  # this one still shows kp02 at 2
    assert [k["name"] for k in studio.draft()["keypoints"]] == ["spout", "kp00", "kp01", "kp03"]
    other.delete_keypoint(3, expect="kp03")
    with pytest.raises(InputError, match="'kp03' no longer exists"):
        studio.delete_keypoint(3, expect="kp03")
    with pytest.raises(InputError, match="does not exist"):
        studio.rename_keypoint(7, "x")


def test_undo_history_and_the_shown_match_survive_a_restart(studio, extractor):
    studio.sample(k=6, seed=2)
    studio.rename_keypoint(0, "rim")
    result = studio.run_match()
    again = Studio(SessionStore(studio.folder), extractor=extractor)
    assert again.last_match_key == studio.key
    np.testing.assert_array_equal(again.last_match.positions, result.positions)
    assert again.last_match_template.names == studio.template().names
    assert again.undo() and again.draft()["keypoints"][0]["name"] == "kp00"  # the rename, undone after a restart
    assert again.undo() and again.draft()["keypoints"] == [] and not again.undo()
    assert again.redo() and len(again.draft()["keypoints"]) == 6
    # A torn last line (a crash while appending) is skipped; the log goes on after it.
    log = studio.folder / "studio" / "history.jsonl"
    with open(log, "a") as f:
        f.write('{"op": "reco')
    third = Studio(SessionStore(studio.folder), extractor=extractor)
    third.rename_keypoint(1, "handle")
    fourth = Studio(SessionStore(studio.folder), extractor=extractor)
    assert fourth.undo() and fourth.draft()["keypoints"][1]["name"] == "kp01"
    assert fourth.undo() and fourth.draft()["keypoints"] == []


def test_match_error_against_the_ground_truth_of_the_episode(studio):
    studio.sample(k=8, seed=1)
    truth = studio.truth(studio.key, studio.template())
    np.testing.assert_allclose(truth, studio.template().positions, atol=1e-5)  # its own frame: itself
    last = studio.dataset("mug_seen.zarr").episode(0).length - 1
    studio.set_frame(frame=last)  # the mug has been carried: the truth moved with it
    result = studio.run_match()
    truth = studio.truth()
    moved_mm = 1000 * np.linalg.norm(truth - studio.template().positions, axis=1)
    fine_mm = 1000 * np.linalg.norm(result.positions - truth, axis=1)
    top1_mm = 1000 * np.linalg.norm(result.top1_positions - truth, axis=1)
    assert moved_mm.min() > 30, moved_mm
    # The truth lies on the carried mug's surface (where its points are seen), the old positions do not.
    mug = studio.scene().cloud.points[studio.object_mask()]
    gap_mm = 1000 * np.array([np.linalg.norm(mug - p, axis=1).min() for p in truth])
    old_mm = 1000 * np.array([np.linalg.norm(mug - p, axis=1).min() for p in studio.template().positions])
    assert np.median(gap_mm) < 6 and np.median(old_mm) > 20, (gap_mm, old_mm)
    fine_mm = 1000 * np.linalg.norm(result.positions - truth, axis=1)
    assert np.isfinite(fine_mm).all()
    # Once the draft is edited the matched template's source frame is unknown: no truth.
    studio.delete_keypoint(0)
    assert studio.truth() is None


def test_history_log_compacts_and_replays_the_same_stacks(tmp_path):
    from kdil_studio.studio.model import History

    log = tmp_path / "history.jsonl"
    h = History(limit=3, path=log)
    for i in range(20):
        h.record("mug", {"n": i}, {"n": i + 1})
    assert h.undo() == ("mug", {"n": 19}) and h.undo() == ("mug", {"n": 18})
    assert len(log.read_text().splitlines()) <= 4 * 3  # compacted, not 22 lines
    again = History(limit=3, path=log)
    assert again.redo() == ("mug", {"n": 19})  # redo gives the draft after
    assert again.undo() == ("mug", {"n": 18}) and again.undo() == ("mug", {"n": 17}) and again.undo() is None


def test_the_first_view_opens_on_the_task_dataset_not_the_first_by_name(tmp_path, studio_data, extractor):
    from kdil_studio.data.dataset import EpisodeDataset
    from kdil_studio.data.episode import Episode

    folder = make_session(tmp_path, "s", studio_data, preset="mug")
    src = EpisodeDataset.open(studio_data["dataset"])
    frame = src.episode(0).frame(0)
    other = EpisodeDataset.create(folder / "a_drawer.zarr", src.cameras)  # sorts first, another task's objects
    other.append(Episode(cameras=src.cameras, frames={k: v[None] for k, v in frame.items()},
                         objects=["cabinet", "drawer"], task="drawer"))
    store = SessionStore(folder)
    store.update(lambda d: d["current"].update(dataset="a_drawer.zarr"))
    studio = Studio(store, extractor=extractor)
    assert studio.datasets() == ["a_drawer.zarr", "mug_seen.zarr"]
    assert studio.task_datasets() == ["mug_seen.zarr", "a_drawer.zarr"]
    assert studio.key.dataset == "mug_seen.zarr" and studio.role == "mug"
    # Once the user has worked (a keypoint exists), the session's last frame is where a view opens.
    studio.set_frame(dataset="a_drawer.zarr")
    studio.sample(k=3, seed=0)
    assert Studio(SessionStore(folder), extractor=extractor).key.dataset == "a_drawer.zarr"


def test_with_a_feature_crop_the_studio_matches_in_the_cloud_training_matches_in(studio):
    """A session whose cloud extracts features only around the objects (``feature_crop``): the
    studio's Match gives what Match all (the matcher training uses) gives on that frame."""
    studio.store.update(lambda d: d["cloud"].update(pixel_stride=2, feature_crop=16))
    studio.sample(k=6, seed=2)
    shown = studio.run_match()
    trained = studio.match_all()["rows"][0]["result"]
    assert shown.ok and trained.ok
    np.testing.assert_array_equal(shown.positions, trained.positions)
    np.testing.assert_array_equal(shown.feature_distance, trained.feature_distance)


def test_parts_set_in_the_studio_reach_the_template_file_and_survive_edits(studio):
    from kdil_studio.template.model import KnowledgeTemplate

    idx = np.flatnonzero(studio.object_mask())
    for j in (0, 40, 80, 120):
        studio.add_keypoint(int(idx[j]))
    studio.set_part(0, "rim")
    studio.set_part(1, " rim ")
    studio.set_part(2, "handle")

    def parts() -> list:
        return [kp.part for kp in KnowledgeTemplate.load(studio.templates_dir / f"{studio.role}.json").keypoints]

    assert parts() == ["rim", "rim", "handle", None]
    studio.move_keypoint(0, studio.scene().cloud.points[idx[7]])
    studio.reorder_keypoint(0, 3)
    assert parts() == ["rim", "handle", None, "rim"]
    studio.set_part(0, "")
    assert parts() == [None, "handle", None, "rim"]
    assert studio.undo() and parts() == ["rim", "handle", None, "rim"]
    with pytest.raises(InputError, match="part name"):
        studio.set_part(0, "a/b")
    with pytest.raises(InputError, match="does not exist"):
        studio.set_part(9, "rim")
    assert parts() == ["rim", "handle", None, "rim"]


def test_a_draft_started_from_the_shipped_mug_keeps_its_parts():
    from kdil_studio.session.templates import draft_from_template, draft_template, same_template
    from kdil_studio.template.packaged import SHIPPED_DIR, load_shipped

    shipped = load_shipped("mug")
    draft = draft_from_template(shipped, "shipped:mug.json")
    again = draft_template(draft, "mug", None)
    assert [kp.part for kp in again.keypoints] == [kp.part for kp in shipped.keypoints]
    assert {"body", "handle"} == set(shipped.parts)
    assert same_template(draft, SHIPPED_DIR / "mug.json")
    draft["keypoints"][0].pop("part")
    assert not same_template(draft, SHIPPED_DIR / "mug.json")
