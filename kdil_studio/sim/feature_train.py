"""Train kdil-dense: pixelwise contrastive learning on cross-instance ground-truth correspondences.

Dense Object Nets style, with the correspondences across *different* instances of a
category given by the normalised part coordinates (:mod:`kdil_studio.sim.feature_data`).

Per step, ``pairs_per_step`` pairs of views of one category each (different random
instances, or with probability ``same_instance_prob`` two views of one instance) are
sub-cropped, photometrically augmented, and run through :class:`DenseNet`. For each of
``queries`` object cells of view A, the target over all cells of view B is a Gaussian
(``sigma_m``, in the roughly metric part coordinates of
:func:`~kdil_studio.sim.feature_data.metric_coords`) over B's object cells, of any part
unless ``same_part_targets`` (see :func:`_targets`);
the loss is the cross-entropy between that target and the softmax of feature
similarities / ``temperature`` over *every* cell of B (other parts, far positions of the
same part, background and distractors are the negatives), in both directions, plus the
same loss within view A (weight ``within_weight``) for fine position discrimination.
Queries with no cell of B within 2 sigma (not visible in B) are skipped.

Data: freshly randomised instances only (never the named seen/unseen instances or
scans): ``scenes_per_category`` scenes x ``views_per_scene`` views, rendered once into
memory, then many epochs. Validation on separately seeded random instances: the mean 3D
error of nearest-feature matching of ground-truth keypoint pixels from one instance's
full frame to another's, per category, against the same untrained network.

``train(out, seed)`` is deterministic for a seed, a step count and a thread count
(training runs on ``threads`` CPU threads). There is no time cap unless ``minutes`` asks
for one: a capped run stops when the cap would be exceeded, records the steps it did and
then differs from the uncapped run of its seed, so the host's speed never changes the
weights silently.
"""

from __future__ import annotations

import math
import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Callable

import numpy as np
import torch
import torch.nn.functional as F

from kdil_studio.errors import InputError
from kdil_studio.features.dense import DenseConfig, DenseNet, save_weights
from kdil_studio.geometry.normals import normals_from_depth
from kdil_studio.sim.cameras import add_depth_noise
from kdil_studio.sim.feature_data import CATEGORIES, STRIDE, ViewSet, metric_coords, render_views


@dataclass(frozen=True)
class TrainConfig:
    """Everything that determines the trained weights (saved in the checkpoint)."""

    seed: int = 2
    """The shipped weights' seed. Of seeds 0, 1 and 2 the RGB-only weights of seed 2 had the
    lowest validation error among object cells, mug / tool / drawer 1.90 / 3.28 / 7.04 cm (seed
    0: 2.06 / 3.62 / 7.62, seed 1: 1.76 / 3.67 / 7.53); whole frame 8.9 / 16.7 / 16.9 cm. The
    shipped weights (seed 2 with :attr:`normals` and :attr:`raycast_fraction` 0.25): object
    cells 1.76 / 2.74 / 5.51 cm, whole frame 3.7 / 3.5 / 14.3 cm."""
    steps: int = 8000
    """On 2 threads of this 2-core CPU: 0.30-0.35 s a step, 43-50 min with the data (RGB-only
    seed 2: 207 s rendering, 40 min training)."""
    scenes_per_category: int = 200
    views_per_scene: int = 3
    store_crop: int = 256
    train_crop: int = 192
    pairs_per_step: int = 8
    queries: int = 64
    candidates: int = 1024
    object_candidate_fraction: float = 0.75
    lr: float = 2e-3
    weight_decay: float = 1e-4
    warmup_steps: int = 100
    temperature: float = 0.07
    sigma_m: float = 0.01
    within_weight: float = 0.5
    same_instance_prob: float = 0.15
    val_scenes: int = 12
    val_views: int = 2
    threads: int = 2
    """torch threads; the result is deterministic for a given thread count."""
    dim: int = 32
    raycast_fraction: float = 0.25
    """Share of the training scenes rendered by the ray caster in a random appearance
    (:func:`kdil_studio.sim.feature_data.render_scene`): appearance randomisation beyond
    MuJoCo's lighting. 0.25 for the shipped weights, with :attr:`normals`; RGB-only at 0.5 it
    traded objects against each other (docs/appearance.md, sections 5c and 5d)."""
    normals: bool = True
    """Give the network the views' surface normals as input (:attr:`DenseConfig.normals`),
    computed from the crops' depth with the rig's sensor noise added
    (:func:`kdil_studio.sim.cameras.add_depth_noise`). On for the shipped weights: with them
    26 of the 30 scan rows of ``bench matching --renderer all`` meet 1.5 cm / 90 %, against 9
    of 30 RGB-only (docs/appearance.md, section 5d)."""
    same_part_targets: bool = False
    """Restrict each query's targets to cells of its own part (:func:`_targets`). Off for the
    shipped weights, whose targets put 6 % (mug, drawer) to 36 % (tool) of their weight on
    another part whose coordinates come within 3 sigma. On, seed 2 (validation among object
    cells 1.87 / 2.12 / 7.11 cm), `bench matching` coarse+fine, table in, named / fps: mug
    1.02 / 1.11 cm, tool 0.93 / 1.10, drawer 1.62 / 1.84 (shipped 1.03 / 1.21, 0.97 / 1.37,
    1.86 / 1.68); the cabinet scan lost its goal in this and two earlier trainings (6.32,
    4.21, 7.93 cm; shipped 2.68), so it is not the default."""


