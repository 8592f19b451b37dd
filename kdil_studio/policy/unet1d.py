"""Conditional 1D temporal U-Net for action-trajectory denoising.

The architecture follows the description in Diffusion Policy (Chi et al., "Diffusion
Policy: Visuomotor Policy Learning via Action Diffusion", Sec. III-B and the CNN-based
backbone of their code): a 1D convolutional U-Net over the time axis of the action
trajectory; the diffusion step (sinusoidal embedding + MLP) concatenated with a global
observation vector conditions every residual block through FiLM (a per-channel scale
and bias). Written from that description for this repository.

Shapes: trajectories are (B, T, A) (batch, time, action dim); T must be divisible by
``2 ** (len(down_dims) - 1)`` for the skip connections to line up exactly.
"""

from __future__ import annotations

import math

import torch
from torch import nn


class SinusoidalStepEmbedding(nn.Module):
    """(B,) diffusion steps -> (B, dim) sin/cos features at geometric frequencies."""

    def __init__(self, dim: int) -> None:
        super().__init__()
        if dim % 2:
            raise ValueError("embedding dim must be even")
        half = dim // 2
        freqs = torch.exp(-math.log(10000.0) * torch.arange(half, dtype=torch.float32) / max(half - 1, 1))
        self.register_buffer("freqs", freqs, persistent=False)

    def forward(self, t: torch.Tensor) -> torch.Tensor:
        arg = t.to(torch.float32)[:, None] * self.freqs[None, :]
        return torch.cat([arg.sin(), arg.cos()], dim=-1)


