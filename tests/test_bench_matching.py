"""bench matching: evaluation scenes, ground truth through part coordinates, oracle matching, scans."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from scipy.spatial import cKDTree

from kdil_studio.bench import matching_accuracy as ma
from kdil_studio.bench import scans
from kdil_studio.bench.scenes import build_atlas, oracle_features, part_coordinates, render_scene, reset_scene
from kdil_studio.matching.pipeline import match
from kdil_studio.sim.objects.registry import list_instances
from kdil_studio.sim.world import SimEnv
from kdil_studio.template.model import FeatureBackend
from kdil_studio.bench.shipped_templates import build_template


@pytest.fixture(scope="module")
def envs():
    made = {}

    def get(task: str, instance: str | None = None) -> SimEnv:
        key = (task, instance)
        if key not in made:
            made[key] = SimEnv(task, instance, render=True)
        return made[key]

    yield get
    for env in made.values():
        env.close()


@pytest.mark.parametrize("task", ["mug", "drawer"])
def test_ground_truth_is_exact_on_the_seen_instance(envs, task):
    """A keypoint's GT on the same instance in a new pose is its rigidly moved position (≤ 2 mm)."""
    env = envs(task)
    role = env.roles.index(task)
    reset_scene(env, 0)
    scene = render_scene(env, None, np.random.default_rng(0))
    obj = np.flatnonzero(scene.object_index == role)
    idx = obj[np.random.default_rng(1).choice(len(obj), 40, replace=False)]
    parts = part_coordinates(env, scene, role)[idx]
    local = scene.body_frame_points()[idx]
    bodies = scene.body[idx]
    atlas = build_atlas(env, role)
    reset_scene(env, 3)  # new pose (and, for the drawer, a new opening)
    scene2 = render_scene(env, None, np.random.default_rng(1))
    truth = atlas.world(parts, scene2.body_poses)
    T = scene2.body_poses[bodies]
    moved = np.einsum("kij,kj->ki", T[:, :3, :3], local) + T[:, :3, 3]
    err = np.linalg.norm(truth - moved, axis=1)
    assert err.max() < 0.002, f"max {err.max() * 1000:.2f} mm"
    if task == "drawer":
        assert not np.allclose(scene.body_poses[bodies], T)  # the tray moved with its slide


def test_oracle_feature_matching_is_within_a_centimetre(envs):
    """Oracle features (part coordinates), one scene each: error < 1 cm.

    Top-1 on an unseen instance (features alone find the corresponding point); coarse+fine
    on the seen instance in a new pose (the template's structure fits exactly). Across
    instances coarse+fine is bounded by the similarity fit and fine's β pull instead
    (about 1.4 cm on this spatula-to-spoon scene), which the benchmark's oracle rows report.
    """
    env = envs("tool")
    role = env.roles.index("tool")
    reset_scene(env, 0)
    scene = render_scene(env, None, np.random.default_rng(0))
    feats = oracle_features(env, scene, role)
    oscene = scene.with_features(feats)
    backend = FeatureBackend(ma.ORACLE, feats.shape[1], "")
    template = build_template(env, oscene, role, backend, kind="fps").template
    parts = ma.keypoint_parts(template, env, oscene, role)
    oracle = ma.oracle_template(template, parts)
    for target, method in ((envs("tool", list_instances("tool")["unseen"][0]), "top1"), (env, "fine")):
        reset_scene(target, ma.SCENE_SEED0)
        tscene = render_scene(target, None, np.random.default_rng(2))
        tscene = tscene.with_features(oracle_features(target, tscene, role))
        truth = build_atlas(target, role).world(parts, tscene.body_poses)
        result = match(oracle, tscene.cloud, method=method)
        err = np.linalg.norm(result.positions - truth, axis=1)
        assert err.mean() < 0.01, f"{method}: mean {err.mean() * 100:.2f} cm"


