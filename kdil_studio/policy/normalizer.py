"""Per-dimension min/max normalisation to [-1, 1], fit from data, saved with the model.

Follows the "limits" mode of Diffusion Policy's ``LinearNormalizer`` (Chi et al.): each
dimension is mapped affinely so that the training minimum goes to -1 and the maximum to
+1. A dimension whose range is below ``range_floor`` (constant in the data, e.g. a 6D
rotation component the demonstrations never change) is handled by its role:

- an input (observation) is only shifted, centred on its value, with scale 1, as DP
  does. Scaling it by 2 / range_floor instead turned the 0.001 that closed-loop physics
  adds to such a rotation component into an input of 20, far outside anything trained
  on: a tool policy that failed every rollout, in its own demonstration worlds too,
  succeeded in 2 of 3 of those with that one input unscaled;
- an output (action) is pinned: scaled by 2 / range_floor, so whatever the network
  predicts there unnormalises to within range_floor / 2 of the demonstrated value.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import nn

from kdil_studio.errors import InputError


class Normalizer(nn.Module):
    """Affine per-dimension map ``y = (x - offset) * scale`` with ``[min, max] -> [-1, 1]``.

    Buffers ``scale`` (D,) and ``offset`` (D,) float32 live in the module's state_dict,
    so a policy that owns normalizers saves and loads them with its weights.
    """

    def __init__(self, dim: int) -> None:
        super().__init__()
        self.register_buffer("scale", torch.ones(dim))
        self.register_buffer("offset", torch.zeros(dim))
        self.register_buffer("fitted", torch.zeros((), dtype=torch.bool))

    @property
    def dim(self) -> int:
        return int(self.scale.shape[0])

    @torch.no_grad()
    def fit(self, data: np.ndarray | torch.Tensor, range_floor: float = 1e-4, pin_constants: bool = False
            ) -> Normalizer:
        """Fit from samples ``data`` (..., D); returns self.

        A dimension with ``max - min < range_floor`` is centred on the mean of its min
        and max and keeps scale 1 (inputs: it maps to ~0 and a deviation passes through
        unamplified), or with ``pin_constants`` gets scale 2 / range_floor (outputs: see
        the module docstring).
        """
        x = torch.as_tensor(np.asarray(data, dtype=np.float32)).reshape(-1, self.dim)
        if x.shape[0] == 0:
            raise InputError("cannot fit a normalizer on zero samples")
        if not torch.isfinite(x).all():
            raise InputError("normalizer data contains NaN or inf")
        lo, hi = x.min(0).values, x.max(0).values
        spread = hi - lo
        scale = 2.0 / spread.clamp_min(range_floor)
        self.scale.copy_(scale if pin_constants else torch.where(spread < range_floor, 1.0, scale))
        self.offset.copy_((hi + lo) / 2.0)
        self.fitted.fill_(True)
        return self

    def normalize(self, x: torch.Tensor) -> torch.Tensor:
        """(..., D) raw -> (..., D) normalised."""
        return (x - self.offset) * self.scale

    def unnormalize(self, y: torch.Tensor) -> torch.Tensor:
        """(..., D) normalised -> (..., D) raw."""
        return y / self.scale + self.offset