class ConvNormMish(nn.Sequential):
    """Conv1d (same padding) -> GroupNorm -> Mish, (B, C_in, T) -> (B, C_out, T)."""

    def __init__(self, c_in: int, c_out: int, kernel_size: int, n_groups: int) -> None:
        super().__init__(
            nn.Conv1d(c_in, c_out, kernel_size, padding=kernel_size // 2),
            nn.GroupNorm(n_groups, c_out),
            nn.Mish(),
        )


class FiLMResidualBlock(nn.Module):
    """Two conv blocks; the conditioning vector scales and shifts the first one's output.

    :meth:`modulation` maps the conditioning (N, cond_dim) to the FiLM scale and bias;
    :meth:`forward` applies them: ``x`` (B, C_in, T), scale and bias (B, C_out, 1) ->
    (B, C_out, T).
    """

    def __init__(self, c_in: int, c_out: int, cond_dim: int, kernel_size: int, n_groups: int) -> None:
        super().__init__()
        self.c_out = c_out
        self.conv1 = ConvNormMish(c_in, c_out, kernel_size, n_groups)
        self.conv2 = ConvNormMish(c_out, c_out, kernel_size, n_groups)
        self.film = nn.Sequential(nn.Mish(), nn.Linear(cond_dim, 2 * c_out))
        self.skip = nn.Conv1d(c_in, c_out, 1) if c_in != c_out else nn.Identity()

    def modulation(self, cond: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """FiLM (scale, bias), each (N, C_out, 1), of conditioning vectors (N, cond_dim)."""
        scale, bias = self.film(cond).unsqueeze(-1).chunk(2, dim=1)
        return scale, bias

    def forward(self, x: torch.Tensor, scale: torch.Tensor, bias: torch.Tensor) -> torch.Tensor:
        h = scale * self.conv1(x) + bias
        return self.conv2(h) + self.skip(x)


class ConditionalUnet1D(nn.Module):
    """Noise predictor eps(x_k, k, obs) for trajectories ``x_k`` (B, T, A).

    Args:
        action_dim: A, channels of the trajectory.
        global_cond_dim: size of the observation vector fed to every block by FiLM.
        down_dims: channels per U-Net level (first level keeps T, each next halves it).
        kernel_size: temporal kernel of every conv block.
        n_groups: GroupNorm groups.
        step_embed_dim: size of the diffusion step embedding.
    """

    def __init__(self, action_dim: int, global_cond_dim: int, down_dims=(256, 512),
                 kernel_size: int = 5, n_groups: int = 8, step_embed_dim: int = 256) -> None:
        super().__init__()
        dims = [action_dim, *down_dims]
        self.n_levels = len(down_dims)
        self.step_encoder = nn.Sequential(
            SinusoidalStepEmbedding(step_embed_dim),
            nn.Linear(step_embed_dim, 4 * step_embed_dim),
            nn.Mish(),
            nn.Linear(4 * step_embed_dim, step_embed_dim),
        )
        cond_dim = step_embed_dim + global_cond_dim

        def block(ci: int, co: int) -> FiLMResidualBlock:
            return FiLMResidualBlock(ci, co, cond_dim, kernel_size, n_groups)

        self.down = nn.ModuleList()
        for level, (ci, co) in enumerate(zip(dims[:-1], dims[1:])):
            last = level == self.n_levels - 1
            self.down.append(nn.ModuleList([
                block(ci, co), block(co, co),
                nn.Conv1d(co, co, 3, stride=2, padding=1) if not last else nn.Identity(),
            ]))
        bottom = dims[-1]
        self.mid = nn.ModuleList([block(bottom, bottom), block(bottom, bottom)])
        self.up = nn.ModuleList()
        # Up path: level l (n-1 .. 1) concatenates its own skip (same resolution as x),
        # maps 2*co -> ci and upsamples to level l-1's length. As in Diffusion Policy's
        # network, the first level's skip is not used (the head follows the last upsample).
        pairs = list(zip(dims[1:-1], dims[2:]))  # (ci, co) of levels 1..n-1
        for ci, co in reversed(pairs):
            self.up.append(nn.ModuleList([
                block(2 * co, ci), block(ci, ci),
                nn.ConvTranspose1d(ci, ci, 4, stride=2, padding=1),
            ]))
        first = dims[1]
        self.head = nn.Sequential(ConvNormMish(first, first, kernel_size, n_groups), nn.Conv1d(first, action_dim, 1))

    def forward(self, sample: torch.Tensor, timestep: torch.Tensor | int, global_cond: torch.Tensor) -> torch.Tensor:
        """``sample`` (B, T, A), ``timestep`` (B,) or scalar, ``global_cond`` (B, G) -> (B, T, A)."""
        B = sample.shape[0]
        if not torch.is_tensor(timestep):
            timestep = torch.tensor([timestep], device=sample.device)
        timestep = timestep.reshape(-1).to(sample.device).expand(B)
        return self.denoise(sample, self.modulations(timestep, global_cond))

    def modulations(self, timestep: torch.Tensor, global_cond: torch.Tensor) -> list[tuple[torch.Tensor, torch.Tensor]]:
        """FiLM (scale, bias) of every residual block, in :meth:`denoise` order, each (N, C, 1),
        for steps ``timestep`` (N,) paired with observations ``global_cond`` (N, G).

        A sampler can compute those of all its denoising steps in one batch: the
        modulation depends on the step and the observation only, not on the sample.
        """
        cond = torch.cat([self.step_encoder(timestep), global_cond], dim=-1)
        return [block.modulation(cond) for block in self._blocks()]

    def denoise(self, sample: torch.Tensor, mods: list[tuple[torch.Tensor, torch.Tensor]]) -> torch.Tensor:
        """The noise prediction (B, T, A) of ``sample`` (B, T, A) under :meth:`modulations` (B rows each)."""
        mod = iter(mods)
        x = sample.transpose(1, 2)
        skips = []
        for b1, b2, down in self.down:
            x = b2(b1(x, *next(mod)), *next(mod))
            skips.append(x)
            x = down(x)
        for b in self.mid:
            x = b(x, *next(mod))
        for b1, b2, up in self.up:
            x = torch.cat([x, skips.pop()], dim=1)
            x = up(b2(b1(x, *next(mod)), *next(mod)))
        return self.head(x).transpose(1, 2)

    def _blocks(self) -> list[FiLMResidualBlock]:
        """The residual blocks in the order :meth:`denoise` applies them."""
        return ([b for b1, b2, _ in self.down for b in (b1, b2)] + list(self.mid)
                + [b for b1, b2, _ in self.up for b in (b1, b2)])