def test_table_removal_drops_exactly_the_table(envs):
    env = envs("mug")
    reset_scene(env, 4)
    scene = render_scene(env, None, np.random.default_rng(0))
    table_geom = env._geom_names.index("table")
    assert (scene.geom == table_geom).sum() > 5000
    removed = scene.without_table()
    assert not (removed.geom == table_geom).any()
    assert len(removed.cloud) == int((scene.geom != table_geom).sum())
    for i in range(len(env.roles)):
        assert (removed.object_index == i).sum() == (scene.object_index == i).sum() > 100


def test_row_schema_and_table():
    tally = ma.Tally()
    names = ("rim", "handle", "base")
    key = ("mug", "kdil-dense", "fps", "coarse+fine", "in")
    tally.add(key, np.array([0.01, 0.02, 0.05]), 12.0, {"instance": "mug_a", "opening_cm": ma.opening_bin(0.047)},
              hidden=np.array([0, 0, 1], bool), names=names)
    tally.add(key, np.array([0.0, 0.01, 0.01]), 14.0, {"instance": "mug_b", "opening_cm": ma.opening_bin(0.05)},
              hidden=np.array([0, 0, 0], bool), names=names)
    tally.add(key, np.array([0.0, 0.0, 0.03]), 16.0, {"instance": "mug_b", "opening_cm": ma.opening_bin(0.0)},
              hidden=np.array([0, 0, 1], bool), names=names)
    rows = tally.rows(ma.ROW_FIELDS)
    assert len(rows) == 1
    row = rows[0]
    for key in ("category", "backend", "method", "table", "mean_error_cm", "matched_rate", "median_ms"):
        assert key in row
    assert row["mean_error_cm"] == pytest.approx(100 * 0.13 / 9)
    assert row["matched_rate"] == pytest.approx(7 / 9)
    assert row["median_ms"] == pytest.approx(14.0)
    assert row["hidden_rate"] == pytest.approx(2 / 9)
    assert row["visible_mean_error_cm"] == pytest.approx(100 * 0.05 / 7)
    assert row["visible_matched_rate"] == pytest.approx(1.0)
    by_kp = {r["keypoint"]: r for r in tally.keypoint_rows(ma.ROW_FIELDS)}
    assert by_kp["base"]["mean_error_cm"] == pytest.approx(100 * 0.09 / 3)
    assert by_kp["base"]["matched_rate"] == pytest.approx(1 / 3) and by_kp["base"]["hidden_rate"] == pytest.approx(2 / 3)
    assert by_kp["rim"]["hidden_rate"] == 0 and by_kp["rim"]["n_scenes"] == 3
    by_instance = {r["instance"]: r for r in tally.group_rows(ma.ROW_FIELDS, "instance")}
    assert by_instance["mug_a"]["mean_error_cm"] == pytest.approx(100 * 0.08 / 3)
    assert by_instance["mug_b"]["mean_error_cm"] == pytest.approx(100 * 0.05 / 6)
    assert by_instance["mug_b"]["matched_rate"] == pytest.approx(5 / 6) and by_instance["mug_b"]["n_scenes"] == 2
    by_opening = {r["opening_cm"]: r for r in tally.group_rows(ma.ROW_FIELDS, "opening_cm")}
    assert sorted(by_opening) == ["0-1", "4-5"]  # 5 cm, the largest opening, falls in the last bin
    assert by_opening["4-5"]["n_scenes"] == 2 and by_opening["4-5"]["mean_error_cm"] == pytest.approx(100 * 0.10 / 6)
    assert by_opening["0-1"]["matched_rate"] == pytest.approx(2 / 3)  # 3 cm is not matched
    result = {"rows": rows, "instance_rows": tally.group_rows(ma.ROW_FIELDS, "instance"),
              "opening_rows": tally.group_rows(ma.ROW_FIELDS, "opening_cm"),
              "keypoint_rows": tally.keypoint_rows(ma.ROW_FIELDS), "goal": {"target": ma.GOAL, "met": {"mug/fps": True}}, "notes": [],
              "settings": {"n_scenes": 2}, "wall_s": 1.0, "peak_rss_mb": 1.0, "threads": 1}
    json.dumps(result)
    table = ma.format_table(result)
    assert "| mug | kdil-dense | fps | in | - | - | 1.44 / 78% / 14 |" in table
    assert "- mug | kdil-dense | fps: mug_a 2.67 / 67%, mug_b 0.83 / 83%" in table
    assert "- mug | kdil-dense | fps: hidden 22%, visible 0.71 / 100%" in table
    assert "- mug | kdil-dense | fps: 0-1 cm 1.00 / 67% (1), 4-5 cm 1.67 / 83% (2)" in table
    assert "- mug | kdil-dense | fps: rim 0.3 / 100%, handle 1.0 / 100%, base 3.0 / 33% (hidden 67%)" in table


