"""Multi-process training under ``torchrun``: process group, gradient averaging, rank-0 work.

``torchrun --nproc_per_node N`` starts N processes with RANK, WORLD_SIZE and LOCAL_RANK in their
environment; `init_distributed` reads them (a plain ``python`` run is a world of one) and opens a
process group: nccl when CUDA is available, gloo on CPU. Each rank keeps its own planning memory
and its own share of the scene segments (`stabledrive.data.sampler.SceneSequentialSampler` with
this rank and world size); only gradients, logged scalars and the checkpoint state cross ranks.

Gradients are averaged by one flat all-reduce after the backward pass instead of wrapping the
model in DistributedDataParallel: the planner's memory parameters are unused on rows without
history and the scaffold is a second module, and a plain average of every parameter's gradient
(zeros where a rank did not use it) is the same update DDP computes, without its unused-parameter
search. Rank 0 writes checkpoints, logs and progress; the other ranks only train.

A loss normalised by a count of the rows at hand (valid steps, valid agents) would make the
average of the ranks' gradients differ from the one-process gradient of the global batch:
`global_mean_count` gives such a loss the count of the whole global batch over the world size
instead, so that the average over ranks is the global batch's loss and gradient.

Rank 0 also decides what the ranks must agree on (whether a stage resumes, from which step):
`broadcast_object` hands its value to every rank; `barrier` waits for its files.
"""

from __future__ import annotations

import datetime
import os
from dataclasses import dataclass
from typing import Any, Iterable

import torch
import torch.distributed as dist
from torch import nn

__all__ = ["DistributedContext", "all_reduce_mean", "average_gradients", "barrier",
           "broadcast_object", "broadcast_parameters", "gather_objects", "global_mean_count",
           "init_distributed",
           "resolve_device", "shutdown_distributed"]


@dataclass(frozen=True)
class DistributedContext:
    """Where this process sits in the training job.

    Attributes:
        rank: global rank (0 writes checkpoints and logs).
        world_size: number of processes.
        local_rank: rank on this machine (selects the CUDA device).
        device: the device this rank trains on.
        backend: "nccl", "gloo" or "none" (a single process without a process group).
    """

    rank: int = 0
    world_size: int = 1
    local_rank: int = 0
    device: torch.device = torch.device("cpu")
    backend: str = "none"

    @property
    def is_main(self) -> bool:
        """This rank writes checkpoints, logs and the progress bar."""
        return self.rank == 0

    @property
    def is_distributed(self) -> bool:
        return self.world_size > 1


def _env_int(name: str, default: int) -> int:
    value = os.environ.get(name)
    if value is None:
        return default
    try:
        return int(value)
    except ValueError:
        raise ValueError(f"environment variable {name}={value!r} is not an integer") from None


def resolve_device(device: str | None, local_rank: int = 0) -> torch.device:
    """The device one process runs on (and, for CUDA, makes current).

    Args:
        device: "cpu", "cuda" or None (CUDA when available).
        local_rank: the CUDA device index (a torchrun rank's ``LOCAL_RANK``).

    Raises:
        ValueError: CUDA requested but not available.
    """
    use_cuda = torch.cuda.is_available() if device is None else device.startswith("cuda")
    if use_cuda and not torch.cuda.is_available():
        raise ValueError(f"device {device!r} requested but CUDA is not available")
    if not use_cuda:
        return torch.device("cpu")
    torch.cuda.set_device(local_rank)
    return torch.device("cuda", local_rank)


def init_distributed(device: str | None = None,
                     timeout: datetime.timedelta | None = None) -> DistributedContext:
    """Read the torchrun environment and open the process group when there are several ranks.

    Args:
        device: "cpu", "cuda" or None (CUDA when available). Under several ranks on CUDA each
            rank takes ``cuda:LOCAL_RANK``.
        timeout: how long a collective (a barrier) waits for the slowest rank before the job
            fails; None: torch's default (minutes). A job whose ranks wait while rank 0 alone
            builds a large cache needs more.

    Returns:
        The context; with WORLD_SIZE unset or 1 no process group is created.
    """
    rank, world_size = _env_int("RANK", 0), _env_int("WORLD_SIZE", 1)
    local_rank = _env_int("LOCAL_RANK", 0)
    if not 0 <= rank < world_size:
        raise ValueError(f"RANK={rank} is not in [0, WORLD_SIZE={world_size})")
    chosen = resolve_device(device, local_rank)
    if world_size == 1:
        return DistributedContext(device=chosen)
    backend = "nccl" if chosen.type == "cuda" else "gloo"
    if not dist.is_initialized():
        dist.init_process_group(backend=backend, rank=rank, world_size=world_size,
                                timeout=timeout)
    return DistributedContext(rank=rank, world_size=world_size, local_rank=local_rank,
                              device=chosen, backend=backend)


