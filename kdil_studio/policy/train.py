"""Training loop with atomic, exactly-resumable checkpoints.

``train(episodes, config, steps, seed, run_dir)`` writes

- ``run_dir/config.json``: the :class:`PolicyConfig` (with ``n_keypoints`` set from data)
  plus the run's ``steps`` and ``seed``;
- ``run_dir/metrics.jsonl``: one line ``{"step", "loss", "lr", "elapsed_s"}`` every
  ``log_every`` steps; at checkpoint steps it also holds the first-chunk error on the
  demonstrations (:func:`kdil_studio.policy.fitcheck.first_chunk_error`, of the EMA
  weights when EMA is on): ``t0_pos_mm``, ``t0_rot_deg``, ``t0_rot_deg_max``, and with
  held-out episodes their offline evaluation (:mod:`kdil_studio.policy.evaluate`);
- ``run_dir/checkpoints/latest.pt``: every ``checkpoint_every`` steps and at the end,
  written atomically (:func:`kdil_studio.policy.checkpoint.write_checkpoint`). It holds the model (with both normalizers), the EMA weights, optimizer, LR scheduler,
  the step, the RNG states (torch generator of the diffusion noise, torch global,
  numpy generator of batches/augmentation, python ``random``) and ``mean_length``.

``resume=True`` continues from ``latest.pt``: the loss sequence equals an uninterrupted
run with the same seed (same batches, same noise, same optimizer state), on the same
machine and thread count.

Batches are drawn uniformly with replacement from all (episode, t) windows rather than
by epochs, so the position in the data is just the numpy generator's state.

Under ``torchrun --nproc_per_node N`` the run is data-parallel
(:mod:`kdil_studio.policy.distributed`): ``batch_size`` is the global batch, each process
computes its share, the losses follow the single-process run of the same seed, and only
rank 0 writes the files above.
"""

from __future__ import annotations

import copy
import json
import random
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from diffusers.optimization import get_cosine_schedule_with_warmup

from kdil_studio.errors import InputError, NotFoundError
from kdil_studio.io import atomic_write_json
from kdil_studio.policy.augment import augment_batch
from kdil_studio.policy.checkpoint import CHECKPOINT_FORMAT, CHECKPOINT_VERSION, read_checkpoint, write_checkpoint
from kdil_studio.policy.config import PolicyConfig
from kdil_studio.policy.dataset import PolicyEpisode, WindowSampler
from kdil_studio.policy.distributed import start as start_data_parallel
from kdil_studio.policy.diffusion import KeypointDiffusionPolicy
from kdil_studio.policy.evaluate import heldout_error
from kdil_studio.policy.fitcheck import first_chunk_error

NORMALIZER_AUG_SAMPLES = 4096
"""Augmented windows added to the data the normalizers are fit on, so that augmented
keypoints and actions stay inside [-1, 1] (``clip_sample`` clips there at inference)."""


@dataclass
class TrainResult:
    """What a :func:`train` call did."""

    run_dir: Path
    step: int
    """Steps completed in total (including those before a resume)."""
    losses: list[float] = field(default_factory=list)
    """Loss of every step run by this call, in order."""
    checkpoint: Path | None = None
    """The latest checkpoint written."""


class _EMA:
    """Exponential moving average of a module's parameters; decay warms up as
    ``min(decay, (1 + n) / (10 + n))`` after n updates (buffers are copied)."""

    def __init__(self, model: torch.nn.Module, decay: float) -> None:
        self.model = copy.deepcopy(model).eval().requires_grad_(False)
        self.decay = decay
        self.n = 0

    @torch.no_grad()
    def update(self, model: torch.nn.Module) -> None:
        d = min(self.decay, (1 + self.n) / (10 + self.n))
        for pe, p in zip(self.model.parameters(), model.parameters()):
            pe.mul_(d).add_(p.detach(), alpha=1 - d)
        for be, b in zip(self.model.buffers(), model.buffers()):
            be.copy_(b)
        self.n += 1


def _to_torch(batch: dict[str, np.ndarray], device: torch.device) -> dict[str, torch.Tensor]:
    return {k: torch.from_numpy(np.ascontiguousarray(v, dtype=np.float32)).to(device) for k, v in batch.items()}


def resolve_device(device: str) -> torch.device:
    """``"cpu"`` or ``"cuda"`` / ``"cuda:N"`` as a torch device; CUDA must be visible to torch."""
    if device != "cpu" and not device.startswith("cuda"):
        raise InputError(f"--device must be cpu or cuda, got {device!r}")
    if device.startswith("cuda") and not torch.cuda.is_available():
        raise InputError(f"--device {device}: torch sees no CUDA device (torch.cuda.is_available() is False)")
    return torch.device(device)


