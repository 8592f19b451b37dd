"""Benchmark: the studio's server-side latencies, driven by a scripted client.

A live :class:`~kdil_studio.studio.app.StudioServer` (viser running, no browser) on a
copy-free session: the benchmark links a session's datasets into a temporary session,
so the user's session.json is never touched. The scripted client calls what a browser
event calls (the click handler with a ray, the heatmap button, the frame slider) and
times it until the scene updates are queued for the websocket.

- ``click_ms``: click ray -> keypoint added, saved, marker and labels sent (target ≤ 100 ms).
- ``heatmap_ms``: similarity of one keypoint feature to 100,000 points, colormap, colors
  sent (target ≤ 100 ms).
- ``frame_switch_cold_ms``: a frame never seen (features for both cameras, lift, fuse,
  voxel, labels, cloud sent); ``frame_switch_warm_ms``: the next frame after the
  background prefetch the UI starts on every switch (target ≤ 300 ms, median).

Features come from the session's backend when its weights exist, else from kdil-dense
with random weights (the cost does not depend on the weights).
"""

from __future__ import annotations

import dataclasses
import shutil
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from kdil_studio.errors import NotFoundError

TARGETS_MS = {"click_ms": 100.0, "heatmap_ms": 100.0, "frame_switch_warm_ms": 300.0, "frame_switch_cold_ms": 300.0}
HEATMAP_POINTS = 100_000


def _extractor(weights: Path | None) -> tuple[Any, str]:
    from kdil_studio.features.registry import get_extractor

    try:
        return get_extractor("kdil-dense", weights=weights), "kdil-dense" + ("" if weights is None else f" ({weights})")
    except NotFoundError:
        import torch

        from kdil_studio.features.dense import DenseConfig, DenseNet, save_weights

        tmp = Path(tempfile.mkdtemp(prefix="kdil-bench-")) / "w.pt"
        torch.manual_seed(0)
        save_weights(DenseNet(DenseConfig()), tmp, training={})
        return get_extractor("kdil-dense", weights=tmp), "kdil-dense (random weights: shipped ones not built)"


def run(session: str = "demo", root: Path = Path("sessions"), repeats: int = 10, weights: Path | None = None,
        dataset: str | None = None) -> dict[str, Any]:
    """Median latencies (ms) of click, heatmap repaint (100k points) and frame switch."""
    from kdil_studio.studio.app import StudioServer
    from kdil_studio.session.store import open_or_create
    from kdil_studio.studio.model import Studio
    from kdil_studio.studio.scene import FrameScene, pick

    source = Path(root) / session
    zarrs = sorted(p for p in source.glob("*.zarr") if p.is_dir())
    if dataset is not None:
        zarrs = [p for p in zarrs if p.name == dataset]
    if not zarrs:
        raise NotFoundError(f"no dataset in {source}; run `kdil-studio demo` first (it builds sessions/demo)")
    extractor, backend_label = _extractor(weights)
    tmp_root = Path(tempfile.mkdtemp(prefix="kdil-bench-studio-"))
    try:
        (tmp_root / "bench").mkdir()
        (tmp_root / "bench" / zarrs[0].name).symlink_to(zarrs[0].resolve(), target_is_directory=True)
        studio = Studio(open_or_create("bench", tmp_root), extractor=extractor)
        app = StudioServer(studio, port=0)
        try:
            ui = app.headless()  # a view drawn on the server's own scene: no browser
            studio = ui.view
            scene = studio.scene()
            length = studio.dataset(studio.key.dataset).episode(0).length
            # --- frame switches: cold (nothing cached) and warm (after the UI's prefetch).
            frames = np.linspace(1, length - 2, min(repeats, length - 2)).astype(int)
            cold, warm = [], []
            for f in frames:
                studio._scenes.clear()
                studio.features._maps.clear()
                ui.set_frame(frame=int(f))
                ui.wait_idle()  # until the cloud is sent
                cold.append(ui.timings_ms["frame_switch"])
                for thread in _prefetch_threads():
                    thread.join()
                ui.set_frame(frame=int(f) + 1)
                ui.wait_idle()
                warm.append(ui.timings_ms["frame_switch"])
                for thread in _prefetch_threads():
                    thread.join()
            ui.set_frame(frame=0)
            ui.wait_idle()
            scene = studio.scene()
            # --- clicks on visible object points, from a fixed eye.
            eye = np.array([1.05, -0.55, 0.60], np.float32)
            pts = scene.cloud.points
            mask = scene.object_mask(studio.role)
            targets = [i for i in np.flatnonzero(mask)[::3] if pick(pts, eye, pts[i] - eye) == i][:repeats]
            clicks = []
            for i in targets:
                ui.click(tuple(eye), tuple(pts[i] - eye))
                ui.wait_idle()  # until the keypoint is drawn
                clicks.append(ui.timings_ms["click"])
            # --- heatmap repaint on a 100k-point cloud (the real cloud resampled to 100k).
            n = len(scene.cloud)
            idx = np.random.default_rng(0).choice(n, HEATMAP_POINTS, replace=n < HEATMAP_POINTS)
            big = scene.cloud.select(idx)
            jitter = np.random.default_rng(1).normal(0, 0.001, big.points.shape).astype(np.float32)
            big = dataclasses.replace(big, points=big.points + jitter)
            studio._scene = FrameScene(scene.key, dataclasses.replace(scene.scene, cloud=big, labels=scene.labels[idx]))
            ui.draw_cloud()
            ui.show_heatmap(0)  # switches the color mode (first paint)
            ui.wait_idle()
            heat = []
            for j in range(repeats):
                t0 = time.perf_counter()
                ui.show_heatmap(j % max(1, len(studio.draft()["keypoints"])))
                ui.wait_idle()  # until repainted
                heat.append(1000 * (time.perf_counter() - t0))
        finally:
            app.stop()
    finally:
        shutil.rmtree(tmp_root, ignore_errors=True)
    result = {
        "session": session, "dataset": zarrs[0].name, "backend": backend_label, "repeats": repeats,
        "cloud_points": int(len(scene.cloud)), "heatmap_points": HEATMAP_POINTS,
        "click_ms": float(np.median(clicks)) if clicks else None,
        "heatmap_ms": float(np.median(heat)),
        "frame_switch_cold_ms": float(np.median(cold)),
        "frame_switch_warm_ms": float(np.median(warm)),
        "samples_ms": {"click": clicks, "heatmap": heat, "frame_switch_cold": cold, "frame_switch_warm": warm},
        "targets_ms": TARGETS_MS,
    }
    return result


def _prefetch_threads() -> list:
    import threading

    return [t for t in threading.enumerate() if t.name == "kdil-prefetch"]


def format_table(result: dict[str, Any]) -> str:
    """A fixed-width text table of :func:`run`'s result."""
    rows = [f"studio latencies, median of {result['repeats']} ({result['dataset']}, {result['cloud_points']:,} points, "
            f"{result['backend']})", f"{'action':<34}{'ms':>9}{'target':>9}  verdict"]
    labels = {"click_ms": "click -> keypoint marker", "heatmap_ms": f"heatmap repaint ({result['heatmap_points']:,} pts)",
              "frame_switch_warm_ms": "frame switch (next frame, prefetched)",
              "frame_switch_cold_ms": "frame switch (cold, uncached)"}
    for key, label in labels.items():
        value, goal = result[key], result["targets_ms"][key]
        verdict = "-" if value is None else ("met" if value <= goal else "NOT met")
        rows.append(f"{label:<34}{'-' if value is None else f'{value:.1f}':>9}{goal:>9.0f}  {verdict}")
    return "\n".join(rows)
