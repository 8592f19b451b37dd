"""kdil-dense: the built-in feature extractor, a compact fully-convolutional network.

A ResNet-style encoder (basic blocks at strides 4, 8, 16, 32) and an FPN-style
top-down head that merges all levels at stride 4 and projects to D unit features.
It is trained by this project (Dense Object Nets style pixelwise contrastive loss on
ground-truth correspondences between renders of procedural instances; see
``kdil-studio features train``) and ships as ``features/weights/kdil-dense.pt`` with
its config, training config and a ``.sha256`` file beside it.

Checkpoint format (``torch.save`` of a dict, loaded with ``weights_only=True``)::

    {"format": "kdil-dense/1", "config": {DenseConfig fields}, "training": {...},
     "state_dict": {name: tensor}}
"""

from __future__ import annotations

import copy
import hashlib
import io
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn
from torch.nn.utils.fusion import fuse_conv_bn_eval

from kdil_studio.errors import FormatError, InputError, NotFoundError, first_line
from kdil_studio.features.base import (
    IMAGENET_MEAN,
    IMAGENET_STD,
    FeatureMap,
    as_batch,
    check_device,
    image_tensor,
    unit_channels_last,
)
from kdil_studio.io import atomic_write_bytes, atomic_write_text
from kdil_studio.template.model import FeatureBackend

NAME = "kdil-dense"
"""Registry name of this backend."""
FORMAT = "kdil-dense/1"
"""Checkpoint format tag this code writes and reads."""
SHIPPED_WEIGHTS = Path(__file__).parent / "weights" / "kdil-dense.pt"
"""Where the package's trained weights live (built by ``kdil-studio features train``)."""
BUILD_COMMAND = "kdil-studio features train --out kdil_studio/features/weights/kdil-dense.pt"
"""The command that builds :data:`SHIPPED_WEIGHTS`."""


@dataclass(frozen=True)
class DenseConfig:
    """Architecture of :class:`DenseNet`; defaults cost 20-30 ms a 640x480 frame on 2 CPU cores (budget 40 ms)."""

    dim: int = 32
    """Output feature dimension D, 16..64 (Dense Object Nets use 3..16; more separates parts better)."""
    widths: tuple[int, ...] = (24, 48, 96, 192)
    """Encoder channels at strides 4, 8, 16, 32 (ResNet-18 has 64..512; 1/3 keeps the speed goal)."""
    blocks: tuple[int, ...] = (1, 1, 2, 2)
    """Basic residual blocks per encoder stage (ResNet-18 has 2 at every stage). Two at strides
    16 and 32 widen the receptive field to about 390 px (one each: about 200) and told the
    tool's and drawer's parts apart better, at 1.2-1.3 times the cost of one each."""
    head_width: int = 32
    """Channels of the top-down (FPN) head."""
    mean: tuple[float, float, float] = field(default=IMAGENET_MEAN)
    """RGB mean subtracted from [0, 1] input."""
    std: tuple[float, float, float] = field(default=IMAGENET_STD)
    """RGB standard deviation dividing [0, 1] input."""
    normals: bool = False
    """Take the view's surface normals (:mod:`kdil_studio.geometry.normals`, from the depth
    image) as three input channels after RGB, so shape is seen as well as colour."""

    @property
    def in_channels(self) -> int:
        """Input channels: RGB, and the three normal components when :attr:`normals`."""
        return 6 if self.normals else 3

    def __post_init__(self) -> None:
        if not 16 <= self.dim <= 64:
            raise InputError(f"DenseConfig.dim must be in [16, 64], got {self.dim}")
        if len(self.widths) != 4 or len(self.blocks) != 4 or min(self.blocks) < 1:
            raise InputError("DenseConfig.widths and .blocks need 4 entries (strides 4..32), blocks >= 1")

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> DenseConfig:
        """The config stored in a checkpoint (lists become tuples); FormatError on unknown fields."""
        known = set(cls.__dataclass_fields__)
        if not isinstance(data, dict) or set(data) - known:
            raise FormatError(f"checkpoint 'config' has unknown fields {sorted(set(data) - known)}")
        return cls(**{k: tuple(v) if isinstance(v, list) else v for k, v in data.items()})


OUTPUT_STRIDE = 4
"""Input pixels per output feature cell."""
INPUT_MULTIPLE = 32
"""Input sides must be multiples of this (the deepest stage has stride 32)."""