@pytest.mark.skipif(scans.meshes_root() is None, reason=f"no meshes at {scans.MESHES_DIR}")
def test_scan_loader_renders_onto_the_mesh_surface():
    spec = next(s for s in scans.SCANS if s.folder == "mug_gso_cole_blue")
    world = scans.ScanWorld(spec)
    try:
        world.set_pose(np.array([0.55, 0.05, 0.0005]), 0.7)
        scene = render_scene(world, None, np.random.default_rng(0), depth_noise=False, voxel=None,
                             workspace=scans.SCAN_WORKSPACE)
    finally:
        world.close()
    on = scene.object_index == 0
    assert on.sum() > 2000
    dist, _ = cKDTree(scans.surface_points(spec)).query(scene.body_frame_points()[on])
    assert np.percentile(dist, 99) < 0.003 and np.median(dist) < 0.0015


@pytest.mark.skipif(scans.meshes_root() is None, reason=f"no meshes at {scans.MESHES_DIR}")
def test_scan_rows_have_the_fps_template_with_and_without_its_surface_and_extra_views(tmp_path):
    """scans.run on one scan, 3 poses: the FPS template, the same with its surface (fine differs), with
    EXTRA_VIEWS more views (other features, the same 2 matched poses) and the shipped template; the
    oracle matches the FPS one."""
    from kdil_studio.features.dense import DenseConfig, DenseNet, save_weights
    from kdil_studio.features.registry import get_extractor

    torch.manual_seed(0)
    save_weights(DenseNet(DenseConfig()), tmp_path / "random.pt", training={})
    extractor = get_extractor("kdil-dense", weights=tmp_path / "random.pt")
    rows, info = scans.run(extractor, n_poses=3, folders=("mug_gso_cole_blue",))
    got = {(r["backend"], r["template"]) for r in rows if r["table"] == "in" and r["method"] == "top1"}
    assert got == {("kdil-dense", "fps"), ("kdil-dense", "fps+surface"), ("kdil-dense", "fps+views"),
                   ("oracle", "fps")}  # random weights: no shipped
    top1, fine = ({r["template"]: r for r in rows if r["table"] == "in" and r["method"] == m and r["backend"] != "oracle"}
                  for m in ("top1", "coarse+fine"))
    assert top1["fps"]["n_scenes"] == top1["fps+views"]["n_scenes"] == top1["fps+surface"]["n_scenes"] == 2
    assert top1["fps"]["mean_error_cm"] != top1["fps+views"]["mean_error_cm"]  # the views changed the features
    assert top1["fps"]["mean_error_cm"] == top1["fps+surface"]["mean_error_cm"]  # the surface only changes fine
    assert fine["fps"]["mean_error_cm"] != fine["fps+surface"]["mean_error_cm"]


