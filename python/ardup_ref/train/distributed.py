"""Data-parallel training under `torchrun`: N ranks, one global batch per step.

    torchrun --nproc-per-node 2 -m ardup_ref.train idm --data DATA --runs RUNS

Every rank draws the *whole* global batch from the run's one generator (the same seed on every
rank, so the same draws), keeps its contiguous share of the samples, computes its loss on them and
backpropagates; the gradients are then averaged over the ranks with one all-reduce before
clipping and the optimiser step. Each rank's loss is scaled by world * n_rank / n, so the average
of the ranks' gradients is exactly the gradient of the loss over the whole batch for any loss
that is a mean over samples (the IDM's and the diffusion models'; the VAE's foreground-weighted
L1 normalises by its batch's mean weight, which each rank takes over its share). Parameters,
optimiser state, EMA and generator therefore stay identical on every rank, and a run gives the
same results per global batch as one process, up to float summation order.

Why not `DistributedDataParallel`: its reducer synchronises only when the forward pass goes
through the wrapper, and tasks call submodules directly (the VAE's `encode_moments`, `decoder`).
One flat all-reduce of the gradients after `backward` is the same arithmetic for every task.

Rank 0 alone holds the run's lock, writes the log, plots, config.json and checkpoints, and
evaluates and exports at the end; every rank resumes from the same checkpoint. A signal to any
rank stops all of them at the same step (the flag is all-reduced every step).
"""

from __future__ import annotations

import os

import torch
import torch.distributed as dist


class DataParallel:
    """Rank, world size and the few collectives the trainer needs; world 1 without torchrun."""

    def __init__(self, rank: int = 0, world: int = 1):
        self.rank, self.world = rank, world

    @classmethod
    def from_env(cls, device: torch.device | None = None) -> "DataParallel":
        """Joins the process group torchrun describes (WORLD_SIZE > 1), else a single process."""
        world = int(os.environ.get("WORLD_SIZE", "1"))
        if world <= 1:
            return cls()
        if not dist.is_initialized():
            backend = "nccl" if device is not None and device.type == "cuda" else "gloo"
            dist.init_process_group(backend)
        return cls(dist.get_rank(), dist.get_world_size())

    @property
    def is_main(self) -> bool:
        return self.rank == 0

    @property
    def enabled(self) -> bool:
        return self.world > 1

    def shard(self, batch):
        """-> (this rank's share of `batch`, loss weight world * n_rank / n). Every tensor in the
        (nested) batch whose first dimension is the batch size is cut along it."""
        if not self.enabled:
            return batch, 1.0
        n = _batch_size(batch)
        lo, hi = self.rank * n // self.world, (self.rank + 1) * n // self.world
        if hi <= lo:
            raise ValueError(f"a batch of {n} cannot give each of {self.world} ranks a sample; use --batch >= {self.world}")
        return _slice(batch, n, lo, hi), self.world * (hi - lo) / n

    def average_gradients(self, params) -> None:
        """Mean of every parameter's gradient over the ranks (one flat all-reduce)."""
        if not self.enabled:
            return
        grads = [p.grad for p in params if p.grad is not None]
        if not grads:
            return
        flat = torch.cat([g.reshape(-1) for g in grads])
        dist.all_reduce(flat)
        flat /= self.world
        offset = 0
        for g in grads:
            g.copy_(flat[offset : offset + g.numel()].view_as(g))
            offset += g.numel()

    def mean(self, value: float) -> float:
        if not self.enabled:
            return value
        t = torch.tensor([value], dtype=torch.float64)
        dist.all_reduce(t)
        return float(t) / self.world

    def any(self, flag: bool) -> bool:
        if not self.enabled:
            return flag
        t = torch.tensor([1.0 if flag else 0.0])
        dist.all_reduce(t)
        return bool(t > 0)

    def barrier(self) -> None:
        if self.enabled:
            dist.barrier()


def _batch_size(batch) -> int:
    if isinstance(batch, torch.Tensor):
        return int(batch.shape[0])
    for b in batch:
        if isinstance(b, (torch.Tensor, tuple, list)):
            return _batch_size(b)
    raise ValueError("a batch holds no tensor to shard")


def _slice(batch, n: int, lo: int, hi: int):
    if isinstance(batch, torch.Tensor):
        if batch.dim() == 0 or batch.shape[0] != n:
            raise ValueError(f"batch tensor of shape {list(batch.shape)}: expected the batch size {n} first")
        return batch[lo:hi]
    if isinstance(batch, (tuple, list)):
        return type(batch)(_slice(b, n, lo, hi) for b in batch)
    return batch
