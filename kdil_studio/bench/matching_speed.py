"""``kdil-studio bench matching-speed``: speed and error of top1 / coarse / fine matching.

Each case (N points, K keypoints, D feature dims) is a set of synthetic scenes from
:mod:`kdil_studio.data.synthetic` (random Sim3, 30 % occlusion, look-alike clutter, 1 mm
noise) with a known answer. Per method: the median wall time of :func:`match` over the
scenes (one untimed warm-up first) and the mean keypoint error against the truth, mm.

The peer, in the same run on the same scenes: open3d's
``registration_ransac_based_on_correspondence`` (point-to-point with scaling, 3-point
samples, inlier distance ε) fed exactly our candidate correspondences. Its time is our
candidate search (which it needs as input) plus open3d's RANSAC; its error is that of the
transformed template, so it compares with our ``coarse`` row.
"""

from __future__ import annotations

import resource
import time
from itertools import product

import numpy as np
import open3d as o3d
import torch

from kdil_studio.bench.host import StealMeter, describe_steal
from kdil_studio.data import synthetic
from kdil_studio.matching.coarse import find_candidates
from kdil_studio.matching.params import MatchParams
from kdil_studio.matching.pipeline import METHODS, match
from kdil_studio.matching.top1 import cosine_similarity, rank
from kdil_studio.template.model import KnowledgeTemplate

FULL_GRID = {"n_points": (10_000, 50_000, 200_000), "k": (6, 12, 20), "dim": (32, 384)}
QUICK_GRID = {"n_points": (10_000, 50_000), "k": (12,), "dim": (32, 384)}
PEER = "open3d_ransac_correspondence"
OBJECT_SHARE = 5
"""The canonical object has N / 5 points, so the mug and its clutter fill about a third of
the scene at every N and the table the rest."""


def _peer(template: KnowledgeTemplate, cloud, params: MatchParams, seed: int) -> tuple[np.ndarray, float]:
    """open3d's correspondence RANSAC on our candidates: (K, 3) predictions and ms."""
    start = time.perf_counter()
    sim = cosine_similarity(torch.from_numpy(template.features), torch.from_numpy(cloud.features),
                            cloud_unit=cloud.unit_features)
    candidates = find_candidates(rank(sim, params.candidate_pool), torch.from_numpy(cloud.points), params)
    index = candidates.index.numpy()
    keypoint, slot = np.nonzero(index >= 0)
    source = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(template.positions.astype(np.float64)))
    target = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(cloud.points[index[keypoint, slot]].astype(np.float64)))
    pairs = np.stack([keypoint, np.arange(len(keypoint))], axis=1).astype(np.int32)
    o3d.utility.random.seed(seed)
    result = o3d.pipelines.registration.registration_ransac_based_on_correspondence(
        source,
        target,
        o3d.utility.Vector2iVector(pairs),
        params.inlier_threshold,
        o3d.pipelines.registration.TransformationEstimationPointToPoint(with_scaling=True),
        3,
        [],
        o3d.pipelines.registration.RANSACConvergenceCriteria(params.n_hypotheses, 0.999),
    )
    elapsed = 1000.0 * (time.perf_counter() - start)
    m = np.asarray(result.transformation)
    predicted = template.positions.astype(np.float64) @ m[:3, :3].T + m[:3, 3]
    return predicted.astype(np.float32), elapsed


def run_case(n_points: int, k: int, dim: int, repeats: int, seed: int = 0) -> tuple[list[dict], dict]:
    """One grid cell: rows for each method and the peer's row."""
    rng = np.random.default_rng([seed, n_points, k, dim])
    obj = synthetic.make_object(rng, n_points=n_points // OBJECT_SHARE, dim=dim)
    template = synthetic.make_template(obj, synthetic.keypoint_indices(obj, k, rng))
    params = MatchParams()
    times: dict[str, list[float]] = {m: [] for m in (*METHODS, PEER)}
    errors: dict[str, list[float]] = {m: [] for m in (*METHODS, PEER)}
    for i in range(repeats + 1):
        scene = synthetic.make_scene(rng, obj, n_points=n_points)  # one at a time: RSS is one scene's
        truth = scene.true_positions(template.positions)
        for method in METHODS:
            start = time.perf_counter()
            result = match(template, scene.cloud, method=method, params=params, seed=i)
            elapsed = 1000.0 * (time.perf_counter() - start)
            if i > 0:  # scene 0 warms up caches and torch's kernels
                times[method].append(elapsed)
                errors[method].append(float(np.linalg.norm(result.positions - truth, axis=1).mean()))
        predicted, elapsed = _peer(template, scene.cloud, params, seed=i)
        if i > 0:
            times[PEER].append(elapsed)
            errors[PEER].append(float(np.linalg.norm(predicted - truth, axis=1).mean()))

    def row(name: str) -> dict:
        return {"median_ms": float(np.median(times[name])), "error_mm": 1000.0 * float(np.mean(errors[name]))}

    case = {"n_points": n_points, "k": k, "dim": dim}
    rows = [{**case, "method": method, **row(method)} for method in METHODS]
    return rows, {**case, "name": PEER, **row(PEER)}


def run(quick: bool = False, repeats: int = 7, seed: int = 0) -> dict:
    """The whole grid: ``{"cases": [...], "peer": [...], "peak_rss_mb", "threads", "steal_percent"}``.

    ``peak_rss_mb`` is the process's high-water mark over the whole grid, so it bounds the
    largest case (N = 200k, D = 384 in the full grid): one scene, its template and matching.
    """
    grid = QUICK_GRID if quick else FULL_GRID
    cases, peer = [], []
    with StealMeter() as steal:
        for n_points, k, dim in product(grid["n_points"], grid["k"], grid["dim"]):
            rows, peer_row = run_case(n_points, k, dim, repeats, seed)
            cases += rows
            peer.append(peer_row)
    peak_kb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return {"cases": cases, "peer": peer, "peak_rss_mb": peak_kb / 1024.0, "threads": torch.get_num_threads(),
            "steal_percent": steal.percent}


def format_table(result: dict) -> str:
    """A markdown table: one line per case, methods and peer side by side."""
    header = "| N | K | D | top1 ms / mm | coarse ms / mm | fine ms / mm | open3d RANSAC ms / mm |"
    lines = [header, "|---|---|---|---|---|---|---|"]
    by_case: dict[tuple, dict[str, dict]] = {}
    for row in result["cases"]:
        by_case.setdefault((row["n_points"], row["k"], row["dim"]), {})[row["method"]] = row
    for row in result["peer"]:
        by_case[(row["n_points"], row["k"], row["dim"])][PEER] = row

    def cell(r: dict) -> str:
        return f"{r['median_ms']:.1f} / {r['error_mm']:.1f}"

    for (n, k, d), rows in by_case.items():
        cells = " | ".join(cell(rows[m]) for m in (*METHODS, PEER))
        lines.append(f"| {n} | {k} | {d} | {cells} |")
    lines.append(f"\npeak RSS {result['peak_rss_mb']:.0f} MB; torch threads {result['threads']}; "
                 + describe_steal(result.get("steal_percent")))
    return "\n".join(lines)
