"""``kdil-studio bench import``: frames per second of a ``folder`` import (PNG colour + 16-bit PNG depth, 640x480).

Each repeat imports the same folder into a fresh dataset (planning, decoding, checks, zarr
compression and the commits; no features) and is timed end to end; the median frames per
second over the repeats is reported against the goal of :data:`GOAL_FPS` per camera on this
machine's cores, beside the CPU time per frame (all threads; on a shared machine the wall
time grows with the other jobs, the CPU time much less) and the frame rate that CPU time allows on
the idle cores the decoding threads use. Without ``--source`` the folder is made once: camera-like frames (smooth
shading, sensor noise of a few levels, depth of a tilted plane with 1 mm noise and 5% holes),
so PNG and zstd see data that compresses like a real camera's, not noise or flat colour.
"""

from __future__ import annotations

import os
import platform
import resource
import statistics
import tempfile
import time
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import yaml

from kdil_studio.bench.host import StealMeter, describe_steal
from kdil_studio.data.importers import ImportOptions, plan_import
from kdil_studio.data.importers.writer import write_episodes

GOAL_FPS = 30.0
"""Frames per second per 640x480 RGB-D camera the import must reach (issue 39)."""
WIDTH, HEIGHT = 640, 480


def make_folder(path: Path, frames: int, seed: int = 0) -> Path:
    """A ``folder`` source of ``frames`` camera-like 640x480 frames with its calibration (module docstring)."""
    rng = np.random.default_rng(seed)
    (path / "rgb").mkdir(parents=True)
    (path / "depth").mkdir()
    v, u = np.mgrid[0:HEIGHT, 0:WIDTH].astype(np.float32)
    for i in range(frames):
        shade = 90 + 60 * np.sin(u / 97 + i / 9) * np.cos(v / 71) + 0.08 * u
        rgb = np.stack([shade, shade * 0.9 + 20, shade * 0.7 + 40], axis=2) + rng.normal(0, 3, (HEIGHT, WIDTH, 3))
        depth = 800 + 0.9 * v + 0.3 * u + 30 * np.sin(u / 50 + i / 5) + rng.normal(0, 1, (HEIGHT, WIDTH))
        depth[rng.random((HEIGHT, WIDTH)) < 0.05] = 0
        cv2.imwrite(str(path / "rgb" / f"{i:05d}.png"), np.clip(rgb, 0, 255).astype(np.uint8))
        cv2.imwrite(str(path / "depth" / f"{i:05d}.png"), depth.astype(np.uint16))
    entry = {"K": [[525.0, 0, 319.5], [0, 525.0, 239.5], [0, 0, 1]], "T_base_cam": np.eye(4).tolist(),
             "depth_scale": 1000}
    (path / "calibration.yaml").write_text(yaml.safe_dump({"cameras": {"camera": entry}}))
    return path


def run(frames: int = 60, repeats: int = 3, source: Path | None = None, workers: int = 2) -> dict[str, Any]:
    """Time ``repeats`` imports of ``source`` (default: a made folder of ``frames`` frames)."""
    with tempfile.TemporaryDirectory(prefix="kdil-bench-import-") as tmp:
        tmp_path = Path(tmp)
        src = Path(source) if source is not None else make_folder(tmp_path / "frames", frames)
        options = ImportOptions(workers=workers)
        times, cpu, counts = [], [], []
        with StealMeter() as steal:
            for r in range(repeats):
                start, start_cpu = time.perf_counter(), _cpu_seconds()
                summary = write_episodes(plan_import("folder", src, options), tmp_path / f"out{r}.zarr")
                times.append(time.perf_counter() - start)
                cpu.append(_cpu_seconds() - start_cpu)
                counts.append(summary.frames)
        size = sum(p.stat().st_size for p in (tmp_path / "out0.zarr").rglob("*") if p.is_file())
    fps = [n / t for n, t in zip(counts, times)]
    cpu_ms = statistics.median(1000 * c / n for c, n in zip(cpu, counts))
    return {"frames": counts[0], "repeats": repeats, "workers": workers, "seconds": times,
            "cpu_ms_per_frame_median": cpu_ms, "cpu_bound_fps": 1000 * min(workers, os.cpu_count() or 1) / cpu_ms,
            "fps_median": statistics.median(fps), "fps": fps, "goal_fps": GOAL_FPS,
            "met": statistics.median(fps) >= GOAL_FPS, "dataset_mb_per_frame": size / counts[0] / 1e6,
            "source": str(source) if source is not None else "made (camera-like)",
            "host": {"cpus": os.cpu_count(), "processor": _cpu_model(), "python": platform.python_version(),
                     "steal_percent": steal.percent}}


def _cpu_seconds() -> float:
    """CPU time (user + system) of this process and all its threads, seconds."""
    usage = resource.getrusage(resource.RUSAGE_SELF)
    return usage.ru_utime + usage.ru_stime


def _cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def format_table(result: dict[str, Any]) -> str:
    """The result as lines of text."""
    host = result["host"]
    return "\n".join([
        f"import folder: {result['frames']} frames 640x480 RGB-D (one camera), {result['repeats']} repeats, "
        f"{result['workers']} decoding threads",
        f"median {result['fps_median']:.1f} frames/s (runs: {', '.join(f'{f:.1f}' for f in result['fps'])}); goal "
        f">= {result['goal_fps']:.0f}: {'met' if result['met'] else 'NOT met'}",
        f"CPU {result['cpu_ms_per_frame_median']:.1f} ms per frame (all threads): at most "
        f"{result['cpu_bound_fps']:.1f} frames/s on {min(result['workers'], host['cpus'] or 1)} idle cores",
        f"dataset {result['dataset_mb_per_frame']:.2f} MB per frame; host {host['cpus']} CPUs, {host['processor']}; "
        f"{describe_steal(host['steal_percent'])}",
    ])
