"""A run's checkpoint on disk: where it is, reading and writing it, and loading the policy it holds.

``runs/<run>/checkpoints/latest.pt`` is written atomically by :func:`kdil_studio.policy.train.train`
(``torch.save`` to bytes + :func:`kdil_studio.io.atomic_write_bytes`) and read with
``weights_only=True`` (no arbitrary unpickling). It holds the model (with both
normalizers), the EMA weights, optimizer, LR scheduler, the step, the RNG states and
``mean_length``; :mod:`kdil_studio.policy.diffusion` stays a pure model.
"""

from __future__ import annotations

import io
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING

import torch

from kdil_studio.errors import FormatError, NotFoundError, first_line
from kdil_studio.io import atomic_write_bytes

if TYPE_CHECKING:
    from kdil_studio.policy.diffusion import KeypointDiffusionPolicy
    from kdil_studio.policy.onnx_chunk import OnnxChunkPolicy

CHECKPOINT_FORMAT = "kdil-policy-checkpoint"
CHECKPOINT_VERSION = 2
"""2: observation normalizers leave constant dimensions unscaled (version 1 scaled them by
2e4, which broke closed-loop rollouts; such runs must be retrained)."""


def checkpoint_path(path: str | Path) -> Path:
    """The checkpoint file ``path`` names: itself, or a run folder's ``checkpoints/latest.pt``."""
    path = Path(path)
    return path / "checkpoints" / "latest.pt" if path.is_dir() else path


def write_checkpoint(path: str | Path, ckpt: dict) -> None:
    """Write the checkpoint dict ``ckpt`` to ``path`` atomically."""
    buf = io.BytesIO()
    torch.save(ckpt, buf)
    atomic_write_bytes(path, buf.getvalue())


def read_checkpoint(path: str | Path) -> dict:
    """Load a checkpoint written by :func:`kdil_studio.policy.train.train` (checks its format tag and version)."""
    path = checkpoint_path(path)
    if not path.exists():
        raise NotFoundError(f"no checkpoint at {path}")
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # any unpickling failure (truncated, not a torch file) means no checkpoint
        raise FormatError(f"{path} is not a readable policy checkpoint ({first_line(exc)}); "
                          "retrain the run") from exc
    if not isinstance(ckpt, dict) or ckpt.get("format") != CHECKPOINT_FORMAT:
        raise FormatError(f"{path} is not a kdil-studio policy checkpoint")
    if ckpt.get("version") != CHECKPOINT_VERSION:
        hint = "; version 1 normalised observations wrongly: retrain the run" if ckpt.get("version") == 1 else ""
        raise FormatError(f"{path}: checkpoint version {ckpt.get('version')} is not {CHECKPOINT_VERSION}{hint}")
    return ckpt


def load_policy(path: str | Path, use_ema: bool | None = None, runtime: str = "torch",
                echo: Callable[[str], None] | None = None
                ) -> tuple[KeypointDiffusionPolicy | OnnxChunkPolicy, dict]:
    """Load a policy from a training checkpoint; returns (policy, info).

    ``use_ema``: take the EMA weights (default: when the run used EMA). ``runtime``
    ``"onnx"`` returns an :class:`~kdil_studio.policy.onnx_chunk.OnnxChunkPolicy` (same
    ``predict_action``) whose graph is cached in ``checkpoints/onnx/`` beside the checkpoint,
    exported first when missing (``echo`` says so). ``info`` holds ``mean_length``
    (progress total at execution), ``step``, ``keypoint_names``.
    """
    from kdil_studio.policy.config import PolicyConfig
    from kdil_studio.policy.diffusion import KeypointDiffusionPolicy
    from kdil_studio.policy.onnx_chunk import check_runtime, onnx_policy

    check_runtime(runtime)
    ckpt = read_checkpoint(path)
    config = PolicyConfig.from_dict(ckpt["config"])
    policy = KeypointDiffusionPolicy(config)
    weights = ckpt["model"]
    if (config.use_ema if use_ema is None else use_ema) and ckpt.get("ema") is not None:
        weights = ckpt["ema"]
    policy.load_state_dict(weights)
    policy.eval()
    info = {k: ckpt[k] for k in ("mean_length", "step", "keypoint_names") if k in ckpt}
    if runtime == "onnx":
        return onnx_policy(policy, checkpoint_path(path).parent / "onnx", echo=echo), info
    return policy, info
