"""Knowledge template file format and semantic keypoint sampling."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from kdil_studio.errors import BackendMismatchError, FormatError, InputError, NotFoundError
from kdil_studio.geometry.cloud import SemanticCloud
from kdil_studio.template.model import (
    FeatureBackend,
    Keypoint,
    KnowledgeTemplate,
    Provenance,
    describe,
    template_from_cloud,
)
from kdil_studio.template.sampling import farthest_point_sampling, joint_space, sample_keypoints

D = 16
BACKEND = FeatureBackend(name="dense", dim=D, weights_hash="sha256:abc")
PROVENANCE = Provenance(session="demo", episode=2, frame=7, created="2025-01-01T12:00:00+00:00")


def make_template(k: int = 4, seed: int = 0) -> KnowledgeTemplate:
    rng = np.random.default_rng(seed)
    keypoints = tuple(
        Keypoint(
            name=f"kp{i:02d}",
            position=rng.uniform(-0.5, 0.5, 3).astype(np.float32),
            feature=rng.standard_normal(D).astype(np.float32),
            pixel=(10 * i, 20 * i) if i % 2 == 0 else None,
            camera=i % 3 if i % 2 == 0 else None,
        )
        for i in range(k)
    )
    return KnowledgeTemplate(
        name="mug-v1", category="mug", backend=BACKEND, keypoints=keypoints, provenance=PROVENANCE
    )


# ---------------------------------------------------------------- file format


def test_save_load_round_trip_is_exact(tmp_path: Path) -> None:
    template = make_template(k=5)
    path = tmp_path / "templates" / "mug.json"
    template.save(path)
    loaded = KnowledgeTemplate.load(path)
    assert loaded == template
    assert loaded.positions.dtype == np.float32 and loaded.positions.shape == (5, 3)
    assert loaded.features.dtype == np.float32 and loaded.features.shape == (5, D)
    assert np.array_equal(loaded.positions, template.positions)
    assert np.array_equal(loaded.features, template.features)
    assert loaded.names == ["kp00", "kp01", "kp02", "kp03", "kp04"]
    assert loaded.keypoints[2].pixel == (20, 40) and loaded.keypoints[2].camera == 2
    assert loaded.keypoints[1].pixel is None and loaded.keypoints[1].camera is None
    assert sorted(p.name for p in path.parent.iterdir()) == ["mug.json"]  # no temp file left


def test_save_replaces_existing_file_atomically(tmp_path: Path) -> None:
    path = tmp_path / "mug.json"
    make_template(seed=1).save(path)
    make_template(seed=2).save(path)
    assert KnowledgeTemplate.load(path) == make_template(seed=2)
    assert [p.name for p in tmp_path.iterdir()] == ["mug.json"]


def _broken(edit) -> dict:
    d = make_template().to_dict()
    edit(d)
    return d


@pytest.mark.parametrize(
    ("edit", "expected"),
    [
        (lambda d: d.pop("category"), r"^category: missing"),
        (lambda d: d["keypoints"][1].pop("position"), r"^keypoints\[1\]\.position: missing"),
        (lambda d: d["backend"].pop("dim"), r"^backend\.dim: missing"),
        (lambda d: d["provenance"].pop("created"), r"^provenance\.created: missing"),
        (
            lambda d: d["keypoints"][3].update(feature=[0.0] * 12),
            rf"^keypoints\[3\]\.feature: expected {D} numbers, got 12$",
        ),
        (lambda d: d["keypoints"][0].update(position=[0.0, 1.0]), r"^keypoints\[0\]\.position: expected 3 numbers"),
        (lambda d: d["keypoints"][2]["feature"].__setitem__(5, float("nan")), r"^keypoints\[2\]\.feature\[5\]: .*finite"),
        (lambda d: d["keypoints"][2]["position"].__setitem__(0, "x"), r"^keypoints\[2\]\.position\[0\]: .*finite"),
        (lambda d: d["keypoints"][3].update(name="kp01"), r"^keypoints\[3\]\.name: 'kp01' is already used by keypoints\[1\]"),
        (lambda d: d.update(schema_version=2), r"^schema_version: 2 is not supported"),
        (lambda d: d.update(schema_version="1"), r"^schema_version: expected an integer"),
        (lambda d: d.update(keypoints=d["keypoints"][:2]), r"^keypoints: expected 3 to 64 keypoints, got 2"),
        (lambda d: d.update(name=""), r"^name: must not be empty"),
        (lambda d: d["keypoints"][0].update(camera=None), r"^keypoints\[0\]: pixel and camera must both be set"),
        (lambda d: d["keypoints"][0].update(pixel=[1, -2]), r"^keypoints\[0\]\.pixel: expected \[u, v\]"),
        (lambda d: d["keypoints"][1].update(positon=[0, 0, 0]), r"^keypoints\[1\]\.positon: unknown field"),
        (lambda d: d["provenance"].update(created="2025-01-01T12:00:00+02:00"), r"^provenance\.created: .*UTC"),
        (lambda d: d["provenance"].update(episode=-1), r"^provenance\.episode: must be >= 0"),
    ],
)
def test_from_dict_names_the_bad_field(edit, expected: str) -> None:
    with pytest.raises(FormatError, match=expected):
        KnowledgeTemplate.from_dict(_broken(edit))


def test_load_errors_name_the_file(tmp_path: Path) -> None:
    with pytest.raises(NotFoundError, match="missing.json does not exist"):
        KnowledgeTemplate.load(tmp_path / "missing.json")
    bad_json = tmp_path / "bad.json"
    bad_json.write_text('{"schema_version": 1,\n  "name": }\n')
    with pytest.raises(FormatError, match=r"bad\.json: not valid JSON: .* line 2 column 11"):
        KnowledgeTemplate.load(bad_json)
    bad_field = tmp_path / "field.json"
    bad_field.write_text(json.dumps(_broken(lambda d: d["keypoints"][3].update(feature=[0.0] * 12))))
    with pytest.raises(FormatError, match=rf"field\.json: keypoints\[3\]\.feature: expected {D} numbers, got 12"):
        KnowledgeTemplate.load(bad_field)


def test_constructor_enforces_invariants() -> None:
    keypoints = make_template().keypoints
    with pytest.raises(InputError, match="expected 3 to 64 keypoints, got 2"):
        KnowledgeTemplate("t", "mug", BACKEND, keypoints[:2], PROVENANCE)
    with pytest.raises(InputError, match=r"keypoints\[0\]\.feature: expected 8 numbers, got 16"):
        KnowledgeTemplate("t", "mug", FeatureBackend("dense", 8, ""), keypoints, PROVENANCE)
    with pytest.raises(InputError, match="finite"):
        Keypoint("a", np.array([0, np.nan, 0]), np.ones(D))
    with pytest.raises(InputError, match="UTC"):
        Provenance(None, None, None, created="2025-01-01T12:00:00")
    assert keypoints[0].position.flags.writeable is False


def test_template_from_cloud_and_describe() -> None:
    n = 10
    rng = np.random.default_rng(3)
    pixels = np.stack([np.arange(n), 2 * np.arange(n)], axis=1).astype(np.int32)
    pixels[4] = -1
    camera = np.ones(n, dtype=np.int16)
    camera[4] = -1
    cloud = SemanticCloud(
        points=rng.uniform(-1, 1, (n, 3)).astype(np.float32),
        colors=np.zeros((n, 3), np.uint8),
        features=rng.standard_normal((n, D)).astype(np.float32),
        pixels=pixels,
        camera_index=camera,
    )
    t = template_from_cloud(cloud, [7, 4, 1], name="m", category="mug", backend=BACKEND, provenance=PROVENANCE)
    assert t.names == ["kp00", "kp01", "kp02"]
    assert np.array_equal(t.positions, cloud.points[[7, 4, 1]])
    assert np.array_equal(t.features, cloud.features[[7, 4, 1]])
    assert t.keypoints[0].pixel == (7, 14) and t.keypoints[0].camera == 1
    assert t.keypoints[1].pixel is None and t.keypoints[1].camera is None
    named = template_from_cloud(
        cloud, [0, 1, 2], name="m", category="mug", backend=BACKEND, provenance=PROVENANCE, names=["a", "b", "c"]
    )
    assert named.names == ["a", "b", "c"]

    text = describe(t)
    lines = text.splitlines()
    assert len(lines) == 4 + 3
    assert "mug" in lines[0] and "dense" in lines[1] and "episode 2" in lines[2] and "frame 7" in lines[2]
    x_mm = 1000.0 * float(cloud.points[7, 0])
    assert f"{x_mm:8.1f}" in lines[4]
    assert f"{np.linalg.norm(cloud.features[7]):6.3f}" in lines[4]
    assert "camera 1 pixel (7, 14)" in lines[4]

    with pytest.raises(InputError, match="repeats"):
        template_from_cloud(cloud, [1, 1, 2], name="m", category="mug", backend=BACKEND, provenance=PROVENANCE)
    with pytest.raises(InputError, match=r"\[0, 10\)"):
        template_from_cloud(cloud, [1, 2, 10], name="m", category="mug", backend=BACKEND, provenance=PROVENANCE)
    with pytest.raises(BackendMismatchError, match="dimension 16"):
        template_from_cloud(
            cloud, [0, 1, 2], name="m", category="mug", backend=FeatureBackend("d", 8, ""), provenance=PROVENANCE
        )
    no_features = SemanticCloud(cloud.points, cloud.colors, None, cloud.pixels, cloud.camera_index)
    with pytest.raises(InputError, match="no features"):
        template_from_cloud(no_features, [0, 1, 2], name="m", category="mug", backend=BACKEND, provenance=PROVENANCE)


# ---------------------------------------------------------------- farthest point sampling


def _min_pairwise(points: np.ndarray) -> float:
    d = np.linalg.norm(points[:, None] - points[None], axis=-1)
    return float(d[np.triu_indices(len(points), 1)].min())


def test_fps_beats_random_subsets_on_a_grid() -> None:
    g = np.arange(12, dtype=np.float32)
    grid = np.stack(np.meshgrid(g, g, indexing="ij"), axis=-1).reshape(-1, 2)
    k = 9
    picked = farthest_point_sampling(grid, k, start=0)
    assert picked.dtype == np.int64 and picked.shape == (k,)
    fps_min = _min_pairwise(grid[picked])
    rng = np.random.default_rng(0)
    best_random = max(_min_pairwise(grid[rng.choice(len(grid), k, replace=False)]) for _ in range(100))
    assert fps_min >= best_random
    assert fps_min >= 5.0  # 9 points on an 11 x 11 square: the optimum is 5.5


def test_fps_start_rng_and_determinism() -> None:
    x = np.random.default_rng(1).standard_normal((500, 5)).astype(np.float32)
    assert farthest_point_sampling(x, 7, start=42)[0] == 42
    assert farthest_point_sampling(x, 7)[0] == 0
    a = farthest_point_sampling(x, 7, rng=np.random.default_rng(5))
    b = farthest_point_sampling(x, 7, rng=np.random.default_rng(5))
    assert np.array_equal(a, b)
    assert a[0] == np.random.default_rng(5).integers(500)
    # the second pick is the farthest point from the first
    assert a[1] == np.argmax(np.linalg.norm(x - x[a[0]], axis=1))


def test_fps_errors_and_duplicates() -> None:
    x = np.zeros((4, 2), np.float32)
    with pytest.raises(InputError, match=r"k must be an integer in \[1, 4\]"):
        farthest_point_sampling(x, 5)
    with pytest.raises(InputError, match="start"):
        farthest_point_sampling(x, 2, start=4)
    # 3 distinct points, each repeated: distinct ones come first, no index twice
    pts = np.array([[0, 0], [1, 0], [0, 1]], np.float32)
    dup = np.repeat(pts, 4, axis=0)
    picked = farthest_point_sampling(dup, 3)
    assert len({tuple(p) for p in dup[picked].tolist()}) == 3
    everything = farthest_point_sampling(dup, len(dup))
    assert sorted(everything.tolist()) == list(range(len(dup)))


# ---------------------------------------------------------------- joint space and keypoint sampling


def make_mug(seed: int = 0, d: int = 8) -> tuple[SemanticCloud, np.ndarray]:
    """A mug: a cylinder body (5000 pts, r 4 cm, h 10 cm), a small handle (150 pts,
    protruding 1 cm at mid height, red, its own feature) and a thin inner rim ring
    (300 pts just inside the top edge, body color, a third feature).

    Returns the cloud and (N,) labels: 0 body, 1 handle, 2 rim.
    """
    rng = np.random.default_rng(seed)
    r, h = 0.04, 0.10
    theta, z = rng.uniform(0, 2 * np.pi, 5000), rng.uniform(0, h, 5000)
    body = np.stack([r * np.cos(theta), r * np.sin(theta), z], axis=1)
    a = rng.uniform(-np.pi / 2, np.pi / 2, 150)
    handle = np.stack([r + 0.01 * np.cos(a), rng.uniform(-0.004, 0.004, 150), h / 2 + 0.012 * np.sin(a)], axis=1)
    t = rng.uniform(0, 2 * np.pi, 300)
    rim = np.stack([(r - 0.003) * np.cos(t), (r - 0.003) * np.sin(t), np.full(300, h - 0.002)], axis=1)
    points = np.concatenate([body, handle, rim]).astype(np.float32)
    labels = np.repeat([0, 1, 2], [5000, 150, 300])
    features = np.eye(d, dtype=np.float32)[labels] + 0.05 * rng.standard_normal((len(points), d)).astype(np.float32)
    colors = np.array([[200, 200, 200], [180, 40, 40], [200, 200, 200]], np.uint8)[labels]
    n = len(points)
    cloud = SemanticCloud(points, colors, features, np.zeros((n, 2), np.int32), np.zeros(n, np.int16))
    return cloud, labels


def test_joint_space_blocks() -> None:
    cloud, _ = make_mug()
    x = joint_space(cloud, weights=(2.0, 1.0, 3.0))
    assert x.dtype == np.float32 and x.shape == (len(cloud), 3 + 3 + 8)
    span = x[:, :3].max(axis=0) - x[:, :3].min(axis=0)
    assert np.linalg.norm(span) == pytest.approx(2.0, rel=1e-5)  # unit diagonal, times w_pos
    assert np.allclose(x[:, :3].mean(axis=0), 0.0, atol=1e-6)
    assert np.allclose(x[0, 3:6], 200 / 255.0)
    assert np.allclose(np.linalg.norm(x[:, 6:], axis=1), 1.5, rtol=1e-5)  # 0.5 * w_feat
    no_features = SemanticCloud(cloud.points, cloud.colors, None, cloud.pixels, cloud.camera_index)
    assert joint_space(no_features).shape == (len(cloud), 6)
    with pytest.raises(InputError, match="weights"):
        joint_space(cloud, weights=(1.0, -1.0, 1.0))


def test_joint_sampling_finds_handle_and_rim_that_position_fps_misses() -> None:
    cloud, labels = make_mug()
    seeds = range(10)
    position_only = [labels[sample_keypoints(cloud, 6, weights=(1.0, 0.0, 0.0), seed=s)] for s in seeds]
    joint = [labels[sample_keypoints(cloud, 6, seed=s)] for s in seeds]
    assert sum(((lab == 1).any() and (lab == 2).any()) for lab in position_only) == 0
    assert sum((lab == 2).any() for lab in position_only) == 0
    assert all((lab == 1).sum() >= 1 and (lab == 2).sum() >= 1 for lab in joint)
    assert np.array_equal(sample_keypoints(cloud, 6, seed=3), sample_keypoints(cloud, 6, seed=3))


def test_sample_keypoints_honours_mask() -> None:
    cloud, labels = make_mug()
    mask = labels != 1
    picked = sample_keypoints(cloud, 8, mask=mask, seed=1)
    assert picked.dtype == np.int64 and len(set(picked.tolist())) == 8
    assert mask[picked].all()
    sub = cloud.select(mask)
    sub_picked = sample_keypoints(sub, 8, seed=1)
    assert np.array_equal(picked, np.flatnonzero(mask)[sub_picked])
    with pytest.raises(InputError, match="selects no points"):
        sample_keypoints(cloud, 3, mask=np.zeros(len(cloud), bool))
    with pytest.raises(InputError, match="cannot pick 151 keypoints from 150"):
        sample_keypoints(cloud, 151, mask=labels == 1)
    with pytest.raises(InputError, match="bool"):
        sample_keypoints(cloud, 3, mask=labels)
