"""Benchmark: feature extraction cost per frame, kdil-dense vs DINOv2 ViT-S/14.

Both networks are randomly initialised (seeded): weights do not change the cost, and
nothing needs to be trained or downloaded. Each case is warmed up, then timed
``repeats`` times; the median is reported. The kdil-dense cases are timed in turn, one
call of each per round, so a slow spell of a shared host slows all of them alike. torch's thread count is left at its
default, so the numbers are those of a plain ``kdil-studio`` process on this machine.

- ``kdil-dense``: :class:`~kdil_studio.features.dense.DenseExtractor` on a 640x480
  uint8 frame, end to end (uint8 -> tensor, network, unit features as numpy), and the
  network alone; then ``DenseConfig(normals=True)`` end to end from a 640x480 depth image
  (:func:`~kdil_studio.geometry.normals.depth_normals`, then the network with the normals),
  and the normals alone.
- ``dinov2-vits14``: transformers' ``Dinov2Model`` with the ViT-S/14 config (hidden 384,
  12 layers, 6 heads) on one 448x448 input (32x32 patches), forward only.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any

import numpy as np
import torch

from kdil_studio.bench.host import StealMeter, describe_steal, torch_threads
from kdil_studio.errors import NotFoundError
from kdil_studio.features.dense import DenseConfig, DenseExtractor, DenseNet, fused_for_inference
from kdil_studio.geometry.normals import depth_normals

FRAME = (640, 480)
"""(W, H) of the kdil-dense frame, pixels."""
VIT_SIDE = 448
"""Side of the square ViT-S/14 input, pixels (32 patches of 14)."""
DENSE_GOAL_MS = 40.0
"""The kdil-dense target: median ms per 640x480 frame on a 2-core CPU."""
WARMUP = 2
"""Untimed runs before timing each case."""


def _median_ms(fn: Callable[[], object], repeats: int) -> float:
    return _interleaved_medians_ms({"": fn}, repeats)[""]


def _interleaved_medians_ms(cases: dict[str, Callable[[], object]], repeats: int) -> dict[str, float]:
    """Median ms of each case over ``repeats`` rounds, each round one call of every case in turn."""
    for fn in cases.values():
        for _ in range(WARMUP):
            fn()
    times: dict[str, list[float]] = {name: [] for name in cases}
    for _ in range(repeats):
        for name, fn in cases.items():
            start = time.perf_counter()
            fn()
            times[name].append(time.perf_counter() - start)
    return {name: float(np.median(t) * 1e3) for name, t in times.items()}


def _params(module: torch.nn.Module) -> int:
    return sum(p.numel() for p in module.parameters())


def run(repeats: int = 10, threads: int | None = None) -> dict[str, Any]:
    """Time both backends; returns the JSON-ready result (times in ms, medians of ``repeats``).

    ``threads`` sets torch's intra-op thread count for the run (restored afterwards);
    None keeps the default. On a CPU shared with other busy processes, 1 thread can be
    far faster than the default: OpenMP workers wait for each other at every op.
    """
    with torch_threads(threads), StealMeter() as steal:
        result = _run(repeats)
    return {**result, "steal_percent": steal.percent}


def _run(repeats: int) -> dict[str, Any]:
    torch.manual_seed(0)
    net = DenseNet(DenseConfig()).eval()
    extractor = DenseExtractor(net, "sha256:random-init")
    frame = np.random.default_rng(0).integers(0, 256, size=(FRAME[1], FRAME[0], 3), dtype=np.uint8)
    frame_tensor = torch.rand(1, 3, FRAME[1], FRAME[0]).contiguous(memory_format=torch.channels_last)
    fast_net = fused_for_inference(net).to(memory_format=torch.channels_last)
    with_normals = DenseExtractor(DenseNet(DenseConfig(normals=True)).eval(), "sha256:random-init")
    depth = np.random.default_rng(1).uniform(0.5, 0.7, size=(FRAME[1], FRAME[0])).astype(np.float32)
    intrinsics = (600.0, 600.0, FRAME[0] / 2 - 0.5, FRAME[1] / 2 - 0.5)
    with torch.inference_mode():
        dense = _interleaved_medians_ms({
            "ms_per_frame": lambda: extractor.extract(frame),
            "network_ms": lambda: fast_net(frame_tensor),
            "with_normals_ms": lambda: with_normals.extract(frame, normals=depth_normals(depth, intrinsics)),
            "normals_ms": lambda: depth_normals(depth, intrinsics),
        }, repeats)
    try:
        from transformers import Dinov2Config, Dinov2Model
    except ImportError as exc:
        raise NotFoundError("the ViT-S/14 case needs transformers: pip install 'kdil-studio[dinov2]'") from exc
    vit = Dinov2Model(Dinov2Config(hidden_size=384, num_hidden_layers=12, num_attention_heads=6, patch_size=14)).eval()
    pixels = torch.rand(1, 3, VIT_SIDE, VIT_SIDE)
    with torch.inference_mode():
        vit_ms = _median_ms(lambda: vit(pixel_values=pixels), repeats)
    return {
        "threads": torch.get_num_threads(),
        "repeats": repeats,
        "kdil-dense": {
            "input": list(FRAME),
            **dense,
            "goal_ms": DENSE_GOAL_MS,
            "params": _params(net),
            "dim": net.config.dim,
            "stride": extractor.stride,
        },
        "dinov2-vits14": {
            "input": [VIT_SIDE, VIT_SIDE],
            "ms_per_frame": vit_ms,
            "params": _params(vit),
            "dim": 384,
            "stride": 14,
        },
    }


def format_table(result: dict[str, Any]) -> str:
    """A fixed-width text table of :func:`run`'s result."""
    dense, vit = result["kdil-dense"], result["dinov2-vits14"]
    def verdict(ms: float) -> str:
        return "met" if ms <= dense["goal_ms"] else "NOT met"

    rows = [
        f"feature extraction, median of {result['repeats']} ({result['threads']} torch threads)",
        f"{'backend':<16}{'input':>10}{'ms/frame':>10}{'params':>11}{'D':>5}{'stride':>8}",
        f"{'kdil-dense':<16}{'x'.join(map(str, dense['input'])):>10}{dense['ms_per_frame']:>10.1f}"
        f"{dense['params']:>11,}{dense['dim']:>5}{dense['stride']:>8}",
        f"{'  network only':<16}{'':>10}{dense['network_ms']:>10.1f}",
        f"{'  with normals':<16}{'+depth':>10}{dense['with_normals_ms']:>10.1f}   (normals alone "
        f"{dense['normals_ms']:.1f} ms)",
        f"{'dinov2-vits14':<16}{'x'.join(map(str, vit['input'])):>10}{vit['ms_per_frame']:>10.1f}"
        f"{vit['params']:>11,}{vit['dim']:>5}{vit['stride']:>8}",
        f"kdil-dense goal <= {dense['goal_ms']:.0f} ms: {verdict(dense['ms_per_frame'])}, with normals "
        f"{verdict(dense['with_normals_ms'])}",
        describe_steal(result.get("steal_percent")),
    ]
    return "\n".join(rows)