def _crop_labels(vs: ViewSet, i: int, x0: int, y0: int, size: int):
    c0, r0, n = x0 // STRIDE, y0 // STRIDE, size // STRIDE
    return (vs.rgb[i, y0:y0 + size, x0:x0 + size], vs.part[i, r0:r0 + n, c0:c0 + n],
            vs.coords[i, r0:r0 + n, c0:c0 + n])


def _noisy_normals(depth: np.ndarray, intrinsics: np.ndarray, rng: np.random.Generator) -> torch.Tensor:
    """(B, 3, h, w) normals (:func:`~kdil_studio.geometry.normals.normals_from_depth`) of
    (B, H, W) exact depths in metres with the rig's sensor noise added, (B, 4) intrinsics."""
    noisy = np.stack([add_depth_noise(z, rng) for z in depth]).astype(np.float32) / 1000.0
    return normals_from_depth(torch.from_numpy(noisy), torch.from_numpy(np.asarray(intrinsics, np.float32)))


def _augment(x: torch.Tensor, gen: torch.Generator) -> torch.Tensor:
    """Photometric augmentation of (B, 3, H, W) [0, 1] images (per image random)."""
    b = x.shape[0]

    def u(lo, hi, *shape):
        return lo + (hi - lo) * torch.rand(b, *shape, generator=gen)

    # hue rotation about the grey axis (any angle), channel permutation, saturation
    angle = u(-math.pi, math.pi)
    cos, sin = torch.cos(angle), torch.sin(angle)
    # Rodrigues: R = I + sin K + (1 - cos) K², K the cross-product matrix of (1, 1, 1)/sqrt(3)
    eye = torch.eye(3).expand(b, 3, 3)
    kmat = (torch.tensor([[0.0, -1.0, 1.0], [1.0, 0.0, -1.0], [-1.0, 1.0, 0.0]]) * (1 / math.sqrt(3))).expand(b, 3, 3)
    rot = eye + sin.view(b, 1, 1) * kmat + (1 - cos).view(b, 1, 1) * (kmat @ kmat)
    rot = torch.where((torch.rand(b, generator=gen) < 0.7).view(b, 1, 1), rot, eye)
    perm = torch.stack([torch.randperm(3, generator=gen) for _ in range(b)])
    use_perm = torch.rand(b, generator=gen) < 0.3
    pmat = torch.where(use_perm.view(b, 1, 1), eye.gather(1, perm[:, :, None].expand(b, 3, 3)), eye)
    shape = x.shape
    x = torch.bmm(pmat @ rot, x.reshape(b, 3, -1)).reshape(shape)
    grey = x.mean(1, keepdim=True)
    sat = u(0.3, 1.5, 1, 1, 1)
    sat = torch.where((torch.rand(b, generator=gen) < 0.15).view(b, 1, 1, 1), torch.zeros_like(sat), sat)
    x = grey + sat * (x - grey)
    # brightness, contrast, gamma
    mean = x.mean((1, 2, 3), keepdim=True)
    x = (x - mean) * u(0.6, 1.4, 1, 1, 1) + mean * u(0.6, 1.4, 1, 1, 1)
    x = x.clamp(0, 1) ** u(0.7, 1.4, 1, 1, 1)
    # blur (some images) and noise
    blur = torch.rand(b, generator=gen) < 0.3
    if bool(blur.any()):  # separable [1, 2, 1] / 4 blur of the chosen images
        xb = F.pad(x[blur], (1, 1, 1, 1), mode="replicate")
        xb = 0.25 * xb[..., :-2, :] + 0.5 * xb[..., 1:-1, :] + 0.25 * xb[..., 2:, :]
        xb = 0.25 * xb[..., :-2] + 0.5 * xb[..., 1:-1] + 0.25 * xb[..., 2:]
        x = x.clone()
        x[blur] = xb
    x = x + u(0.0, 0.03, 1, 1, 1) * torch.randn(x.shape, generator=gen)
    return x.clamp(0, 1)


