"""Distributed training: this process's place in a ``torchrun`` job (or a job of one).

Under ``torchrun`` (``WORLD_SIZE`` > 1) each process joins a process group (gloo on CPU, nccl
on CUDA); ``Dist`` says which rank it is, on which device, and whether it owns the group.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from datetime import timedelta

import torch
import torch.distributed as dist

from speechact.errors import InputError

PROCESS_GROUP_TIMEOUT = timedelta(minutes=30)


@dataclass(frozen=True)
class Dist:
    """This process's place in the (possibly one-process) training job."""

    rank: int
    world: int
    device: torch.device
    owns_group: bool  # this call initialised the process group (and destroys it)

    @property
    def enabled(self) -> bool:
        """True when more than one process trains (DDP)."""
        return self.world > 1

    @property
    def main(self) -> bool:
        """True on rank 0, the process that shows progress, validates and writes checkpoints."""
        return self.rank == 0

    def barrier(self) -> None:
        """Wait for every rank (no-op for a single process)."""
        if self.enabled:
            dist.barrier()


def setup_distributed(device: str) -> Dist:
    """Join the ``torchrun`` process group when ``WORLD_SIZE`` > 1 (or use one already set up)."""
    if device not in ("cpu", "cuda"):
        raise InputError(f"--device must be cpu or cuda, got {device!r}")
    if device == "cuda" and not torch.cuda.is_available():
        raise InputError("--device cuda: no CUDA device is visible to torch")
    owns = False
    if dist.is_available() and not dist.is_initialized() and int(os.environ.get("WORLD_SIZE", "1")) > 1:
        for key in ("RANK", "MASTER_ADDR", "MASTER_PORT"):
            if key not in os.environ:
                raise InputError(f"WORLD_SIZE > 1 but {key} is not set: start with torchrun")
        if device == "cuda":
            torch.cuda.set_device(int(os.environ.get("LOCAL_RANK", "0")))
        dist.init_process_group("nccl" if device == "cuda" else "gloo", timeout=PROCESS_GROUP_TIMEOUT)
        owns = True
    if dist.is_available() and dist.is_initialized():
        rank, world = dist.get_rank(), dist.get_world_size()
    else:
        rank, world = 0, 1
    if device == "cuda":
        dev = torch.device(
            "cuda", int(os.environ.get("LOCAL_RANK", "0")) if world > 1 else torch.cuda.current_device()
        )
    else:
        dev = torch.device("cpu")
    return Dist(rank, world, dev, owns)
