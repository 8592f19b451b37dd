"""Keypoint diffusion policy: observation -> 20-step action chunk by DDIM denoising.

Observation ([paper] "Policy"): o = [keypoints (K x 3, base frame, first frame; those of
yaw-symmetric objects in a canonical yaw, :mod:`kdil_studio.policy.symmetry`), robot
state (10), progress (1)], flattened and normalised to [-1, 1] with a normalizer fit on
the training data; it conditions the :class:`ConditionalUnet1D` globally by FiLM
([DP] Chi et al., "global conditioning"). The network predicts the noise added to a
normalised action chunk (epsilon prediction, MSE loss); at inference diffusers'
``DDIMScheduler`` denoises Gaussian noise in ``num_inference_steps`` steps.
"""

from __future__ import annotations

import numpy as np
import torch
from diffusers import DDIMScheduler
from torch import nn
from torch.nn import functional as F

from kdil_studio.errors import InputError
from kdil_studio.policy.config import STATE_DIM, PolicyConfig
from kdil_studio.policy.normalizer import Normalizer
from kdil_studio.policy.symmetry import canonical_yaw
from kdil_studio.policy.unet1d import ConditionalUnet1D


def make_scheduler(config: PolicyConfig) -> DDIMScheduler:
    """DDIM scheduler of ``config`` ([DP] settings: set_alpha_to_one, steps_offset 0)."""
    return DDIMScheduler(
        num_train_timesteps=config.num_train_timesteps,
        beta_schedule=config.beta_schedule,
        clip_sample=config.clip_sample,
        set_alpha_to_one=True,
        steps_offset=0,
        prediction_type=config.prediction_type,
    )


