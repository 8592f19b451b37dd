"""The DDIM action chunk as one ONNX graph, run by ONNX Runtime (``--runtime onnx``).

Why: one chunk is 20 U-Net passes of about 23 tiny convolutions each (10-20 time steps,
64-128 channels); eager PyTorch spends most of the chunk in per-call overhead, not in
arithmetic (``kdil-studio bench latency`` counts 0.4 GFLOP at about 5 GFLOP/s on one
thread). :meth:`KeypointDiffusionPolicy.denoise_chunk` traced whole (normalizers, FiLM
modulations, 20 denoising passes, diffusers' DDIM steps unrolled with their constants)
is a static graph that ONNX Runtime executes without the interpreter between the ops.

The graph takes the raw observation (1, 3K + 11) and the initial noise (1, H, 10) that
:meth:`KeypointDiffusionPolicy.chunk_inputs` makes, so a seed gives the same chunk as the
eager policy up to float32 rounding (test). Batch size 1: it serves ``predict_action``.

Exporting needs ``onnx`` and ``onnxscript`` and takes about a minute; the graph is cached
beside the checkpoint (``runs/<run>/checkpoints/onnx/chunk-<key>.onnx``, written
atomically), keyed by the weights, the config and the torch version (:func:`graph_key`),
so each checkpoint exports once.
Running needs only ``onnxruntime`` (the ``onnx`` extra installs all three).
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import tempfile
import warnings
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch
from torch import nn

from kdil_studio.errors import InputError
from kdil_studio.io import atomic_write_bytes
from kdil_studio.policy.config import STATE_DIM

RUNTIMES = ("torch", "onnx")
"""Executors of the action chunk: eager PyTorch, or the exported graph on ONNX Runtime."""

_EXTRA_HINT = "pip install 'kdil-studio[onnx]'"


def check_runtime(runtime: str) -> str:
    """``runtime`` when it is one of :data:`RUNTIMES`; an InputError naming them otherwise."""
    if runtime not in RUNTIMES:
        raise InputError(f"--runtime must be one of {', '.join(RUNTIMES)}, got {runtime!r}")
    return runtime


class _Chunk(nn.Module):
    """``policy.denoise_chunk`` as a module's forward, for the exporter."""

    def __init__(self, policy: nn.Module) -> None:
        super().__init__()
        self.policy = policy

    def forward(self, obs: torch.Tensor, noise: torch.Tensor) -> torch.Tensor:
        return self.policy.denoise_chunk(obs, noise)


def graph_key(policy: nn.Module) -> str:
    """16 hex digits of a SHA-256 over the policy's weights and buffers, its config and the
    torch version: what the exported graph depends on."""
    h = hashlib.sha256()
    h.update(json.dumps(policy.config.to_dict(), sort_keys=True).encode())
    h.update(torch.__version__.encode())
    for name, tensor in sorted(policy.state_dict().items()):
        h.update(name.encode())
        h.update(tensor.detach().cpu().contiguous().numpy().tobytes())
    return h.hexdigest()[:16]


def export_chunk(policy: nn.Module, path: str | Path) -> Path:
    """Export ``policy``'s batch-1 action chunk (obs (1, 3K + 11), noise (1, H, 10) -> actions
    (1, H, 10)) to one self-contained ONNX file at ``path``, atomically."""
    try:
        import onnx  # noqa: F401  (the exporter needs both)
        import onnxscript  # noqa: F401
    except ImportError as exc:
        raise InputError(f"exporting the ONNX chunk needs onnx and onnxscript ({exc.name} is missing): "
                         f"{_EXTRA_HINT}") from None
    obs = torch.zeros(1, policy.config.obs_dim)
    noise = torch.zeros(1, policy.config.horizon, STATE_DIM)
    was_training = policy.training
    policy.eval()
    quiet = logging.getLogger("torch.onnx")
    level = quiet.level
    quiet.setLevel(logging.ERROR)
    try:
        with torch.no_grad(), warnings.catch_warnings():
            warnings.simplefilter("ignore")
            program = torch.onnx.export(_Chunk(policy), (obs, noise), dynamo=True, optimize=False,
                                        external_data=False, verbose=False,
                                        input_names=["obs", "noise"], output_names=["actions"])
    finally:
        quiet.setLevel(level)
        policy.train(was_training)
    atomic_write_bytes(path, program.model_proto.SerializeToString())
    return Path(path)


