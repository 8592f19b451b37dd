"""The feature extractor protocol (paper, "Semantic Feature Generation").

An extractor turns an RGB image into a dense map of unit-length semantic features.
The map covers the whole image uniformly (the image is resized, never cropped, before
the network sees it), so :func:`kdil_studio.geometry.cloud.sample_feature_map` and
:func:`kdil_studio.geometry.cloud.lift` sample it at any pixel without knowing which
backend made it.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np
import torch
import torch.nn.functional as F

from kdil_studio.errors import InputError
from kdil_studio.geometry.cloud import sample_feature_map
from kdil_studio.template.model import FeatureBackend


@dataclass(frozen=True, eq=False)
class FeatureMap:
    """Dense features of one image or a batch of images of one size (compared by identity)."""

    features: np.ndarray
    """(h, w, D) or (B, h, w, D) float32, channels last; every cell is L2-normalised."""
    stride: tuple[float, float]
    """(s_x, s_y) = (W / w, H / h): image pixels per feature cell along columns and rows."""
    image_size: tuple[int, int]
    """(W, H) of the input image, pixels."""

    def __post_init__(self) -> None:
        if self.features.ndim not in (3, 4) or self.features.dtype != np.float32:
            raise InputError(f"features must be (h, w, D) or (B, h, w, D) float32, got "
                             f"{self.features.shape} {self.features.dtype}")

    @property
    def batched(self) -> bool:
        """True when :attr:`features` has a leading batch axis."""
        return self.features.ndim == 4

    def sample(self, pixels: np.ndarray, index: int | None = None) -> np.ndarray:
        """(N, D) float32 bilinear samples at (N, 2) pixels (u, v) of image ``index``.

        ``index`` selects the image of a batched map and must be None for an unbatched
        one. Samples between cells are interpolations of unit vectors, so they can be
        slightly shorter than 1; :func:`kdil_studio.features.similarity.similarity`
        normalises them.
        """
        if self.batched != (index is not None):
            raise InputError("pass index=i for a batched feature map and index=None for a single one")
        fmap = self.features if index is None else self.features[index]
        return sample_feature_map(fmap, pixels, self.image_size)


@runtime_checkable
class FeatureExtractor(Protocol):
    """A pretrained per-pixel feature extractor F(I) (e.g. DINOv2 or kdil-dense)."""

    name: str
    """Registry name, the one ``--features NAME`` takes, e.g. ``"kdil-dense"``."""
    dim: int
    """Feature dimension D."""
    weights_hash: str
    """``"sha256:<hex>"`` of the weights file(s); templates record it."""
    stride: int
    """Nominal output stride: input pixels per feature cell of the network (4, 14)."""
    device: str
    """Torch device the network runs on, ``"cpu"`` or ``"cuda[:k]"``."""
    uses_normals: bool
    """Whether :meth:`extract` takes the view's surface normals as well as its RGB."""

    def backend(self) -> FeatureBackend:
        """The (name, dim, weights_hash) a knowledge template records."""
        ...

    def extract(self, rgb: np.ndarray, normals: np.ndarray | None = None) -> FeatureMap:
        """Features of (H, W, 3) uint8 RGB, or of a (B, H, W, 3) uint8 batch.

        ``normals``: (h, w, 3) or (B, h, w, 3) float32 camera-frame unit normals of the
        same views at any resolution (:func:`kdil_studio.geometry.normals.depth_normals`), given exactly when
        :attr:`uses_normals`. Returns a :class:`FeatureMap` with (h, w, D) or (B, h, w, D)
        float32 unit features covering the image uniformly.
        """
        ...


def as_batch(rgb: np.ndarray) -> tuple[np.ndarray, bool]:
    """Validate RGB input; return it as a (B, H, W, 3) uint8 batch and whether it was one.

    Raises :class:`InputError` unless ``rgb`` is (H, W, 3) or (B, H, W, 3) uint8 with
    B >= 1.
    """
    rgb = np.asarray(rgb)
    if rgb.dtype != np.uint8 or rgb.ndim not in (3, 4) or rgb.shape[-1] != 3 or 0 in rgb.shape:
        raise InputError(f"rgb must be (H, W, 3) or (B, H, W, 3) uint8, got {rgb.shape} {rgb.dtype}")
    return (rgb, True) if rgb.ndim == 4 else (rgb[None], False)


def check_device(device: str) -> str:
    """``device`` if torch can use it; :class:`InputError` naming the fix otherwise."""
    try:
        resolved = torch.device(device)
    except (RuntimeError, TypeError) as exc:
        raise InputError(f"unknown device {device!r}; use 'cpu' or 'cuda'") from exc
    if resolved.type == "cuda" and not torch.cuda.is_available():
        raise InputError(f"device {device!r} asked for but CUDA is not available here; use --device cpu")
    if resolved.type not in ("cpu", "cuda"):
        raise InputError(f"device {device!r} is not supported; use 'cpu' or 'cuda'")
    return device


IMAGENET_MEAN = (0.485, 0.456, 0.406)
"""Per-channel RGB mean of ImageNet on [0, 1] images (the DINOv2 and kdil-dense input norm)."""
IMAGENET_STD = (0.229, 0.224, 0.225)
"""Per-channel RGB standard deviation of ImageNet on [0, 1] images."""


def image_tensor(batch: np.ndarray, size: tuple[int, int], device: str) -> torch.Tensor:
    """(B, 3, H', W') float32 in [0, 1] on ``device`` from a (B, H, W, 3) uint8 batch.

    The batch is resized to ``size`` = (W', H') with bilinear, antialiased,
    ``align_corners=False`` interpolation (pixel centres map as x' = (x + 0.5) W'/W - 0.5,
    the convention of :func:`sample_feature_map`); no resize when the size is unchanged.
    """
    x = torch.from_numpy(np.ascontiguousarray(batch)).to(device).permute(0, 3, 1, 2).float().div_(255.0)
    if (x.shape[3], x.shape[2]) != tuple(size):
        x = F.interpolate(x, size=(size[1], size[0]), mode="bilinear", align_corners=False, antialias=True)
    return x


def unit_channels_last(features: torch.Tensor) -> np.ndarray:
    """(B, h, w, D) float32 numpy of a (B, D, h, w) tensor, each cell L2-normalised.

    Cells of norm < 1e-12 become zero vectors instead of NaN.
    """
    unit = F.normalize(features.float(), dim=1, eps=1e-12)
    return unit.permute(0, 2, 3, 1).contiguous().cpu().numpy()
