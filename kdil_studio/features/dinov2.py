"""The DINOv2 backend (paper, Implementations: "DINOv2 ViT-S/14 as our semantic feature encoder").

transformers' ``Dinov2Model`` loaded offline (``local_files_only=True``) from a local
directory (``--weights DIR`` with ``config.json`` and the weights) or from the Hugging
Face cache (default :data:`DEFAULT_REPO`). Nothing is ever downloaded. transformers is
the optional extra ``kdil-studio[dinov2]``.

Extraction: the image is resized (not cropped) so both sides are multiples of the
patch size 14, normalised with ImageNet statistics, and the last layer's patch tokens
(after the final LayerNorm, CLS token dropped) are L2-normalised into an (h, w, D) map,
one cell per 14x14 patch. Bilinear upsampling to pixels happens where the map is used:
:func:`kdil_studio.geometry.cloud.sample_feature_map` interpolates it at the valid
pixels only, which is the same as upsampling the map and gathering, without the
(H, W, D) array.
"""

from __future__ import annotations

import hashlib
from pathlib import Path
from typing import Any

import numpy as np
import torch

from kdil_studio.errors import InputError, NotFoundError, first_line
from kdil_studio.features.base import (
    IMAGENET_MEAN,
    IMAGENET_STD,
    FeatureMap,
    as_batch,
    check_device,
    image_tensor,
    unit_channels_last,
)
from kdil_studio.template.model import FeatureBackend

NAME = "dinov2"
"""Registry name of this backend."""
DEFAULT_REPO = "facebook/dinov2-small"
"""Hugging Face model id used when no weights directory is given (ViT-S/14, D = 384)."""
PATCH = 14
"""Pixels per patch side of DINOv2."""
WEIGHT_SUFFIXES = (".safetensors", ".bin")
"""Files of a model directory that hold weights (hashed into ``weights_hash``)."""


def hash_weights(model_dir: Path) -> str:
    """``"sha256:<hex>"`` over the weight files of ``model_dir`` in name order (symlinks followed)."""
    digest = hashlib.sha256()
    for path in sorted(p for p in Path(model_dir).iterdir() if p.suffix in WEIGHT_SUFFIXES):
        digest.update(path.name.encode())
        with path.open("rb") as f:
            for block in iter(lambda: f.read(1 << 20), b""):
                digest.update(block)
    return "sha256:" + digest.hexdigest()


def how_to_get() -> str:
    """The one-clause instruction for obtaining the weights offline."""
    return (
        f"on a machine with network run `huggingface-cli download {DEFAULT_REPO}` and copy the Hugging Face "
        "cache here, or pass --weights DIR (a folder with config.json and model.safetensors)"
    )


def resolve_model_dir(weights: Path | None) -> Path:
    """The local model directory: ``weights`` itself, or the cached snapshot of :data:`DEFAULT_REPO`.

    Raises NotFoundError naming where it looked and how to get the weights.
    """
    if weights is not None:
        weights = Path(weights)
        if not (weights / "config.json").is_file() or not any(p.suffix in WEIGHT_SUFFIXES for p in weights.glob("*")):
            raise NotFoundError(f"DINOv2 weights not found in {weights} (need config.json + weights); {how_to_get()}")
        return weights
    from huggingface_hub import constants, snapshot_download
    from huggingface_hub.errors import LocalEntryNotFoundError

    cache = Path(constants.HF_HUB_CACHE)
    try:
        return Path(snapshot_download(DEFAULT_REPO, cache_dir=cache, local_files_only=True))
    except LocalEntryNotFoundError as exc:
        looked = cache / ("models--" + DEFAULT_REPO.replace("/", "--"))
        raise NotFoundError(f"DINOv2 weights not found in the Hugging Face cache at {looked}; {how_to_get()}") from exc


def patch_grid(width: int, height: int) -> tuple[int, int]:
    """(W', H'): the image size rounded down to multiples of 14, at least 14."""
    return max(PATCH, width // PATCH * PATCH), max(PATCH, height // PATCH * PATCH)


class Dinov2Extractor:
    """:class:`~kdil_studio.features.base.FeatureExtractor` for a transformers ``Dinov2Model``.

    An (H, W) image gives an (H' / 14, W' / 14, D) map with (W', H') from
    :func:`patch_grid` (640x480 -> 34x45 cells); ``FeatureMap.stride`` is (W / w, H / h).
    """

    name = NAME
    stride = PATCH
    uses_normals = False

    def __init__(self, model: Any, weights_hash: str, device: str = "cpu") -> None:
        self.device = check_device(device)
        self.model = model.eval().to(device)
        self.dim = int(model.config.hidden_size)
        self.weights_hash = weights_hash
        self._mean = torch.tensor(IMAGENET_MEAN, device=device).view(1, 3, 1, 1)
        self._std = torch.tensor(IMAGENET_STD, device=device).view(1, 3, 1, 1)

    def backend(self) -> FeatureBackend:
        """(name, dim, weights_hash) for knowledge templates."""
        return FeatureBackend(self.name, self.dim, self.weights_hash)

    def extract(self, rgb: np.ndarray, normals: np.ndarray | None = None) -> FeatureMap:
        """(H, W, 3) or (B, H, W, 3) uint8 RGB -> (h, w, D) or (B, h, w, D) unit patch features.

        DINOv2 sees colour only: ``normals`` must be None.
        """
        if normals is not None:
            raise InputError("DINOv2 takes RGB only; pass no normals")
        batch, batched = as_batch(rgb)
        height, width = batch.shape[1:3]
        size = patch_grid(width, height)
        w, h = size[0] // PATCH, size[1] // PATCH
        with torch.inference_mode():
            x = (image_tensor(batch, size, self.device) - self._mean) / self._std
            tokens = self.model(pixel_values=x).last_hidden_state[:, 1:]  # (B, h * w, D), CLS dropped
            features = unit_channels_last(tokens.transpose(1, 2).reshape(len(batch), self.dim, h, w))
        return FeatureMap(
            features=features if batched else features[0],
            stride=(width / w, height / h),
            image_size=(width, height),
        )


def load(device: str = "cpu", weights: Path | None = None) -> Dinov2Extractor:
    """The DINOv2 extractor from ``weights`` (a model directory) or the Hugging Face cache, offline."""
    try:
        from transformers import Dinov2Model
    except ImportError as exc:
        raise NotFoundError("the dinov2 backend needs transformers: pip install 'kdil-studio[dinov2]'") from exc
    model_dir = resolve_model_dir(weights)
    try:
        model = Dinov2Model.from_pretrained(model_dir, local_files_only=True)
    except OSError as exc:
        reason = first_line(exc)
        raise NotFoundError(f"DINOv2 weights in {model_dir} could not be loaded ({reason}); {how_to_get()}") from exc
    return Dinov2Extractor(model, hash_weights(model_dir), device)