class KeypointDiffusionPolicy(nn.Module):
    """U-Net noise predictor + observation/action normalizers (all in ``state_dict``).

    Args:
        config: the policy config; ``config.n_keypoints`` must be set (K >= 1).
    """

    def __init__(self, config: PolicyConfig) -> None:
        super().__init__()
        if config.n_keypoints < 1:
            raise InputError("config.n_keypoints must be set to the number of keypoints K")
        self.config = config
        self.obs_normalizer = Normalizer(config.obs_dim)
        self.action_normalizer = Normalizer(STATE_DIM)
        self.net = ConditionalUnet1D(STATE_DIM, config.obs_dim, config.down_dims, config.kernel_size,
                                     config.n_groups, config.step_embed_dim)
        self.train_scheduler = make_scheduler(config)
        self.infer_scheduler = make_scheduler(config)
        self.infer_scheduler.set_timesteps(config.num_inference_steps)
        self.infer_steps = [int(k) for k in self.infer_scheduler.timesteps]  # Python ints, fixed

    # ------------------------------------------------------------------ observation
    def obs_vector(self, keypoints: torch.Tensor, state: torch.Tensor, progress: torch.Tensor) -> torch.Tensor:
        """Raw observation: keypoints (B, K, 3), state (B, 10), progress (B,) -> (B, 3K + 11);
        the groups of ``config.yaw_symmetric`` in their canonical yaw."""
        keypoints = canonical_yaw(keypoints, self.config.yaw_symmetric)
        return torch.cat([keypoints.flatten(1), state, progress.reshape(-1, 1)], dim=1)

    def encode_obs(self, keypoints: torch.Tensor, state: torch.Tensor, progress: torch.Tensor) -> torch.Tensor:
        """Normalised global conditioning (B, 3K + 11)."""
        return self.obs_normalizer.normalize(self.obs_vector(keypoints, state, progress))

    # ------------------------------------------------------------------ training
    def compute_loss(self, batch: dict[str, torch.Tensor], generator: torch.Generator | None = None,
                     rows: slice | None = None) -> torch.Tensor:
        """Noise-prediction MSE on a batch: keypoints (B, K, 3), state (B, 10), progress (B,),
        actions (B, H, 10) (raw units). ``generator`` draws the noise and diffusion steps.

        ``rows`` (data-parallel training, :mod:`kdil_studio.policy.distributed`): the loss of
        those rows only, with the noise and steps drawn for the whole batch, so that equal
        shares' losses average to the whole batch's."""
        x0 = self.action_normalizer.normalize(batch["actions"])
        B = x0.shape[0]
        noise = torch.randn(x0.shape, generator=generator, dtype=x0.dtype, device=x0.device)
        k = torch.randint(0, self.config.num_train_timesteps, (B,), generator=generator, device=x0.device)
        if rows is not None:
            batch = {key: v[rows] for key, v in batch.items()}
            x0, noise, k = x0[rows], noise[rows], k[rows]
        cond = self.encode_obs(batch["keypoints"], batch["state"], batch["progress"])
        xk = self.train_scheduler.add_noise(x0, noise, k)
        return F.mse_loss(self.net(xk, k, cond), noise)

    # ------------------------------------------------------------------ inference
    def denoise_chunk(self, obs: torch.Tensor, noise: torch.Tensor) -> torch.Tensor:
        """DDIM sampling from given noise: raw observations (B, 3K + 11) (:meth:`obs_vector`)
        and initial noise (B, H, 10) -> actions (B, H, 10) raw. Deterministic.

        The FiLM modulations of all denoising steps are computed in one batch before the
        loop (they do not depend on the sample); the loop runs only the convolutions. The
        steps (``infer_steps``) are Python ints, so that :mod:`kdil_studio.policy.onnx_chunk`
        can trace the whole loop into one graph.
        """
        cond = self.obs_normalizer.normalize(obs)
        B = cond.shape[0]
        sched = self.infer_scheduler
        mods = self.net.modulations(sched.timesteps.to(cond.device).repeat_interleave(B),
                                    cond.repeat(len(self.infer_steps), 1))
        x = noise
        for i, k in enumerate(self.infer_steps):
            rows = slice(i * B, (i + 1) * B)
            eps = self.net.denoise(x, [(scale[rows], bias[rows]) for scale, bias in mods])
            x = sched.step(eps, k, x).prev_sample
        return self.action_normalizer.unnormalize(x)

    @torch.inference_mode()
    def predict_action_batch(self, keypoints: torch.Tensor, state: torch.Tensor, progress: torch.Tensor,
                             generator: torch.Generator | None = None) -> torch.Tensor:
        """DDIM sampling: keypoints (B, K, 3), state (B, 10), progress (B,) -> actions (B, H, 10) raw;
        ``generator`` draws the initial noise."""
        obs = self.obs_vector(keypoints, state, progress)
        noise = torch.randn((obs.shape[0], self.config.horizon, STATE_DIM), generator=generator,
                            dtype=obs.dtype, device=obs.device)
        return self.denoise_chunk(obs, noise)

    @torch.inference_mode()
    def chunk_inputs(self, keypoints: np.ndarray, state: np.ndarray, progress: float,
                     seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
        """The raw observation (1, 3K + 11) and the initial noise (1, H, 10) of one action chunk
        from keypoints (K, 3), state (10,), progress; ``seed`` seeds the noise."""
        kp = np.asarray(keypoints, dtype=np.float32)
        st = np.asarray(state, dtype=np.float32)
        if kp.shape != (self.config.n_keypoints, 3):
            raise InputError(f"keypoints must be ({self.config.n_keypoints}, 3), got {kp.shape}")
        if st.shape != (STATE_DIM,):
            raise InputError(f"state must be ({STATE_DIM},), got {st.shape}")
        obs = self.obs_vector(torch.from_numpy(kp)[None], torch.from_numpy(st)[None], torch.tensor([float(progress)]))
        g = torch.Generator().manual_seed(int(seed))
        return obs, torch.randn((1, self.config.horizon, STATE_DIM), generator=g)

    @torch.inference_mode()
    def predict_action(self, keypoints: np.ndarray, state: np.ndarray, progress: float, seed: int = 0) -> np.ndarray:
        """One action chunk (horizon, 10) float32 from keypoints (K, 3), state (10,), progress.

        ``seed`` seeds the initial noise (same inputs + seed -> same chunk).
        """
        obs, noise = self.chunk_inputs(keypoints, state, progress, seed)
        was_training = self.training
        self.eval()
        out = self.denoise_chunk(obs, noise)
        self.train(was_training)
        return out[0].numpy().astype(np.float32)