def _sample_batch(sets: dict[str, ViewSet], cfg: TrainConfig, rng: np.random.Generator):
    """Images (2P, 3, S, S), their normals (2P, 3, S/2, S/2) with ``cfg.normals`` (else None),
    and per pair: category, part (2, n, n), metric coords (2, n, n, 3)."""
    images, depths, intrinsics, labels = [], [], [], []
    size = cfg.train_crop
    for _ in range(cfg.pairs_per_step):
        cat = CATEGORIES[int(rng.integers(len(CATEGORIES)))]
        vs = sets[cat]
        while True:
            a = int(rng.integers(len(vs)))
            if (vs.part[a] >= 0).sum() >= 8:
                break
        same = np.flatnonzero((vs.instance == vs.instance[a]) & (np.arange(len(vs)) != a))
        if rng.uniform() < cfg.same_instance_prob and same.size:
            b = int(rng.choice(same))
        else:
            while True:
                b = int(rng.integers(len(vs)))
                if vs.instance[b] != vs.instance[a] and (vs.part[b] >= 0).sum() >= 8:
                    break
        pair_parts, pair_coords = [], []
        for i in (a, b):
            h, w = vs.rgb.shape[1:3]
            x0 = int(rng.integers(0, (w - size) // STRIDE + 1)) * STRIDE
            y0 = int(rng.integers(0, (h - size) // STRIDE + 1)) * STRIDE
            rgb, part, coords = _crop_labels(vs, i, x0, y0, size)
            images.append(rgb)
            depths.append(vs.depth[i, y0:y0 + size, x0:x0 + size])
            intrinsics.append(vs.intrinsics[i] - np.array([0, 0, x0, y0], np.float32))
            pair_parts.append(part)
            pair_coords.append(metric_coords(cat, part, coords))
        labels.append((cat, np.stack(pair_parts), np.stack(pair_coords)))
    x = torch.from_numpy(np.stack(images)).permute(0, 3, 1, 2).float() / 255.0
    normals = _noisy_normals(np.stack(depths), np.stack(intrinsics), rng) if cfg.normals else None
    return x, normals, labels


def _targets(cq: torch.Tensor, call: torch.Tensor, pq: torch.Tensor, pall: torch.Tensor,
             cfg: TrainConfig) -> tuple[torch.Tensor, torch.Tensor]:
    """Soft correspondence targets of queries over cells.

    Args:
        cq: (B, M, 3) metric part coordinates of the queries, metres.
        call: (B, N, 3) metric part coordinates of the cells (large off the object).
        pq: (B, M) int64 part index of the queries.
        pall: (B, N) int64 part index of the cells (-1 off the object).
        cfg: ``sigma_m`` (metres) and ``same_part_targets``.

    Returns:
        ``target`` (B, M, N), each used row summing to 1: a Gaussian of ``sigma_m`` in part
        coordinates, cut at 3 sigma, over every object cell, or with ``cfg.same_part_targets``
        over the cells of the query's part only (coordinates of different parts overlap:
        the mug's handle and body both span [-1, 1]); and ``keep`` (B, M) bool, the queries
        with a target cell within 2 sigma (visible in the view).
    """
    d2 = torch.cdist(cq, call).square()  # (B, M, N)
    if cfg.same_part_targets:
        d2 = torch.where(pq[:, :, None] == pall[:, None, :], d2, torch.inf)
    keep = d2.min(2).values < (2 * cfg.sigma_m) ** 2
    target = torch.exp(-d2 / (2 * cfg.sigma_m ** 2)) * (d2 < (3 * cfg.sigma_m) ** 2)
    return target / target.sum(2, keepdim=True).clamp_min(1e-12), keep


def _soft_ce(fq: torch.Tensor, fall: torch.Tensor, cq: torch.Tensor, call: torch.Tensor, pq: torch.Tensor,
             pall: torch.Tensor, qmask: torch.Tensor, cfg: TrainConfig) -> tuple[torch.Tensor, torch.Tensor]:
    """Summed cross-entropy of softmax(fq . fall / T) against the :func:`_targets`.

    Batched: fq (B, M, D), fall (B, N, D), cq (B, M, 3), call (B, N, 3) (large off the
    object), pq (B, M) and pall (B, N) part indices, qmask (B, M) valid queries. Queries
    without a target cell are skipped. Returns (sum of losses, number of queries used).
    """
    target, keep = _targets(cq, call, pq, pall, cfg)
    keep = keep & qmask
    logits = torch.bmm(fq, fall.transpose(1, 2)) / cfg.temperature
    ce = -(target * F.log_softmax(logits, 2)).sum(2)
    return (ce * keep).sum(), keep.sum()


def _pair_loss(feats: torch.Tensor, labels, cfg: TrainConfig, rng: np.random.Generator) -> torch.Tensor:
    """Cross-view (both directions) + within-view loss of a batch of pairs (images 2p, 2p+1)."""
    b, dim = feats.shape[:2]
    fall = feats.reshape(b, dim, -1).transpose(1, 2)  # (B, N, D)
    parts = np.concatenate([lab[1] for lab in labels]).reshape(b, -1)  # (B, N)
    coords = np.concatenate([lab[2] for lab in labels]).reshape(b, parts.shape[1], 3)
    call = torch.from_numpy(np.nan_to_num(coords, posinf=1e3))
    m, k = cfg.queries, cfg.candidates
    q = np.zeros((b, m), dtype=np.int64)
    qmask = np.zeros((b, m), dtype=bool)
    cand = np.zeros((b, k), dtype=np.int64)
    for i in range(b):
        obj, bg = np.flatnonzero(parts[i] >= 0), np.flatnonzero(parts[i] < 0)
        if obj.size:
            q[i] = rng.choice(obj, size=m, replace=obj.size < m)
            qmask[i] = True
        n_obj = max(min(obj.size, int(k * cfg.object_candidate_fraction)), k - bg.size)
        sel_obj = rng.choice(obj, size=n_obj, replace=False) if n_obj else obj[:0]
        sel_bg = rng.choice(bg, size=k - n_obj, replace=False) if k > n_obj else bg[:0]
        cand[i] = np.concatenate([sel_obj, sel_bg])
    qt, ct = torch.from_numpy(q), torch.from_numpy(cand)
    fq = torch.gather(fall, 1, qt[..., None].expand(b, m, dim))
    cq = torch.gather(call, 1, qt[..., None].expand(b, m, 3))
    fc = torch.gather(fall, 1, ct[..., None].expand(b, k, dim))
    cc = torch.gather(call, 1, ct[..., None].expand(b, k, 3))
    pt = torch.from_numpy(parts.astype(np.int64))
    pq, pc = torch.gather(pt, 1, qt), torch.gather(pt, 1, ct)
    qmask_t = torch.from_numpy(qmask)
    partner = torch.arange(b) ^ 1
    cross, n_cross = _soft_ce(fq, fc[partner], cq, cc[partner], pq, pc[partner], qmask_t, cfg)
    within, n_within = _soft_ce(fq, fc, cq, cc, pq, pc, qmask_t, cfg)
    return cross / n_cross.clamp_min(1) + cfg.within_weight * within / n_within.clamp_min(1)


def _features(net: DenseNet, vs: ViewSet) -> np.ndarray:
    """(N, h, w, D) float32 features of the views, eval mode, one at a time; with
    ``net.config.normals`` from noisy normals (noise seeded 0, so validation repeats)."""
    out = []
    rng = np.random.default_rng(0)
    with torch.inference_mode():
        for i, img in enumerate(vs.rgb):
            x = torch.from_numpy(np.ascontiguousarray(img)).permute(2, 0, 1)[None].float() / 255.0
            normals = _noisy_normals(vs.depth[i:i + 1], vs.intrinsics[i:i + 1], rng) if net.config.normals else None
            out.append(net(x, normals)[0].permute(1, 2, 0).numpy())
    return np.stack(out)


def keypoint_transfer_error(net: DenseNet, vs: ViewSet) -> dict[str, float]:
    """3D error (cm) of nearest-feature transfer of GT keypoints between instances.

    For each ordered pair of views of different instances and each keypoint visible in
    both, the feature at the keypoint's cell in view A is matched to its most similar cell
    (with depth) anywhere in view B; the error is the distance of that cell's 3D point to
    B's ground-truth keypoint. The whole frame holds floor, table and distractors, which
    matching's workspace cloud mostly does not, so the same transfer is also made among B's
    object cells only (what part discrimination alone gives).

    Returns:
        ``mean_cm``, ``median_cm`` and ``n`` (transfers) of the whole-frame match,
        ``off_object_rate`` (share of whole-frame matches that land off the object), and
        ``object_mean_cm``, ``object_median_cm`` of the match among object cells.
    """
    was_training = net.training
    net.eval()
    feats = _features(net, vs)
    net.train(was_training)
    n, h, w, d = feats.shape
    errors, object_errors, off_object = [], [], []
    for a in range(n):
        for b in range(n):
            if vs.instance[a] == vs.instance[b]:
                continue
            both = np.flatnonzero(vs.kp_visible[a] & vs.kp_visible[b])
            if both.size == 0:
                continue
            valid_b = np.isfinite(vs.xyz[b, ..., 0]).reshape(-1)
            on_object = (vs.part[b].reshape(-1) >= 0)[valid_b]
            xyz_b = vs.xyz[b].reshape(-1, 3)[valid_b]
            cols = np.clip((vs.kp_pixels[a, both, 0] // STRIDE).astype(int), 0, w - 1)
            rows = np.clip((vs.kp_pixels[a, both, 1] // STRIDE).astype(int), 0, h - 1)
            score = feats[a, rows, cols] @ feats[b].reshape(-1, d)[valid_b].T  # (k, valid cells)
            best = np.argmax(score, 1)
            errors.append(np.linalg.norm(xyz_b[best] - vs.keypoints[b, both], axis=1))
            off_object.append(~on_object[best])
            if on_object.any():
                best_on = np.flatnonzero(on_object)[np.argmax(score[:, on_object], 1)]
                object_errors.append(np.linalg.norm(xyz_b[best_on] - vs.keypoints[b, both], axis=1))
    e, eo = _joined(errors) * 100, _joined(object_errors) * 100
    return {"mean_cm": float(e.mean()), "median_cm": float(np.median(e)), "n": int(e.size),
            "off_object_rate": float(_joined(off_object).mean()),
            "object_mean_cm": float(eo.mean()), "object_median_cm": float(np.median(eo))}


def _joined(chunks: list[np.ndarray]) -> np.ndarray:
    """The chunks concatenated, or [NaN] when there are none (no transfer was possible)."""
    return np.concatenate(chunks) if chunks else np.array([np.nan])


def render_training_data(cfg: TrainConfig, log: Callable[[str], None]) -> tuple[dict[str, ViewSet], dict[str, ViewSet]]:
    """(training sets, validation sets) per category; validation uses other seeds, full frames."""
    train_sets, val_sets = {}, {}
    for cat in CATEGORIES:
        t = time.time()
        train_sets[cat] = render_views(cat, cfg.scenes_per_category, cfg.views_per_scene, seed=cfg.seed,
                                       crop=(cfg.store_crop, cfg.store_crop), raycast_fraction=cfg.raycast_fraction)
        val_sets[cat] = render_views(cat, cfg.val_scenes, cfg.val_views, seed=cfg.seed + 1_000_003, crop=None)
        log(f"rendered {cat}: {len(train_sets[cat])} training + {len(val_sets[cat])} validation views "
            f"in {time.time() - t:.0f} s")
    return train_sets, val_sets


def train(out: Path, seed: int | None = None, minutes: float | None = None, steps: int | None = None,
          progress: Callable[[str], None] | None = None, config: TrainConfig | None = None,
          data: tuple[dict[str, ViewSet], dict[str, ViewSet]] | None = None) -> dict:
    """Render data, train kdil-dense, validate, and write ``out`` (+ ``out.sha256``).

    Args:
        out: checkpoint path (e.g. ``kdil_studio/features/weights/kdil-dense.pt``).
        seed: seeds data, initialisation and batch sampling (default :class:`TrainConfig`
            ``seed``, the shipped weights' seed).
        minutes: wall-clock cap on the whole run (data + training); training stops early
            (and records the steps done) when the cap would be exceeded. None (default):
            no cap, the run does all ``steps``.
        steps: training steps (default :class:`TrainConfig` ``steps``).
        progress: called with one human-readable line per event.
        config: full training config (``seed``/``steps`` arguments override its fields).
        data: pre-rendered (training, validation) sets, e.g. for tests.

    Returns:
        The training record saved in the checkpoint: config, steps done, seconds, final
        loss, validation errors (trained and untrained) per category, and ``"hash"``.
    """
    t_start = time.time()
    cfg = config or TrainConfig()
    cfg = replace(cfg, seed=cfg.seed if seed is None else seed, steps=cfg.steps if steps is None else steps)
    if cfg.steps < 1 or cfg.train_crop % 32 or cfg.train_crop > cfg.store_crop:
        raise InputError("need steps >= 1 and a train_crop that is a multiple of 32 and <= store_crop")
    if minutes is not None and not minutes > 0:
        raise InputError(f"--minutes must be > 0 (or left out for no cap), got {minutes}")
    log = progress or (lambda line: None)
    threads_before = torch.get_num_threads()
    torch.set_num_threads(cfg.threads)
    try:
        train_sets, val_sets = data if data is not None else render_training_data(cfg, log)
        t_data = time.time() - t_start
        torch.manual_seed(cfg.seed)
        net = DenseNet(DenseConfig(dim=cfg.dim, normals=cfg.normals))
        log(f"kdil-dense: {sum(p.numel() for p in net.parameters())} parameters")
        untrained = {c: keypoint_transfer_error(net, v) for c, v in val_sets.items()}
        log("untrained keypoint transfer error: " + ", ".join(f"{c} {r['mean_cm']:.2f} cm" for c, r in untrained.items()))
        opt = torch.optim.AdamW(net.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
        sched = torch.optim.lr_scheduler.LambdaLR(
            opt, lambda s: min(1.0, (s + 1) / cfg.warmup_steps) * 0.5 * (1 + math.cos(math.pi * min(s, cfg.steps) / cfg.steps)))
        rng = np.random.default_rng([cfg.seed, 7])
        gen = torch.Generator().manual_seed(cfg.seed)
        net.train()
        t_train = time.time()
        losses, step = [], 0
        budget = None if minutes is None else minutes * 60 - (time.time() - t_start) - 60  # leave 1 min to validate
        for step in range(1, cfg.steps + 1):
            x, normals, labels = _sample_batch(train_sets, cfg, rng)
            feats = net(_augment(x, gen), normals)
            loss = _pair_loss(feats, labels, cfg, rng)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            sched.step()
            losses.append(float(loss.detach()))
            elapsed = time.time() - t_train
            if step % 50 == 0 or step == cfg.steps:
                log(f"step {step}/{cfg.steps} loss {np.mean(losses[-50:]):.3f} lr {sched.get_last_lr()[0]:.2e} "
                    f"{elapsed / step:.2f} s/step, {elapsed / step * (cfg.steps - step) / 60:.0f} min left")
            if budget is not None and elapsed * (step + 1) / step > budget:
                log(f"time cap reached after {step} steps")
                break
        t_train = time.time() - t_train
        net.eval()
        trained = {c: keypoint_transfer_error(net, v) for c, v in val_sets.items()}
        log("trained keypoint transfer error: " + ", ".join(
            f"{c} {r['mean_cm']:.2f} cm ({100 * r['off_object_rate']:.0f} % off the object; "
            f"among object cells {r['object_mean_cm']:.2f} cm)" for c, r in trained.items()))
        record = {
            "config": asdict(cfg),
            "steps_done": step,
            "final_loss": float(np.mean(losses[-100:])),
            "data_seconds": round(t_data, 1),
            "train_seconds": round(t_train, 1),
            "validation_cm": {c: {"trained": trained[c], "untrained": untrained[c]} for c in CATEGORIES},
            "torch": str(torch.__version__),
            "data": "freshly randomised instances of " + ", ".join(CATEGORIES)
                    + " (kdil_studio.sim.feature_data); never the named seen/unseen instances or scans",
        }
        digest = save_weights(net, Path(out), training=record)
        log(f"wrote {out} ({digest})")
        return {**record, "hash": digest}
    finally:
        torch.set_num_threads(threads_before)