def shutdown_distributed(context: DistributedContext, wait: bool = True) -> None:
    """Close the process group opened by `init_distributed` (no-op for a single process).

    Args:
        wait: meet the other ranks first (a clean end); False after an error, when they may
            never arrive.
    """
    if context.is_distributed and dist.is_initialized():
        if wait:
            dist.barrier()
        dist.destroy_process_group()


def broadcast_parameters(modules: Iterable[nn.Module], context: DistributedContext) -> None:
    """Give every rank rank 0's parameters and buffers (in place), as DDP does at start."""
    if not context.is_distributed:
        return
    with torch.no_grad():
        for module in modules:
            for tensor in module.state_dict().values():
                dist.broadcast(tensor, src=0)


def average_gradients(parameters: list[nn.Parameter], context: DistributedContext) -> None:
    """Replace every gradient by its mean over ranks, with one flat all-reduce.

    Every parameter must have a gradient tensor (zero where unused): the loop zeroes gradients
    with ``set_to_none=False`` so all ranks reduce the same layout.
    """
    if not context.is_distributed:
        return
    grads = [p.grad for p in parameters]
    missing = [i for i, g in enumerate(grads) if g is None]
    if missing:
        raise ValueError(f"average_gradients: {len(missing)} parameters have no gradient "
                         "tensor; zero gradients with set_to_none=False")
    present = [g for g in grads if g is not None]  # all of them, checked above
    flat = torch.cat([g.reshape(-1) for g in present])
    dist.all_reduce(flat, op=dist.ReduceOp.SUM)
    flat /= context.world_size
    offset = 0
    for g in present:
        g.copy_(flat[offset:offset + g.numel()].view_as(g))
        offset += g.numel()


def all_reduce_mean(values: torch.Tensor, context: DistributedContext) -> torch.Tensor:
    """The mean over ranks of a tensor (a copy; the input is unchanged)."""
    result = values.detach().clone()
    if context.is_distributed:
        dist.all_reduce(result, op=dist.ReduceOp.SUM)
        result /= context.world_size
    return result


def global_mean_count(count: torch.Tensor, context: DistributedContext | None) -> torch.Tensor:
    """The denominator of a loss normalised by a count: max(1, count) for one process;
    max(1, the count summed over ranks) / world size under several.

    A rank's loss ``sum_rank / global_mean_count(count_rank)`` averaged over the ranks (DDP's
    gradient average, the logged mean) is ``sum_global / max(1, count_global)``, the loss of
    the global batch in one process. Every rank must call it for the same terms in the same
    order (it is a collective).

    Args:
        count: () float the rank's count (e.g. the number of valid steps of its rows), without
            gradient.
        context: the job (None: one process).

    Returns:
        () float on the device of ``count``; without a process group exactly
        ``count.clamp(min=1.0)``.
    """
    if context is None or not context.is_distributed:
        return count.clamp(min=1.0)
    total = count.detach().clone()
    dist.all_reduce(total, op=dist.ReduceOp.SUM)
    return total.clamp(min=1.0) / context.world_size


def gather_objects(value: Any, context: DistributedContext) -> list[Any]:
    """Every rank's ``value`` in rank order (picklable, small: sampler/memory/RNG state)."""
    if not context.is_distributed:
        return [value]
    gathered: list[Any] = [None] * context.world_size
    dist.all_gather_object(gathered, value)
    return gathered


def broadcast_object(value: Any, context: DistributedContext) -> Any:
    """Rank 0's ``value`` on every rank (picklable, small: a decision or a step number); the
    other ranks' ``value`` is ignored."""
    if not context.is_distributed:
        return value
    box = [value if context.is_main else None]
    dist.broadcast_object_list(box, src=0)
    return box[0]


def barrier(context: DistributedContext) -> None:
    """Wait until every rank gets here (no-op for a single process): e.g. until rank 0's
    files exist for the others to read."""
    if context.is_distributed:
        dist.barrier()