def _session_options(ort, threads: int | None = None):
    """ONNX Runtime session options: ``threads`` intra-op threads (default torch's), errors
    only in the log (it warns that Mish cannot be constant-folded)."""
    options = ort.SessionOptions()
    options.intra_op_num_threads = int(threads or torch.get_num_threads())
    options.inter_op_num_threads = 1
    options.log_severity_level = 3
    return options


def _import_ort():
    try:
        import onnxruntime
    except ImportError:
        raise InputError(f"--runtime onnx needs onnxruntime: {_EXTRA_HINT}") from None
    return onnxruntime


def cached_chunk(policy: nn.Module, cache_dir: str | Path, echo: Callable[[str], None] | None = None) -> Path:
    """The graph of ``policy`` in ``cache_dir`` (``chunk-<graph_key>.onnx``), made first when
    missing (``echo`` says so): exported (:func:`export_chunk`), then simplified once by ONNX
    Runtime's extended graph optimizations (about 13 600 nodes -> 6 300 for 20 steps), which
    would otherwise take seconds at every load. Written atomically."""
    path = Path(cache_dir) / f"chunk-{graph_key(policy)}.onnx"
    if path.exists():
        return path
    ort = _import_ort()
    if echo is not None:
        echo(f"exporting the action chunk to ONNX (once per checkpoint, about a minute): {path}")
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        export_dir = tempfile.TemporaryDirectory(dir=path.parent, prefix=".export-")
    except OSError as exc:
        raise InputError(f"cannot write the ONNX graph beside the checkpoint ({path.parent}): "
                         f"{exc.strerror or exc}") from None
    with export_dir as tmp:
        raw, simplified = Path(tmp) / "raw.onnx", Path(tmp) / "simplified.onnx"
        export_chunk(policy, raw)
        options = _session_options(ort)
        options.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_EXTENDED
        options.optimized_model_filepath = str(simplified)
        ort.InferenceSession(str(raw), options, providers=["CPUExecutionProvider"])
        os.replace(simplified, path)
    return path


class OnnxChunkPolicy:
    """A policy whose ``predict_action`` runs the exported chunk on ONNX Runtime.

    Args:
        policy: the loaded torch policy (makes the chunk's inputs; its ``config`` is this one's).
        path: the exported graph (:func:`export_chunk`) of exactly this policy.
        threads: ONNX Runtime intra-op threads (default: torch's current thread count).
    """

    def __init__(self, policy: nn.Module, path: str | Path, threads: int | None = None) -> None:
        ort = _import_ort()
        self.policy = policy
        self.config = policy.config
        self.session = ort.InferenceSession(str(path), _session_options(ort, threads),
                                            providers=["CPUExecutionProvider"])

    def predict_action(self, keypoints: np.ndarray, state: np.ndarray, progress: float, seed: int = 0) -> np.ndarray:
        """One action chunk (horizon, 10) float32, as ``KeypointDiffusionPolicy.predict_action``."""
        obs, noise = self.policy.chunk_inputs(keypoints, state, progress, seed)
        (actions,) = self.session.run(None, {"obs": obs.numpy(), "noise": noise.numpy()})
        return actions[0].astype(np.float32)


def onnx_policy(policy: nn.Module, cache_dir: str | Path, threads: int | None = None,
                echo: Callable[[str], None] | None = None) -> OnnxChunkPolicy:
    """The :class:`OnnxChunkPolicy` of ``policy``, its graph cached in ``cache_dir`` (the
    ``onnx/`` folder beside its checkpoint file, :func:`cached_chunk`)."""
    return OnnxChunkPolicy(policy, cached_chunk(policy, cache_dir, echo), threads)