class Normalize(nn.Module):
    """The stem's input: (B, 3, H, W) RGB in [0, 1] -> (x - mean) / std per channel, then with
    ``normals`` ((B, 3, H/2, W/2), see :class:`DenseNet`) those upsampled to H x W
    (bilinear) and appended: (B, 6, H, W). Mean and std are not saved weights."""

    def __init__(self, mean: tuple[float, ...], std: tuple[float, ...]) -> None:
        super().__init__()
        self.register_buffer("mean", torch.tensor(mean).view(1, -1, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(std).view(1, -1, 1, 1), persistent=False)

    def forward(self, x: torch.Tensor, normals: torch.Tensor | None = None) -> torch.Tensor:
        x = (x - self.mean) / self.std
        if normals is None:
            return x
        return torch.cat([x, F.interpolate(normals, size=x.shape[2:], mode="bilinear", align_corners=False)], 1)


UPSAMPLED_TAPS = torch.tensor([[0.75, 0.25, 0.0], [0.25, 0.75, 0.75], [0.0, 0.0, 0.25]])
"""(3, 3): row t, column a: the weight of half-resolution pixel o + t in the 2x bilinear
upsample (align_corners False) at full-resolution pixel 2 o + a, for t, a in (-1, 0, 1); it
holds at the image's ends with the half-resolution image replicate-padded."""


class FusedInputConv(nn.Module):
    """``conv(normalize(x, normals))`` (a stride-2, 3x3, zero-padded convolution of
    :class:`Normalize`'s output) without building that input.

    RGB: with zero padding, ``conv(pad((x - m) / s), W) + b = conv(pad(x), W / s) + offset``
    where ``offset = b - conv(pad(m / s everywhere on the image), W)``: constant inside,
    different where the kernel reaches the padding. The offset depends only on the input
    size, so it is computed once per (H, W, device) and kept. On a 640x480 frame it saves
    the two broadcast passes over the channels-last image (33.9 -> 31.1 ms a frame on 2 CPU
    threads, timed interleaved).

    Normals: a stride-2 convolution of the 2x bilinear upsample of an (h, w) image is a
    stride-1 3x3 convolution of the replicate-padded (h, w) image with kernel
    ``T W T^T`` (:data:`UPSAMPLED_TAPS`), except on the first output row and column, where
    the full-resolution kernel's first row (column) read the zero padding: that part is
    taken off again (and the corner, taken off twice, put back). So the normals are never
    upsampled and never concatenated. Both parts are exact up to float rounding.
    """

    def __init__(self, conv: nn.Conv2d, normalize: Normalize) -> None:
        super().__init__()
        if (conv.padding_mode != "zeros" or conv.groups != 1 or conv.kernel_size != (3, 3) or conv.stride != (2, 2)
                or conv.padding != (1, 1) or conv.dilation != (1, 1)):
            raise InputError("FusedInputConv folds only zero-padded, ungrouped 3x3 convolutions of stride 2")
        rgb = normalize.std.shape[1]
        weight = conv.weight.detach()
        self.conv = copy.deepcopy(conv)
        self.conv.in_channels = rgb
        self.conv.bias = None
        self.conv.weight = nn.Parameter(weight[:, :rgb] / normalize.std, requires_grad=False)
        self.register_buffer("unfolded_weight", weight[:, :rgb].clone())
        bias = conv.bias.detach() if conv.bias is not None else torch.zeros(conv.out_channels)
        self.register_buffer("bias", bias.clone().view(1, -1, 1, 1))
        self.register_buffer("shift", normalize.mean / normalize.std)  # (1, C, 1, 1)
        self._offsets: dict[tuple[int, int, torch.device], torch.Tensor] = {}
        w = weight[:, rgb:]  # (O, 3, 3, 3) of the normals, or (O, 0, 3, 3)
        taps = UPSAMPLED_TAPS.to(w)
        self.register_buffer("normals_weight", (taps @ w @ taps.T).contiguous(memory_format=torch.channels_last))
        self.register_buffer("first_row", w[:, :, 0, :] @ taps.T)  # (O, 3, 3): read where row -1 was padding
        self.register_buffer("first_col", w[:, :, :, 0] @ taps.T)
        self.register_buffer("corner", w[:, :, 0, 0])  # (O, 3)

    def _offset(self, height: int, width: int) -> torch.Tensor:
        key = (height, width, self.shift.device)
        if key not in self._offsets:
            image = self.shift.expand(1, -1, height, width)
            conv = self.conv
            border = F.conv2d(image, self.unfolded_weight, None, conv.stride, conv.padding, conv.dilation)
            self._offsets[key] = (self.bias - border).contiguous(memory_format=torch.channels_last)
        return self._offsets[key]

    def forward(self, x: torch.Tensor, normals: torch.Tensor | None = None) -> torch.Tensor:
        out = self.conv(x).add_(self._offset(x.shape[2], x.shape[3]))
        if normals is None:
            return out
        padded = F.pad(normals, (1, 1, 1, 1), mode="replicate")
        out += F.conv2d(padded, self.normals_weight)
        out[:, :, 0, :] -= F.conv1d(padded[:, :, 1, :], self.first_row)
        out[:, :, :, 0] -= F.conv1d(padded[:, :, :, 1], self.first_col)
        out[:, :, 0, 0] += normals[:, :, 0, 0] @ self.corner.T
        return out


def conv_bn(c_in: int, c_out: int, stride: int = 1, kernel: int = 3) -> nn.Sequential:
    """Convolution (no bias) + BatchNorm + ReLU, 'same' padding."""
    return nn.Sequential(
        nn.Conv2d(c_in, c_out, kernel, stride=stride, padding=kernel // 2, bias=False),
        nn.BatchNorm2d(c_out),
        nn.ReLU(inplace=True),
    )


class BasicBlock(nn.Module):
    """ResNet basic block: two 3x3 convs and a (projected, when shapes change) shortcut."""

    def __init__(self, c_in: int, c_out: int, stride: int) -> None:
        super().__init__()
        self.conv1 = conv_bn(c_in, c_out, stride)
        self.conv2 = nn.Sequential(nn.Conv2d(c_out, c_out, 3, padding=1, bias=False), nn.BatchNorm2d(c_out))
        self.shortcut = (
            nn.Identity()
            if stride == 1 and c_in == c_out
            else nn.Sequential(nn.Conv2d(c_in, c_out, 1, stride=stride, bias=False), nn.BatchNorm2d(c_out))
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return F.relu(self.conv2(self.conv1(x)) + self.shortcut(x), inplace=True)


class DenseNet(nn.Module):
    """(B, 3, H, W) float32 RGB in [0, 1] -> (B, D, H/4, W/4) float32 unit features.

    With ``config.normals`` it also takes the (B, 3, H/2, W/2) unit camera-frame normals
    (0 where undefined, unscaled: :func:`~kdil_studio.geometry.normals.normals_from_depth`
    gives them at half the resolution), upsampled to H x W and appended to the normalised
    RGB as :attr:`DenseConfig.in_channels` = 6 input channels. H and W must be multiples of
    32. Input normalisation is part of the network, so training and extraction cannot
    disagree about it.
    """

    def __init__(self, config: DenseConfig = DenseConfig()) -> None:
        super().__init__()
        self.config = config
        c4, c8, c16, c32 = config.widths
        self.normalize = Normalize(config.mean, config.std)
        self.stem = nn.Sequential(conv_bn(config.in_channels, c4 // 2, stride=2), conv_bn(c4 // 2, c4, stride=2))
        stages, c_in = [], c4
        for i, (c_out, n) in enumerate(zip(config.widths, config.blocks)):
            first = BasicBlock(c_in, c_out, stride=1 if i == 0 else 2)
            stages.append(nn.Sequential(first, *[BasicBlock(c_out, c_out, 1) for _ in range(n - 1)]))
            c_in = c_out
        self.stages = nn.ModuleList(stages)
        self.lateral = nn.ModuleList(nn.Conv2d(c, config.head_width, 1) for c in config.widths)
        self.smooth = nn.ModuleList(conv_bn(config.head_width, config.head_width) for _ in config.widths[1:])
        self.project = nn.Conv2d(config.head_width, config.dim, 1)

    def forward(self, x: torch.Tensor, normals: torch.Tensor | None = None) -> torch.Tensor:
        if x.ndim != 4 or x.shape[1] != 3 or x.shape[2] % INPUT_MULTIPLE or x.shape[3] % INPUT_MULTIPLE:
            raise InputError(f"DenseNet input must be (B, 3, H, W) with H, W multiples of 32, got {tuple(x.shape)}")
        half = (x.shape[0], 3, x.shape[2] // 2, x.shape[3] // 2)
        if self.config.normals != (normals is not None) or (normals is not None and normals.shape != half):
            raise InputError(f"this DenseNet takes {'(B, 3, H/2, W/2) normals ' + str(half) if self.config.normals else 'no normals'}"
                             f", got {None if normals is None else tuple(normals.shape)}")
        x = self.stem(self.normalize(x, normals))
        levels = []
        for stage in self.stages:
            x = stage(x)
            levels.append(x)
        top = self.lateral[3](levels[3])
        for i in (2, 1, 0):  # top-down: stride 16, 8, 4
            top = self.smooth[i](top)
            top = F.interpolate(top, scale_factor=2.0, mode="bilinear", align_corners=False)
            top = top + self.lateral[i](levels[i])
        return F.normalize(self.project(top), dim=1, eps=1e-12)


def fused_for_inference(net: DenseNet) -> DenseNet:
    """An eval-mode copy of ``net`` with every BatchNorm folded into its convolution and
    the input normalisation (and the normals' upsampling) folded into the first one
    (:class:`FusedInputConv`).

    Same outputs up to float rounding (~1e-6), about 1/3 less time on CPU.
    """
    fused = copy.deepcopy(net).eval()
    for module in fused.modules():
        if isinstance(module, nn.Sequential) and isinstance(module[0], nn.Conv2d) and len(module) > 1:
            if isinstance(module[1], nn.BatchNorm2d):
                module[0] = fuse_conv_bn_eval(module[0], module[1])
                module[1] = nn.Identity()
    fused.normalize = FusedInputConv(fused.stem[0][0], fused.normalize)
    fused.stem[0][0] = nn.Identity()
    return fused


def sha256_bytes(data: bytes) -> str:
    """``"sha256:<hex>"`` of ``data``."""
    return "sha256:" + hashlib.sha256(data).hexdigest()


def hash_path(weights: Path) -> Path:
    """The file beside ``weights`` that holds its hash: ``<name>.sha256``."""
    return weights.with_name(weights.name + ".sha256")


def save_weights(net: DenseNet, path: Path, training: dict[str, Any]) -> str:
    """Write ``net`` (config, ``training`` config, weights) to ``path`` and its hash beside it.

    Both files are written atomically; ``training`` must hold only JSON-like values.
    Returns the ``"sha256:<hex>"`` of the checkpoint file.
    """
    buffer = io.BytesIO()
    state = {k: v.detach().cpu() for k, v in net.state_dict().items()}
    torch.save({"format": FORMAT, "config": asdict(net.config), "training": training, "state_dict": state}, buffer)
    data = buffer.getvalue()
    digest = sha256_bytes(data)
    path = Path(path)
    atomic_write_bytes(path, data)
    atomic_write_text(hash_path(path), f"{digest.removeprefix('sha256:')}  {path.name}\n")
    return digest


def load_weights(path: Path) -> tuple[DenseNet, dict[str, Any], str]:
    """Load a checkpoint written by :func:`save_weights`, after checking its sha256.

    Returns the network in eval mode, its training config and ``"sha256:<hex>"``.
    Raises NotFoundError when the file or its ``.sha256`` is missing, FormatError when
    the hash does not match or the checkpoint is malformed.
    """
    path = Path(path)
    if not path.is_file():
        raise NotFoundError(f"kdil-dense weights not found at {path}; build them with `{BUILD_COMMAND}`")
    digest_file = hash_path(path)
    if not digest_file.is_file():
        raise NotFoundError(f"hash file {digest_file} is missing beside the weights; re-save them with save_weights")
    data = path.read_bytes()
    digest = sha256_bytes(data)
    recorded = digest_file.read_text().split()
    if not recorded or digest != "sha256:" + recorded[0]:
        raise FormatError(
            f"{path} does not match its hash in {digest_file.name} (corrupt or changed); rebuild with `{BUILD_COMMAND}`"
        )
    try:
        checkpoint = torch.load(io.BytesIO(data), map_location="cpu", weights_only=True)
    except Exception as exc:  # any unpickling failure means the file is not a checkpoint
        raise FormatError(f"{path} is not a kdil-dense checkpoint: {first_line(exc)}") from exc
    if not isinstance(checkpoint, dict) or checkpoint.get("format") != FORMAT:
        raise FormatError(f"{path} is not a {FORMAT} checkpoint (field 'format')")
    net = DenseNet(DenseConfig.from_dict(checkpoint["config"]))
    try:
        net.load_state_dict(checkpoint["state_dict"])
    except RuntimeError as exc:
        raise FormatError(f"{path}: 'state_dict' does not fit its 'config': {first_line(exc)}") from exc
    return net.eval(), checkpoint["training"], digest


class DenseExtractor:
    """:class:`~kdil_studio.features.base.FeatureExtractor` around a :class:`DenseNet`.

    The network runs with BatchNorm folded (:func:`fused_for_inference`) in channels-last
    memory format, which oneDNN convolutions prefer on CPU.

    Images whose sides are not multiples of 32 are resized to the nearest multiples
    (at least 32) first, so the map covers the image uniformly; ``FeatureMap.stride``
    then is (W / w, H / h) instead of exactly 4.
    """

    name = NAME
    stride = OUTPUT_STRIDE

    def __init__(self, net: DenseNet, weights_hash: str, device: str = "cpu") -> None:
        self.device = check_device(device)
        self.net = fused_for_inference(net).to(device, memory_format=torch.channels_last)
        self.dim = net.config.dim
        self.uses_normals = net.config.normals
        self.weights_hash = weights_hash

    def backend(self) -> FeatureBackend:
        """(name, dim, weights_hash) for knowledge templates."""
        return FeatureBackend(self.name, self.dim, self.weights_hash)

    def extract(self, rgb: np.ndarray, normals: np.ndarray | None = None) -> FeatureMap:
        """(H, W, 3) or (B, H, W, 3) uint8 RGB -> (h, w, 32) or (B, h, w, 32) unit features.

        ``normals``: the (h, w, 3) or (B, h, w, 3) float32 camera-frame normals of the same
        view(s) (:func:`kdil_studio.geometry.normals.depth_normals`, half the image's
        resolution; any other is resized), required exactly when :attr:`uses_normals`.
        """
        batch, batched = as_batch(rgb)
        if self.uses_normals != (normals is not None):
            raise InputError("these kdil-dense weights take surface normals: pass normals= (depth_normals of the "
                             "view's depth)" if self.uses_normals else "these kdil-dense weights take RGB only")
        height, width = batch.shape[1:3]
        size = tuple(max(INPUT_MULTIPLE, round(s / INPUT_MULTIPLE) * INPUT_MULTIPLE) for s in (width, height))
        with torch.inference_mode():
            x = image_tensor(batch, size, self.device).contiguous(memory_format=torch.channels_last)
            n = None if normals is None else half_resolution_normals(normals, len(batch), size, self.device)
            features = unit_channels_last(self.net(x, n))
        h, w = features.shape[1:3]
        return FeatureMap(
            features=features if batched else features[0],
            stride=(width / w, height / h),
            image_size=(width, height),
        )


def half_resolution_normals(normals: np.ndarray | torch.Tensor, batch: int, size: tuple[int, int],
                            device: str) -> torch.Tensor:
    """(B, 3, H/2, W/2) float32 on ``device``: the views' normals for a (W, H) = ``size``
    network input, given as (h, w, 3) or (B, h, w, 3) numpy channels last or a (B, 3, h, w)
    tensor at any resolution (:func:`~kdil_studio.geometry.normals.depth_normals` gives half
    the image's: no resizing for sides that are multiples of 32), resized (bilinear) otherwise.

    Raises InputError when they are not normals of ``batch`` views.
    """
    if isinstance(normals, torch.Tensor):
        n = normals.float()
    else:
        a = np.asarray(normals, dtype=np.float32)
        a = a[None] if a.ndim == 3 else a
        n = torch.from_numpy(np.ascontiguousarray(a)).permute(0, 3, 1, 2) if a.ndim == 4 else None
    if n is None or n.ndim != 4 or n.shape[:2] != (batch, 3):
        raise InputError(f"normals must be (h, w, 3) per view for {batch} view(s), got {tuple(np.shape(normals))}")
    n = n.to(device)
    half = (size[1] // 2, size[0] // 2)
    if n.shape[2:] != half:
        n = F.interpolate(n, size=half, mode="bilinear", align_corners=False)
    return n


def load(device: str = "cpu", weights: Path | None = None) -> DenseExtractor:
    """The kdil-dense extractor from ``weights``, or from the package's shipped weights.

    Raises NotFoundError with the build command when the shipped weights are not built.
    """
    if weights is None:
        if not SHIPPED_WEIGHTS.is_file():
            raise NotFoundError(
                f"kdil-dense weights are not built yet (looked for {SHIPPED_WEIGHTS}); "
                f"build them with `{BUILD_COMMAND}`"
            )
        weights = SHIPPED_WEIGHTS
    net, _, digest = load_weights(weights)
    return DenseExtractor(net, digest, device)