def fit_normalizers(policy: KeypointDiffusionPolicy, sampler: WindowSampler, config: PolicyConfig,
                    seed: int) -> None:
    """Fit obs and action normalizers on every window, plus augmented ones when augmenting."""
    all_w = sampler.gather(np.arange(len(sampler)))
    kps, sts, prs, acs = [all_w["keypoints"]], [all_w["state"]], [all_w["progress"]], [all_w["actions"]]
    if config.augment:
        rng = np.random.default_rng([seed, 1])
        b = sampler.sample(rng, NORMALIZER_AUG_SAMPLES)
        kp, st, ac = augment_batch(rng, b["keypoints"], b["state"], b["actions"], config.aug_translation,
                                   config.aug_rotation_deg, config.aug_pivot)
        kps.append(kp), sts.append(st), prs.append(b["progress"]), acs.append(ac)
    obs = policy.obs_vector(torch.from_numpy(np.concatenate(kps)), torch.from_numpy(np.concatenate(sts)),
                            torch.from_numpy(np.concatenate(prs)))
    policy.obs_normalizer.fit(obs)
    policy.action_normalizer.fit(np.concatenate(acs).reshape(-1, acs[0].shape[-1]), pin_constants=True)


def _truncate_metrics(path: Path, step: int) -> None:
    if not path.exists():
        return
    keep = [ln for ln in path.read_text().splitlines() if ln.strip() and json.loads(ln)["step"] <= step]
    path.write_text("".join(ln + "\n" for ln in keep))


