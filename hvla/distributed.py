"""Training across processes: ``torch.distributed`` DDP, one process per GPU (or several on the CPU), launched by ``torchrun``.

``torchrun`` starts the processes and sets ``RANK``, ``WORLD_SIZE`` and ``LOCAL_RANK``; a recipe
joins them with :func:`process_group` and everything else reads :func:`current_world`. Outside
``torchrun`` the world is one process and nothing here initialises, wraps or communicates: the
trainer runs exactly as without this module.

- :func:`check_launch`: a config's device and batch size against the launch, when it is parsed;
- :func:`process_group`: join the group (``nccl`` on CUDA, each process on ``cuda:LOCAL_RANK``;
  ``gloo`` on the CPU) for a block;
- :func:`current_world`, :func:`barrier`, :func:`main_process_first`: who this process is, and rank
  0 doing shared work (recording a dataset) while the others wait;
- :func:`data_parallel`, :func:`gradient_sync`, :func:`global_batch_loss`, :func:`mean_over_ranks`,
  :func:`gather_objects`: what the BC trainer needs to train on disjoint shards of each global
  batch and end with the weights one process would.
"""

import contextlib
import os
import re
from collections.abc import Iterator
from dataclasses import dataclass
from datetime import timedelta
from typing import Any

import torch
import torch.distributed as dist
from torch import nn
from torch.nn.parallel import DistributedDataParallel

from hvla.devices import resolve_device

#: How long the other ranks wait for rank 0's shared work (recording a dataset can take hours).
SHARED_WORK_TIMEOUT = timedelta(hours=24)
_cpu_group: dist.ProcessGroup | None = None  # gloo group for barriers and objects, whatever the training backend


@dataclass(frozen=True)
class World:
    """This process's place among the training processes: rank 0 of 1 outside ``torchrun``."""

    rank: int = 0
    size: int = 1
    local_rank: int = 0

    @property
    def is_main(self) -> bool:
        """Rank 0: the process that writes checkpoints, logs and evaluates."""
        return self.rank == 0


def launched_world_size() -> int:
    """The number of processes ``torchrun`` launched (``WORLD_SIZE``; 1 outside it)."""
    return int(os.environ.get("WORLD_SIZE", "1"))


def check_launch(device: str, batch_size: int, prefix: str = "") -> None:
    """ValueError naming the flag when ``device`` or ``batch_size`` cannot be split over the launched processes."""
    size = launched_world_size()
    if size == 1:
        return
    if batch_size % size:
        raise ValueError(
            f"--{prefix}batch_size {batch_size} must be a multiple of the {size} processes torchrun launched "
            f"(each reads batch_size / {size} frames of every batch)"
        )
    if re.fullmatch(r"cuda:\d+", device):
        raise ValueError(
            f"--{prefix}device {device} names one GPU but torchrun launched {size} processes: "
            "use cuda or auto (each process takes cuda:LOCAL_RANK)"
        )
    if device == "mps":
        raise ValueError(f"--{prefix}device mps: training across processes runs on cuda (nccl) or cpu (gloo)")


@contextlib.contextmanager
def process_group(device: str) -> Iterator[World]:
    """Join the processes ``torchrun`` launched for the block and yield this one's :class:`World`.

    On CUDA each process takes ``cuda:LOCAL_RANK`` (so ``cuda`` and ``auto`` name it) and the
    group runs on ``nccl``; on the CPU on ``gloo``. Outside ``torchrun``: ``World()``, nothing initialised.
    """
    global _cpu_group
    if launched_world_size() == 1:
        yield World()
        return
    local_rank = int(os.environ["LOCAL_RANK"])
    if resolve_device(device).type == "cuda":
        if local_rank >= torch.cuda.device_count():
            raise ValueError(f"process LOCAL_RANK {local_rank} has no GPU: this node has {torch.cuda.device_count()}")
        torch.cuda.set_device(local_rank)
        dist.init_process_group("nccl", device_id=torch.device("cuda", local_rank))
    else:
        dist.init_process_group("gloo")
    _cpu_group = dist.new_group(backend="gloo", timeout=SHARED_WORK_TIMEOUT)
    try:
        yield current_world()
    finally:
        _cpu_group = None
        dist.destroy_process_group()


def current_world() -> World:
    """This process's :class:`World` inside :func:`process_group`; ``World()`` otherwise."""
    if not (dist.is_available() and dist.is_initialized()):
        return World()
    return World(dist.get_rank(), dist.get_world_size(), int(os.environ.get("LOCAL_RANK", "0")))


def barrier() -> None:
    """Wait until every process reaches this point (up to ``SHARED_WORK_TIMEOUT``); nothing in a world of one."""
    if current_world().size > 1:
        dist.barrier(group=_cpu_group)


@contextlib.contextmanager
def main_process_first() -> Iterator[None]:
    """Rank 0 runs the block, then the others do: for work whose first run leaves files the others
    only read (recording a dataset, which is a no-op once complete; opening it, which may repair it)."""
    main = current_world().is_main
    if not main:
        barrier()
    yield
    if main:
        barrier()


def data_parallel(module: nn.Module) -> nn.Module:
    """``module`` in DDP (its trainable parameters' gradients averaged over the processes); ``module`` itself in a world of one.

    Buffers are not broadcast at each step: hvla's are constants (normalisation statistics),
    identical on every process once DDP has copied rank 0's at construction.
    """
    if current_world().size == 1:
        return module
    return DistributedDataParallel(module, broadcast_buffers=False)


def gradient_sync(model: nn.Module, sync: bool) -> contextlib.AbstractContextManager:
    """A context for one micro-batch's forward and backward: DDP's ``no_sync`` unless ``sync`` (the
    last micro-batch of an optimiser step), so accumulated gradients are averaged once."""
    if isinstance(model, DistributedDataParallel) and not sync:
        return model.no_sync()
    return contextlib.nullcontext()


def global_batch_loss(loss: torch.Tensor, count: torch.Tensor) -> torch.Tensor:
    """This process's mean ``loss`` over ``count`` elements, rescaled so that DDP's average of the
    processes' gradients is the gradient of the mean over the whole global batch (``count`` differs
    between shards where chunks are padded); ``loss`` itself in a world of one.

    The mean over the processes of the returned values is the global batch's loss.
    """
    world = current_world()
    if world.size == 1:
        return loss
    count = count.detach().to(torch.float32)  # not the loss's dtype: a count in bf16 would round
    total = count.clone()
    dist.all_reduce(total)
    return loss * (world.size * count / total)


def mean_over_ranks(value: float, device: torch.device) -> float:
    """The mean of ``value`` over the processes (a tensor on ``device`` crosses); ``value`` in a world of one."""
    world = current_world()
    if world.size == 1:
        return value
    total = torch.tensor(value, dtype=torch.float64, device=device)
    dist.all_reduce(total)
    return total.item() / world.size


def gather_objects(value: Any) -> list[Any]:
    """Every process's ``value`` (picklable), by rank; ``[value]`` in a world of one."""
    world = current_world()
    if world.size == 1:
        return [value]
    values = [None] * world.size
    dist.all_gather_object(values, value, group=_cpu_group)
    return values