def test_shipped_templates_build_and_validate(tmp_path):
    """build_shipped_templates writes one valid template per task object (random weights, a temp folder)."""
    from kdil_studio.features.dense import DenseConfig, DenseNet, save_weights
    from kdil_studio.template.model import KnowledgeTemplate
    from kdil_studio.bench.shipped_templates import OBJECTS, build_shipped_templates

    weights = tmp_path / "random.pt"
    save_weights(DenseNet(DenseConfig()), weights, training={})
    report = build_shipped_templates(tmp_path / "templates", weights=weights, views=3)
    assert set(report) == set(OBJECTS)
    # each keypoint's feature averages the layouts that see it: most see it in all three
    assert all(1 <= v <= 3 for info in report.values() for v in info["views"])
    assert sum(v == 3 for v in report["mug"]["views"]) >= len(report["mug"]["views"]) // 2
    for stem, info in report.items():
        template = KnowledgeTemplate.load(info["path"])
        assert template.category == stem and template.name == f"{stem}-{info['kind']}"
        assert len(template.keypoints) >= 3
    assert report["mug"]["kind"] == "named" and "handle_outer" in report["mug"]["keypoints"]
    # parts: the simulator's part of each named keypoint, for the mug and tool only; the shipped
    # files declare the same ones (`kdil-studio template part` put them there)
    from kdil_studio.bench.shipped_templates import PART_OBJECTS
    from kdil_studio.template.packaged import SHIPPED_DIR

    for stem, info in report.items():
        built = {kp.name: kp.part for kp in KnowledgeTemplate.load(info["path"]).keypoints}
        shipped = {kp.name: kp.part for kp in KnowledgeTemplate.load(SHIPPED_DIR / f"{stem}.json").keypoints}
        assert built == shipped
        assert any(built.values()) == (stem in PART_OBJECTS)
    mug = KnowledgeTemplate.load(report["mug"]["path"])
    assert {k: [mug.names[i] for i in v] for k, v in mug.parts.items()} == {
        "body": ["rim_handle", "rim_left", "rim_opposite", "rim_right"],
        "handle": ["handle_top", "handle_outer", "handle_bottom"]}


def test_located_features_are_of_the_same_object_point_in_other_layouts():
    """A template keypoint's views come from the cloud point of the same body nearest its
    body-frame point in another layout (the drawer's tray wherever it slid), within the radius."""
    from kdil_studio.bench.shipped_templates import VISIBLE_RADIUS_M, located_features, template_scene

    def indexed(scene):  # feature = the point's index + 1, to see which point was taken
        return scene.with_features(np.arange(1, len(scene.cloud) + 1, dtype=np.float32)[:, None])

    for task in ("mug", "drawer"):
        env, scene = template_scene(task, None, 0)
        role = env.roles.index(task)
        scene = indexed(scene)
        built = build_template(env, scene, role, FeatureBackend("id", 1, ""), kind="fps")
        env.close()
        local = scene.body_frame_points()[built.indices]
        for seed in (1, 2):
            other_env, other = template_scene(task, None, seed)
            other_env.close()
            other = indexed(other)
            found = located_features(scene, built.indices, [other], role)
            assert sum(len(f) for f in found) >= len(found) // 2  # most keypoints are seen again
            points = other.body_frame_points()
            for k, features in enumerate(found):
                body = scene.body[built.indices[k]]
                same = np.flatnonzero((other.object_index == role) & (other.body == body))
                for feature in features:
                    j = int(feature[0]) - 1
                    assert j in same and np.linalg.norm(points[j] - local[k]) <= VISIBLE_RADIUS_M
                    assert j == same[np.argmin(np.linalg.norm(points[same] - local[k], axis=1))]


def test_hidden_keypoints_are_those_the_cloud_does_not_show(envs):
    """On a rendered drawer scene: a cloud point is visible; points 5 cm beyond the cloud's top
    and beyond its far side are hidden, and 5 mm off the surface still counts as visible."""
    env = envs("drawer")
    reset_scene(env, 0)
    scene = render_scene(env, None, np.random.default_rng(0))
    cabinet = scene.object_index == env.roles.index("drawer")
    visible = scene.cloud.points[np.flatnonzero(cabinet)[0]]
    top = scene.cloud.points[cabinet][np.argmax(scene.cloud.points[cabinet][:, 2])]
    back = scene.cloud.points[cabinet][np.argmax(scene.cloud.points[cabinet][:, 0])] + np.array([0.05, 0, 0])
    truth = np.stack([visible, top + np.array([0, 0, 0.05]), back, top + np.array([0, 0, 0.005])])
    np.testing.assert_array_equal(ma.hidden_keypoints(truth, scene.cloud.points), [False, True, True, False])
