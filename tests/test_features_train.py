"""kdil-dense training: data generator correspondences, determinism, an end-to-end tiny run."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from kdil_studio.errors import InputError
from kdil_studio.features.dense import SHIPPED_WEIGHTS, DenseConfig, DenseNet, load_weights
from kdil_studio.sim.feature_train import (
    TrainConfig,
    _augment,
    _pair_loss,
    _sample_batch,
    _targets,
    keypoint_transfer_error,
    render_training_data,
    train,
)
from kdil_studio.sim.feature_data import (
    CATEGORIES,
    STRIDE,
    ViewSet,
    metric_coords,
    random_training_instance,
    render_views,
)
from kdil_studio.sim.objects.registry import list_instances


@pytest.fixture(scope="module")
def views():
    return {c: render_views(c, n_scenes=3, views_per_scene=2, seed=5, crop=(256, 256)) for c in CATEGORIES}


def _cell(vs, i, k):
    u, v = vs.kp_pixels[i, k]
    n_r, n_c = vs.part.shape[1:]
    return min(int(v // STRIDE), n_r - 1), min(int(u // STRIDE), n_c - 1)


@pytest.mark.parametrize("category", CATEGORIES)
def test_keypoint_cells_correspond_across_instances(views, category):
    """Cells at the same keypoint of different instances carry the same part and coordinates."""
    vs = views[category]
    agree, total, on_object, near = 0, 0, 0, 0
    for a in range(len(vs)):
        for b in range(len(vs)):
            if vs.instance[a] == vs.instance[b]:
                continue
            for k in np.flatnonzero(vs.kp_visible[a] & vs.kp_visible[b]):
                ra, ca = _cell(vs, a, k)
                rb, cb = _cell(vs, b, k)
                pa, pb = vs.part[a, ra, ca], vs.part[b, rb, cb]
                total += 1
                if pa < 0 or pb < 0:  # keypoints on edges (tool tip, fork centre) can miss the cell
                    continue
                on_object += 1
                ma = metric_coords(category, np.array(pa), vs.coords[a, ra, ca])
                mb = metric_coords(category, np.array(pb), vs.coords[b, rb, cb])
                agree += int(pa == pb and np.linalg.norm(ma - mb) < 0.025)
    for i in range(len(vs)):  # the labelled cell lies on the keypoint in 3D
        for k in np.flatnonzero(vs.kp_visible[i]):
            r, c = _cell(vs, i, k)
            near += int(np.linalg.norm(vs.xyz[i, r, c] - vs.keypoints[i, k]) < 0.02)
    assert total >= 10
    assert on_object >= 0.6 * total, (on_object, total)
    assert agree >= 0.8 * on_object, (agree, on_object)
    assert near >= 0.8 * vs.kp_visible.sum()


def test_labels_well_formed(views):
    for category, vs in views.items():
        obj = vs.part >= 0
        assert vs.rgb.shape[1:] == (256, 256, 3) and vs.part.shape[1:] == (64, 64)
        assert obj.any(axis=(1, 2)).mean() > 0.8
        assert vs.part.max() < {"mug": 2, "tool": 2, "drawer": 3}[category]
        assert np.all(np.isfinite(vs.xyz[obj]))  # object cells always have depth
        assert np.abs(vs.coords[obj]).max() <= 1.5


def test_data_deterministic_and_fresh():
    a = render_views("drawer", 1, 2, seed=11, crop=(128, 128))
    b = render_views("drawer", 1, 2, seed=11, crop=(128, 128))
    c = render_views("drawer", 1, 2, seed=12, crop=(128, 128))
    for f in ("rgb", "part", "coords", "kp_pixels"):
        np.testing.assert_array_equal(getattr(a, f), getattr(b, f))
    assert not np.array_equal(a.rgb, c.rgb)
    named = {n for t in CATEGORIES for n in sum(list_instances(t).values(), [])}
    rng = np.random.default_rng(0)
    assert all(random_training_instance(t, rng).name not in named for t in CATEGORIES)


@pytest.mark.parametrize("category", ["mug", "drawer"])
def test_same_part_targets_stay_on_their_part(views, category):
    """Part coordinates of different parts overlap (the mug's handle and body both span
    [-1, 1]): the default targets (the shipped weights') put weight on other parts, those of
    ``same_part_targets`` on the query's own part only, and both keep most queries."""
    vs = views[category]
    a, b = 0, next(i for i in range(len(vs)) if vs.instance[i] != vs.instance[0])
    part = torch.from_numpy(vs.part[[a, b]].reshape(2, -1).astype(np.int64))
    coords = np.stack([metric_coords(category, vs.part[i], vs.coords[i]).reshape(-1, 3) for i in (a, b)])
    call = torch.from_numpy(np.nan_to_num(coords, posinf=1e3))
    q = torch.nonzero(part[0] >= 0)[:, 0]
    cq, pq = call[0, q][None], part[0, q][None]
    other = (pq[0, :, None] != part[1][None, :]).float()
    for same_part in (False, True):
        target, keep = _targets(cq, call[1:], pq, part[1:], TrainConfig(same_part_targets=same_part))
        assert int(keep.sum()) > 0.3 * q.numel()
        np.testing.assert_allclose(target[0][keep[0]].sum(1).numpy(), 1.0, rtol=1e-5)
        cross = float((target[0] * other).sum())
        if same_part:
            assert cross == 0.0
        else:
            assert cross > 0.01 * float(keep.sum())


def test_loss_prefers_true_correspondences(views):
    """Features equal to the ground-truth coordinates score a lower loss than random ones."""
    cfg = TrainConfig(train_crop=128, store_crop=256, pairs_per_step=3)
    rng = np.random.default_rng(0)
    x, _, labels = _sample_batch(views, cfg, rng)
    assert x.shape == (6, 3, 128, 128)
    coords = np.concatenate([lab[2] for lab in labels])  # (6, 32, 32, 3) metric, inf off-object
    gt = torch.from_numpy(np.nan_to_num(coords, posinf=0.0)).permute(0, 3, 1, 2) * 20.0
    gt = torch.nn.functional.normalize(torch.cat([gt, torch.ones_like(gt[:, :1])], 1), dim=1)
    rand = torch.nn.functional.normalize(torch.randn(6, 4, 32, 32, generator=torch.Generator().manual_seed(0)), dim=1)
    loss_gt = _pair_loss(gt, labels, cfg, np.random.default_rng(1))
    loss_rand = _pair_loss(rand, labels, cfg, np.random.default_rng(1))
    assert float(loss_gt) < float(loss_rand)
    aug = _augment(x, torch.Generator().manual_seed(0))
    assert aug.shape == x.shape and float(aug.min()) >= 0 and float(aug.max()) <= 1


def test_train_three_steps_writes_loadable_weights_and_reproduces_them(tmp_path):
    cfg = TrainConfig(scenes_per_category=2, views_per_scene=2, store_crop=128, train_crop=96,
                      pairs_per_step=2, queries=16, candidates=256, val_scenes=2, val_views=1)
    data = render_training_data(replace(cfg, seed=3), lambda _: None)
    lines = []
    record = train(tmp_path / "w.pt", seed=3, steps=3, progress=lines.append, config=cfg, data=data)
    net, training, digest = load_weights(tmp_path / "w.pt")
    assert isinstance(net, DenseNet) and digest == record["hash"]
    assert training["steps_done"] == 3 and training["config"]["seed"] == 3
    assert set(training["validation_cm"]) == set(CATEGORIES)
    assert (tmp_path / "w.pt.sha256").read_text().split()[0] == digest.removeprefix("sha256:")
    assert any(line.startswith("step 3/3") for line in lines)
    # the same seed trains the same weights (what `features train` reproducing the shipped file rests on);
    # the files differ only in the recorded wall times
    train(tmp_path / "again.pt", seed=3, steps=3, progress=lambda _: None, config=cfg, data=data)
    again, training_again, _ = load_weights(tmp_path / "again.pt")
    for (name, a), (_, b) in zip(net.state_dict().items(), again.state_dict().items(), strict=True):
        assert torch.equal(a, b), name
    assert training_again["final_loss"] == training["final_loss"]
    # only an explicit cap shortens a run (and says so); the default runs every step on any host
    lines = []
    capped = train(tmp_path / "capped.pt", seed=3, steps=3, minutes=0.01, progress=lines.append, config=cfg, data=data)
    assert capped["steps_done"] == 1 and "time cap reached after 1 steps" in lines
    with pytest.raises(InputError, match="--minutes must be > 0"):
        train(tmp_path / "never.pt", seed=3, steps=3, minutes=0, config=cfg, data=data)
    assert not (tmp_path / "never.pt").exists()


@pytest.mark.skipif(not SHIPPED_WEIGHTS.is_file(), reason="shipped weights not built")
def test_shipped_weights_record_their_training():
    net, training, _ = load_weights(SHIPPED_WEIGHTS)
    assert sum(p.numel() for p in net.parameters()) <= 5_000_000
    assert SHIPPED_WEIGHTS.stat().st_size <= 20 * 2**20
    assert training["config"]["seed"] == TrainConfig().seed and training["steps_done"] == training["config"]["steps"]
    for category in CATEGORIES:
        v = training["validation_cm"][category]
        assert v["trained"]["mean_cm"] < v["untrained"]["mean_cm"]


class _ColorNet(torch.nn.Module):
    """Features = the unit direction of each 4x4 block's mean colour about mid grey."""

    config = DenseConfig()

    def forward(self, x: torch.Tensor, normals: None = None) -> torch.Tensor:
        return F.normalize(F.avg_pool2d(x - 0.5, STRIDE), dim=1)


def _two_views(decoy: bool) -> ViewSet:
    """Two instances, 8x8 cells: object cells rows/cols 2..5, each with its own colour; two keypoints.

    With ``decoy``, view 1's background cell (0, 0) takes the colour of keypoint 0's cell in
    view 0, and view 1's own cell there is shifted a little (still the nearest object cell).
    """
    n = 8
    rgb = np.full((2, n * STRIDE, n * STRIDE, 3), 60, np.uint8)
    part = np.full((2, n, n), -1, np.int8)
    for i in range(2, 6):
        for j in range(2, 6):
            rgb[:, i * STRIDE:(i + 1) * STRIDE, j * STRIDE:(j + 1) * STRIDE] = (i * 40 + 20, j * 40 + 20, 230)
            part[:, i, j] = 0
    if decoy:
        rgb[1, :STRIDE, :STRIDE] = rgb[0, 3 * STRIDE, 3 * STRIDE]
        rgb[1, 3 * STRIDE:4 * STRIDE, 3 * STRIDE:4 * STRIDE] += np.array([5, 0, 0], np.uint8)
    rows, cols = np.meshgrid(np.arange(n), np.arange(n), indexing="ij")
    xyz = np.stack([cols * 0.01, rows * 0.01, np.zeros_like(rows)], -1).astype(np.float32)
    cells = np.array([[3, 3], [4, 5]])  # (row, col) of the two keypoints
    pixels = (cells[:, ::-1] * STRIDE + 2).astype(np.float32)
    depth = np.full((2, n * STRIDE, n * STRIDE), 0.5, np.float32)
    intrinsics = np.array([[500.0, 500.0, 16.0, 16.0]] * 2, np.float32)
    return ViewSet("mug", rgb, part, np.zeros((2, n, n, 3), np.float32), np.stack([xyz, xyz]), depth, intrinsics,
                   np.array([0, 1]),
                   np.stack([xyz[cells[:, 0], cells[:, 1]]] * 2), np.stack([pixels] * 2), np.ones((2, 2), bool),
                   ["a", "b"])


def test_keypoint_transfer_error_separates_background_landings():
    clean = keypoint_transfer_error(_ColorNet(), _two_views(decoy=False))
    assert clean["n"] == 4 and clean["mean_cm"] == 0 and clean["off_object_rate"] == 0
    assert clean["object_mean_cm"] == 0
    # one of four transfers lands on the background cell 3 cells up and left: 3 * sqrt(2) cm off
    decoyed = keypoint_transfer_error(_ColorNet(), _two_views(decoy=True))
    assert decoyed["off_object_rate"] == pytest.approx(0.25)
    assert decoyed["mean_cm"] == pytest.approx(3 * np.sqrt(2) / 4, abs=1e-4)
    assert decoyed["object_mean_cm"] == pytest.approx(0, abs=1e-6) and decoyed["object_median_cm"] == 0


def test_raycast_fraction_renders_the_same_labels_in_other_appearances(tmp_path):
    """Ray-cast training scenes (appearance randomisation): labels from the same geometry as a
    MuJoCo scene (object cells where the object is), other colours; a tiny training runs on them."""
    from kdil_studio.sim.feature_data import render_views

    mj = render_views("mug", 2, 1, seed=5, crop=(128, 128))
    rc = render_views("mug", 2, 1, seed=5, crop=(128, 128), raycast_fraction=1.0)
    assert (rc.part >= 0).sum() > 50 and abs(int((rc.part >= 0).sum()) - int((mj.part >= 0).sum())) < 0.5 * (mj.part >= 0).sum()
    assert not np.array_equal(rc.rgb, mj.rgb)
    with pytest.raises(InputError, match="raycast_fraction"):
        render_views("mug", 1, 1, seed=5, raycast_fraction=1.5)
    cfg = TrainConfig(scenes_per_category=2, views_per_scene=2, store_crop=128, train_crop=96, pairs_per_step=2,
                      queries=16, candidates=256, val_scenes=1, val_views=1, raycast_fraction=0.5)
    record = train(tmp_path / "rc.pt", seed=3, steps=2, progress=lambda _: None, config=cfg)
    assert record["steps_done"] == 2 and record["config"]["raycast_fraction"] == 0.5


def test_normals_training_feeds_noisy_depth_normals_and_writes_weights_that_need_them(tmp_path):
    """``TrainConfig.normals``: a batch carries its crops' normals from noisy depth at half
    resolution (defined on the object and the table, drawn from the batch's generator), and
    the trained checkpoint's extractor takes them."""
    from kdil_studio.features.dense import load
    from kdil_studio.geometry.normals import STEP

    cfg = TrainConfig(scenes_per_category=2, views_per_scene=2, store_crop=128, train_crop=96, pairs_per_step=2,
                      queries=16, candidates=256, val_scenes=1, val_views=1, normals=True)
    data = render_training_data(replace(cfg, seed=3), lambda _: None)
    x, normals, labels = _sample_batch(data[0], cfg, np.random.default_rng(0))
    assert normals.shape == (4, 3, 96 // STEP, 96 // STEP)
    length = normals.norm(dim=1)
    assert float(((length - 1).abs() < 1e-4).float().mean()) > 0.6 and float(length.max()) < 1 + 1e-4
    object_cells = torch.from_numpy(np.concatenate([lab[1] for lab in labels]) >= 0)  # (4, 24, 24) stride 4
    assert float((length[:, 1::2, 1::2] > 0.5)[object_cells].float().mean()) > 0.8
    _, again, _ = _sample_batch(data[0], cfg, np.random.default_rng(0))
    assert torch.equal(normals, again)  # the noise comes from the batch's generator: runs repeat
    record = train(tmp_path / "n.pt", seed=3, steps=2, progress=lambda _: None, config=cfg, data=data)
    assert record["config"]["normals"] is True
    extractor = load(weights=tmp_path / "n.pt")
    assert extractor.uses_normals
    with pytest.raises(InputError, match="take surface normals"):
        extractor.extract(np.zeros((96, 96, 3), np.uint8))
