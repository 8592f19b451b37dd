"""Data-parallel training over several processes (``torchrun --nproc_per_node N``): one process
per GPU (or per CPU share with the gloo backend), each computing the loss of its share of
the same global batch.

Every process draws the whole global batch, its augmentation and its diffusion noise from
the same seeded generators (:func:`kdil_studio.policy.train.train`), then computes the loss
on its contiguous rows only (:meth:`DataParallel.rows`);
:class:`torch.nn.parallel.DistributedDataParallel` averages the gradients, which over equal
shares is the gradient of the global batch's mean loss. So a run on N processes follows the
single-process run of the same seed and ``batch_size`` (the global batch) step for step, up
to the rounding of the gradient all-reduce (about 1e-7 relative per step on CPU). Only rank
0 writes files.
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import torch

from kdil_studio.errors import InputError


@dataclass(frozen=True)
class DataParallel:
    """This process's place in a torchrun job (``RANK``, ``WORLD_SIZE``, ``LOCAL_RANK``)."""

    rank: int
    world: int
    local_rank: int

    @property
    def main(self) -> bool:
        """Rank 0: the one process that writes files and reports progress."""
        return self.rank == 0

    def rows(self, batch_size: int) -> slice:
        """This rank's contiguous rows of a global batch of ``batch_size`` (a multiple of ``world``)."""
        share = batch_size // self.world
        return slice(self.rank * share, (self.rank + 1) * share)

    def barrier(self) -> None:
        """Wait until every rank gets here."""
        torch.distributed.barrier()

    def mean(self, value: torch.Tensor) -> float:
        """The mean over the ranks of a scalar tensor (every rank gets it)."""
        total = value.detach().clone().reshape(1)
        torch.distributed.all_reduce(total)
        return float(total) / self.world


def current() -> DataParallel | None:
    """This process's :class:`DataParallel` when torchrun started it with ``WORLD_SIZE`` > 1, else None."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return None
    return DataParallel(int(os.environ["RANK"]), world, int(os.environ.get("LOCAL_RANK", os.environ["RANK"])))


def start(device: torch.device) -> tuple[DataParallel | None, torch.device]:
    """Join the torchrun job (once per process: gloo on CPU, nccl on CUDA) and return it with the
    device this rank trains on (``cuda:LOCAL_RANK`` on CUDA); ``(None, device)`` outside torchrun."""
    dp = current()
    if dp is None:
        return None, device
    if device.type == "cuda":
        if dp.local_rank >= torch.cuda.device_count():
            raise InputError(f"torchrun started {dp.world} processes per node, torch sees "
                             f"{torch.cuda.device_count()} CUDA devices; use --nproc_per_node <= that")
        device = torch.device("cuda", dp.local_rank)
        torch.cuda.set_device(device)
    if not torch.distributed.is_initialized():
        torch.distributed.init_process_group("nccl" if device.type == "cuda" else "gloo")
    return dp, device
