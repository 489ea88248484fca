"""Data-parallel training over processes (``torchrun``), on CPU cores (gloo) or GPUs (nccl).

``torchrun --nproc_per_node=N -m online3d train CONFIG`` starts N copies of the trainer with
``RANK`` / ``WORLD_SIZE`` / ``LOCAL_WORLD_SIZE`` set. Every rank builds the same model from the
same checkpoint and draws the same step plan from ``(seed, step)``; rank ``r`` runs the items
``r, r + N, ...`` of the step's batch, and after the backward pass the gradients are averaged
over the ranks (one flat all-reduce), so every rank takes the same optimiser step: the
gradient of the mean of the ranks' losses. It differs from one process on the whole batch
only in that each rank's loss is a mean over its own points and that batch-norm statistics in
train mode are per rank (as with DDP without SyncBatchNorm; ``train.sync_bn`` synchronises
them). Only rank 0 writes logs and checkpoints, after the ranks' running statistics are
averaged (:meth:`DistContext.average_norm_statistics`).

Every stage shards this way (stage 0 crops, stage 1 frames, stage 2 clips, the image
pre-training's frames): each item of a step draws from its own generator, so the samples do
not depend on the number of ranks.

On a 2-core CPU two single-threaded ranks (batch 1 each) outrun one process with two threads
on a batch of 2: the sparse layers are too small for a second thread to pay off, a second
process runs a whole clip of its own (``benchmarks/bench_stage2.py``).
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from dataclasses import dataclass
from typing import TypeVar

import numpy as np
import torch
import torch.distributed as dist

from online3d.allocator import tune_allocator
from online3d.config import ExperimentConfig
from online3d.models.norm import SyncRowBatchNorm
from online3d.train.device import check_amp, resolve_device

T = TypeVar("T")


@dataclass(frozen=True)
class DistContext:
    """Where this process stands: ``rank`` of ``world`` processes (1 = not distributed), and
    the device it trains on (collectives run there: gloo on the CPU, nccl on CUDA)."""

    rank: int = 0
    world: int = 1
    local_world: int = 1
    device: torch.device = torch.device("cpu")

    @property
    def active(self) -> bool:
        return self.world > 1

    @property
    def is_main(self) -> bool:
        return self.rank == 0

    def shard(self, items: Sequence[T]) -> list[T]:
        """This rank's share of a step's batch: items ``rank, rank + world, ...``."""
        return list(items)[self.rank :: self.world]

    def step_items(
        self,
        seed: int,
        tag: int,
        step: int,
        num_items: int,
        batch_size: int,
        micro: int = 0,
        accum: int = 1,
    ) -> list[tuple[int, np.random.Generator]]:
        """This process's items of a step's batch (its micro-batch ``micro`` of ``accum``)
        and the generator each draws from.

        The step's ``batch_size`` items (frames, crops or clips) are chosen from
        ``(seed, tag, step)`` (the same on every rank); item ``j`` of the batch draws its
        sampling and augmentation from ``(seed, tag, step, j)``, so it is the same sample
        whichever rank runs it and however many ranks there are. ``tag`` keeps the phases
        apart (1 image pre-training, 2 stage 1, 3 stage 2, 4 stage 0). With gradient
        accumulation the batch is shared by ``world * accum`` slots; micro-batch ``m`` of
        rank ``r`` is slot ``r + world * m`` (items ``j`` with ``j % (world * accum)`` equal
        to the slot), so one process accumulating two micro-batches runs exactly the items of
        two processes.

        Returns:
            ``[(item index, its generator), ...]`` for this rank and micro-batch.
        """
        picks = np.random.default_rng([seed, tag, step]).choice(num_items, batch_size)
        slots = self.world * accum
        slot = self.rank + self.world * micro
        return [
            (int(i), np.random.default_rng([seed, tag, step, j]))
            for j, i in list(enumerate(picks))[slot::slots]
        ]

    def step_clips(
        self, seed: int, step: int, num_clips: int, batch_size: int, micro: int = 0,
        accum: int = 1,
    ) -> list[tuple[int, np.random.Generator]]:  # fmt: skip
        """This process's clips of a stage-2 step (:meth:`step_items` with tag 3)."""
        return self.step_items(seed, 3, step, num_clips, batch_size, micro, accum)

    def check_batch(self, batch_size: int, where: str, accum: int = 1) -> None:
        """Raise unless ``batch_size`` splits evenly over the ranks and their ``accum``
        micro-batches."""
        slots = self.world * max(1, accum)
        if batch_size % slots:
            what = f"{self.world} processes" + (
                f" x {accum} accumulated micro-batches (train.grad_accum)" if accum > 1 else ""
            )
            raise ValueError(
                f"{where}: train.batch_size {batch_size} does not divide over {what}; use a "
                f"multiple of {slots}, another --nproc_per_node or another train.grad_accum"
            )

    def threads(self, requested: int) -> int:
        """Intra-op threads per rank: the requested count shared by the ranks of a node."""
        return max(1, requested // self.local_world)

    def average_gradients(self, params: Sequence[torch.nn.Parameter]) -> None:
        """Replace every gradient by its mean over the ranks (one flat all-reduce)."""
        if not self.active or not params:
            return
        # a parameter unused on this rank takes part in the mean with zeros, unless no rank
        # used it (its gradient stays None, so the optimiser skips it as in one process)
        used = torch.tensor(
            [p.grad is not None for p in params], dtype=torch.int32, device=self.device
        )
        dist.all_reduce(used)
        with_grad = [p for p, u in zip(params, used.tolist(), strict=True) if u > 0]
        for p in with_grad:
            if p.grad is None:
                p.grad = torch.zeros_like(p)
        if not with_grad:
            return
        flat = torch.cat([p.grad.reshape(-1) for p in with_grad])
        dist.all_reduce(flat)
        flat /= self.world
        offset = 0
        for p in with_grad:
            n = p.grad.numel()
            p.grad.copy_(flat[offset : offset + n].view_as(p.grad))
            offset += n

    def mean(self, value: float) -> float:
        """The mean of a number over the ranks (e.g. the logged loss)."""
        if not self.active:
            return value
        t = torch.tensor([value], dtype=torch.float64, device=self.device)
        dist.all_reduce(t)
        return float(t.item()) / self.world

    def barrier(self) -> None:
        if self.active:
            dist.barrier()

    def average_norm_statistics(self, model: torch.nn.Module) -> None:
        """Replace every batch norm's running mean and variance by their mean over the ranks
        (one flat all-reduce; every rank must call it), so that the checkpoint rank 0 writes
        holds the statistics of all ranks' data, not of its own share only. Frozen (eval-mode)
        norms are unchanged by training and stay as they are on every rank."""
        if not self.active:
            return
        stats = [
            buf
            for m in model.modules()
            if isinstance(m, torch.nn.modules.batchnorm._BatchNorm) and m.track_running_stats
            for buf in (m.running_mean, m.running_var)
            if buf is not None
        ]
        if not stats:
            return
        flat = torch.cat([b.detach().reshape(-1).to(self.device, torch.float64) for b in stats])
        dist.all_reduce(flat)
        flat /= self.world
        offset = 0
        for b in stats:
            n = b.numel()
            b.copy_(flat[offset : offset + n].view_as(b).to(b.dtype))
            offset += n


_CONTEXT = DistContext()


def init_distributed(device: str = "cpu") -> DistContext:
    """Join the process group that ``torchrun`` describes in the environment (gloo on the
    CPU, nccl on CUDA) and take this process's device (:func:`resolve_device`: the GPU of
    ``LOCAL_RANK`` for ``cuda``); without ``WORLD_SIZE`` > 1 only the device is set.
    Idempotent."""
    global _CONTEXT
    dev = resolve_device(device)
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        _CONTEXT = DistContext(device=dev)
        return _CONTEXT
    if not dist.is_initialized():
        backend = "nccl" if dev.type == "cuda" else "gloo"
        dist.init_process_group(backend, device_id=dev if dev.type == "cuda" else None)
    _CONTEXT = DistContext(
        rank=dist.get_rank(),
        world=dist.get_world_size(),
        local_world=int(os.environ.get("LOCAL_WORLD_SIZE", str(dist.get_world_size()))),
        device=dev,
    )
    return _CONTEXT


def setup_training(config: ExperimentConfig) -> DistContext:
    """What every trainer does first: take the device (``train.device``), join the process
    group (if any), refuse a batch that does not divide over the processes and their
    micro-batches, set this process's share of ``train.num_threads`` and keep freed memory in
    the process (:func:`online3d.allocator.tune_allocator`)."""
    tc = config.train
    check_amp(tc.amp)
    ctx = init_distributed(tc.device)
    ctx.check_batch(tc.batch_size, config.name, tc.grad_accum)
    if tc.grad_accum < 1:
        raise ValueError(f"{config.name}: train.grad_accum must be at least 1, got {tc.grad_accum}")
    if tc.workers < 0:
        raise ValueError(f"{config.name}: train.workers must be 0 or more, got {tc.workers}")
    torch.set_num_threads(ctx.threads(tc.num_threads))
    tune_allocator()
    return ctx


def prepare_model(model: torch.nn.Module, config: ExperimentConfig) -> torch.nn.Module:
    """The model on this process's device, with ``train.sync_bn`` its batch norms synchronised
    over the ranks (:class:`~online3d.models.norm.SyncRowBatchNorm`, on gloo and nccl alike:
    all ranks' rows together, the one-row fallback kept, every rank calling each norm once per
    use even with no rows). The instance model's mask stage runs once per ROI batch and not at
    all without ROIs, so there only the detector part is synchronised."""
    ctx = context()
    if config.train.sync_bn and ctx.active:
        target = getattr(model, "detector", model)
        converted = SyncRowBatchNorm.convert(target)
        if target is model:
            model = converted
        else:
            model.detector = converted  # type: ignore[assignment]
    return model.to(ctx.device)


def context() -> DistContext:
    """The context of this process (set by :func:`init_distributed`)."""
    return _CONTEXT