def train(episodes: list[PolicyEpisode], config: PolicyConfig, steps: int, seed: int, run_dir: str | Path,
          resume: bool = False, progress: Callable[[int, float], None] | None = None,
          stop_after: int | None = None, keypoint_names: list[str] | None = None,
          device: str = "cpu", eval_episodes: list[PolicyEpisode] | None = None) -> TrainResult:
    """Train a :class:`KeypointDiffusionPolicy` for ``steps`` optimizer steps.

    Args:
        episodes: demonstrations (first-frame keypoints, states, actions).
        config: policy config (``n_keypoints`` is set from the data).
        steps: total optimizer steps of the run (the cosine schedule spans them).
        seed: seeds model init, batches, augmentation and diffusion noise.
        run_dir: output folder (see module docstring).
        resume: continue from ``run_dir/checkpoints/latest.pt`` (config and seed must match);
            a run stopped before its first checkpoint starts again from step 0.
        progress: ``progress(step, loss)`` after every step (may raise to interrupt; the
            checkpoint of that step, if due, is already written).
        stop_after: stop (with a checkpoint) once this many total steps are done, as an
            interruption would; the schedule still spans ``steps``.
        keypoint_names: names of the K keypoints, stored in the checkpoint.
        device: "cpu" or "cuda". Batches are drawn and augmented on the CPU (numpy) and
            moved there; the diffusion noise comes from a generator on that device, so a
            run resumes exactly on the device it started on (CPU and CUDA runs of one
            seed draw different noise). Under torchrun each rank trains on ``cuda:LOCAL_RANK``.
        eval_episodes: held-out demonstrations; at every checkpoint their offline evaluation
            (:func:`kdil_studio.policy.evaluate.heldout_error`, of the EMA weights when EMA
            is on) joins the metrics row and is written to ``checkpoints/eval.json``.
    """
    dp, dev = start_data_parallel(resolve_device(device))
    main = dp is None or dp.main
    if steps < 1:
        raise InputError(f"steps must be >= 1, got {steps}")
    if dp is not None and config.batch_size % dp.world:
        raise InputError(f"batch size {config.batch_size} does not split over {dp.world} processes; "
                         "give a multiple of --nproc_per_node")
    run_dir = Path(run_dir)
    sampler = WindowSampler(episodes, config.horizon)
    config = config.replace(n_keypoints=sampler.n_keypoints)
    run_info = {"config": config.to_dict(), "steps": int(steps), "seed": int(seed),
                "mean_length": sampler.mean_length, "keypoint_names": keypoint_names}
    cfg_path = run_dir / "config.json"
    ckpt_path = run_dir / "checkpoints" / "latest.pt"
    metrics_path = run_dir / "metrics.jsonl"
    if resume:
        if not cfg_path.exists():
            raise NotFoundError(f"cannot resume: {cfg_path} does not exist")
        saved = json.loads(cfg_path.read_text())
        for key in ("config", "steps", "seed"):
            if saved.get(key) != json.loads(json.dumps(run_info[key])):
                raise InputError(f"cannot resume {run_dir}: '{key}' differs from the saved run")
    else:
        if ckpt_path.exists():
            raise InputError(f"{run_dir} already holds a run; pass resume=True or pick another run_dir")
        if main:
            atomic_write_json(cfg_path, run_info)
            metrics_path.unlink(missing_ok=True)

    torch.manual_seed(seed)
    policy = KeypointDiffusionPolicy(config)
    fit_normalizers(policy, sampler, config, seed)
    policy.to(dev).train()
    loss_fn = policy.compute_loss if dp is None else torch.nn.parallel.DistributedDataParallel(
        _Loss(policy), device_ids=[dev.index] if dev.type == "cuda" else None)
    rows = None if dp is None else dp.rows(config.batch_size)
    opt = torch.optim.AdamW(policy.net.parameters(), lr=config.lr, betas=config.betas,
                            weight_decay=config.weight_decay)
    sched = get_cosine_schedule_with_warmup(opt, config.warmup_steps, steps)
    ema = _EMA(policy, config.ema_decay) if config.use_ema else None
    rng = np.random.default_rng(seed)
    gen = torch.Generator(device=dev).manual_seed(seed)
    random.seed(seed)
    step = 0

    if resume and not ckpt_path.exists():  # stopped before its first checkpoint: start again from step 0
        if main:
            _truncate_metrics(metrics_path, 0)
    elif resume:
        ckpt = read_checkpoint(ckpt_path)
        policy.load_state_dict(ckpt["model"])
        opt.load_state_dict(ckpt["optimizer"])
        sched.load_state_dict(ckpt["lr_scheduler"])
        if ema is not None:
            ema.model.load_state_dict(ckpt["ema"])
            ema.n = int(ckpt["ema_updates"])
        rng.bit_generator.state = ckpt["rng"]["numpy"]
        gen.set_state(ckpt["rng"]["torch_generator"])
        torch.set_rng_state(ckpt["rng"]["torch_global"])
        random.setstate(_to_tuple(ckpt["rng"]["python"]))
        step = int(ckpt["step"])
        if main:
            _truncate_metrics(metrics_path, step)

    def save() -> Path:
        ckpt = {
            "format": CHECKPOINT_FORMAT, "version": CHECKPOINT_VERSION, "step": step,
            "config": config.to_dict(), "mean_length": sampler.mean_length,
            "keypoint_names": keypoint_names,
            "model": policy.state_dict(), "optimizer": opt.state_dict(), "lr_scheduler": sched.state_dict(),
            "ema": ema.model.state_dict() if ema is not None else None,
            "ema_updates": ema.n if ema is not None else 0,
            "rng": {"numpy": rng.bit_generator.state, "torch_generator": gen.get_state(),
                    "torch_global": torch.get_rng_state(), "python": random.getstate()},
        }
        write_checkpoint(ckpt_path, ckpt)
        return ckpt_path

    result = TrainResult(run_dir=run_dir, step=step, checkpoint=ckpt_path if resume else None)
    end = steps if stop_after is None else min(steps, int(stop_after))
    t0 = time.perf_counter()
    while step < end:
        b = sampler.sample(rng, config.batch_size)
        if config.augment:
            b["keypoints"], b["state"], b["actions"] = augment_batch(
                rng, b["keypoints"], b["state"], b["actions"], config.aug_translation,
                config.aug_rotation_deg, config.aug_pivot)
        loss = loss_fn(_to_torch(b, dev), generator=gen, rows=rows)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        if config.grad_clip is not None:
            torch.nn.utils.clip_grad_norm_(policy.net.parameters(), config.grad_clip)
        lr = opt.param_groups[0]["lr"]
        opt.step()
        sched.step()
        if ema is not None:
            ema.update(policy)
        step += 1
        value = float(loss.detach()) if dp is None else dp.mean(loss)
        result.losses.append(value)
        checkpoint_due = step % config.checkpoint_every == 0 or step == end
        if main and (checkpoint_due or step % config.log_every == 0):
            row = {"step": step, "loss": value, "lr": lr, "elapsed_s": round(time.perf_counter() - t0, 3)}
            if checkpoint_due:
                model = ema.model if ema is not None else policy
                row.update(first_chunk_error(model, sampler))
                if eval_episodes:
                    held = heldout_error(model, eval_episodes)
                    row.update(held)
                    atomic_write_json(run_dir / "checkpoints" / "eval.json",
                                      {"step": step, "episodes": len(eval_episodes), **held})
            with metrics_path.open("a") as f:
                f.write(json.dumps(row) + "\n")
        if checkpoint_due:
            result.checkpoint = save() if main else ckpt_path
        result.step = step
        if progress is not None:
            progress(step, value)
    return result


class _Loss(torch.nn.Module):
    """The policy's training loss as a module's forward, for DistributedDataParallel to wrap
    (the policy itself stays unwrapped: its checkpoints keep their keys)."""

    def __init__(self, policy: KeypointDiffusionPolicy) -> None:
        super().__init__()
        self.policy = policy

    def forward(self, batch: dict[str, torch.Tensor], generator: torch.Generator | None = None,
                rows: slice | None = None) -> torch.Tensor:
        return self.policy.compute_loss(batch, generator=generator, rows=rows)


def _to_tuple(x):
    """python ``random`` state comes back from torch.load with lists where tuples were."""
    if isinstance(x, list):
        return tuple(_to_tuple(v) for v in x)
    return x
