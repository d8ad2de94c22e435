"""The measurements behind ``evaluation.cost``: the cost records (`InferenceCost`, `PartCost`,
`CycleCost`), parameter and FLOP counts, latency and peak memory of a cycle (definitions in
``evaluation.cost``'s docstring). A module of its own so that the per-model part costs
(``evaluation.sparsedrive_cost``) and the checkpoint costs share them without a cycle.
"""

from __future__ import annotations

import statistics
import time
import tracemalloc
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Callable, Iterable, Optional

import torch
from torch import nn

__all__ = ["CycleCost", "InferenceCost", "PartCost", "count_flops", "count_parameters",
           "cycle_times_s", "measure_cost", "median_latency_ms"]


@dataclass(frozen=True)
class InferenceCost:
    """Cost of one planning cycle of one variant.

    Attributes:
        name: variant name.
        parameters: parameters of the modules run at inference.
        flops: FLOPs of one cycle (counted).
        latency_ms: median cycle time [ms]; latency_p90_ms the 90th percentile [ms].
        fps: cycles per second (1000 / latency_ms).
        peak_memory_mb: peak memory growth during the timed cycles [MiB].
        memory_method: how peak memory was measured.
        device: where it ran; batch_size: rows per cycle; repeats: timed cycles.
        num_state_dict_keys: keys of the deployed planner's state dict.
    """

    name: str
    parameters: int
    flops: int
    latency_ms: float
    latency_p90_ms: float
    fps: float
    peak_memory_mb: float
    memory_method: str
    device: str
    batch_size: int
    repeats: int
    num_state_dict_keys: int

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


@dataclass(frozen=True)
class PartCost:
    """Cost of one part of a camera cycle (batch 1).

    Attributes:
        name: the part (module docstring).
        parameters: its parameters.
        flops: its counted FLOPs in the cycle.
        latency_ms: median time of the part alone [ms].
    """

    name: str
    parameters: int
    flops: int
    latency_ms: float


@dataclass(frozen=True)
class CycleCost:
    """The cost of a checkpoint's cycle and, with camera perception, of its parts.

    Attributes:
        cycle: the whole cycle (``InferenceCost``).
        parts: backbone+neck, detection, map, planner, memory (in that order; camera
            perception), empty for an oracle planner.
        memory_kind: the planner's memory (``smm``, ``momentum``, ``none``).
        image_size: (width, height) of the network input [px] (camera), None (oracle).
    """

    cycle: InferenceCost
    parts: tuple[PartCost, ...] = ()
    memory_kind: str = ""
    image_size: Optional[tuple[int, int]] = None

    def part(self, name: str) -> PartCost:
        return next(p for p in self.parts if p.name == name)

    def memory_share(self) -> dict[str, float]:
        """The memory's fraction of the whole cycle in parameters, FLOPs and latency."""
        memory, cycle = self.part("memory"), self.cycle
        return {"parameters": memory.parameters / max(cycle.parameters, 1),
                "flops": memory.flops / max(cycle.flops, 1),
                "latency": memory.latency_ms / cycle.latency_ms}

    def to_dict(self) -> dict[str, Any]:
        """The cycle's ``InferenceCost`` fields, or with parts the cycle, the parts, the
        memory kind, the image size and the memory's share (where a part is the memory: not
        for an imported SparseDrive, which has none)."""
        if not self.parts:
            return self.cycle.to_dict()
        assert self.image_size is not None
        values = {"cycle": self.cycle.to_dict(), "parts": [asdict(p) for p in self.parts],
                  "memory_kind": self.memory_kind, "image_size": list(self.image_size)}
        if any(p.name == "memory" for p in self.parts):
            values["memory_share"] = self.memory_share()
        return values

    @staticmethod
    def from_dict(values: dict[str, Any]) -> CycleCost:
        """The inverse of ``to_dict``."""
        if "cycle" not in values:
            return CycleCost(InferenceCost(**values))
        width, height = values["image_size"]
        return CycleCost(InferenceCost(**values["cycle"]),
                         tuple(PartCost(**p) for p in values["parts"]),
                         values["memory_kind"], (width, height))


def count_parameters(modules: Iterable[nn.Module]) -> int:
    return sum(p.numel() for m in modules for p in m.parameters())


def count_flops(cycle: Callable[[], Any]) -> int:
    """FLOPs of one call of ``cycle`` (see the module docstring for what is counted)."""
    from torch.utils.flop_counter import FlopCounterMode

    with torch.no_grad(), FlopCounterMode(display=False) as counter:
        cycle()
    return int(counter.get_total_flops())


def _proc_status_kib(field: str) -> int | None:
    """A ``/proc/self/status`` memory field (``VmHWM``, ``VmRSS``) [KiB], None if unavailable."""
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith(field + ":"):
                return int(line.split()[1])
    except OSError:
        return None
    return None


def _reset_rss_peak() -> bool:
    try:
        Path("/proc/self/clear_refs").write_text("5")
        return True
    except OSError:
        return False


def cycle_times_s(cycle: Callable[[], Any], warmup: int, repeats: int,
                  device: torch.device) -> list[float]:
    """Wall times [s] of ``repeats`` calls of ``cycle`` after ``warmup`` untimed ones, each
    closed by a CUDA synchronisation on a GPU (kernels run asynchronously)."""

    def synchronize() -> None:
        if device.type == "cuda":
            torch.cuda.synchronize(device)

    for _ in range(warmup):
        cycle()
    synchronize()
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        cycle()
        synchronize()
        times.append(time.perf_counter() - start)
    return times


def median_latency_ms(fn: Callable[[], Any], warmup: int, repeats: int,
                      device: torch.device) -> float:
    """Median wall time [ms] of ``repeats`` calls of ``fn`` after ``warmup`` (no grad)."""
    with torch.no_grad():
        return 1e3 * statistics.median(cycle_times_s(fn, warmup, repeats, device))


def measure_cost(name: str, cycle: Callable[[], Any], modules: Iterable[nn.Module],
                 num_state_dict_keys: int, device: torch.device | str = "cpu",
                 batch_size: int = 1, warmup: int = 10, repeats: int = 50) -> InferenceCost:
    """Measure one variant's cycle (``cycle`` runs one full planning cycle)."""
    modules = list(modules)
    device = torch.device(device)
    with torch.no_grad():
        # Peak memory covers the warm-up too: the first cycles are where buffers get allocated.
        if device.type == "cuda":
            torch.cuda.synchronize(device)
            torch.cuda.reset_peak_memory_stats(device)
            base = torch.cuda.memory_allocated(device)
            method = "cuda max_memory_allocated growth"
        elif _reset_rss_peak() and _proc_status_kib("VmRSS") is not None:
            base = (_proc_status_kib("VmRSS") or 0) * 1024
            method = "cpu peak RSS growth over warm-up + timed cycles (VmHWM - VmRSS)"
        else:
            tracemalloc.start()
            base = 0
            method = "cpu tracemalloc peak (python allocations only)"
        times = cycle_times_s(cycle, warmup, repeats, device)
        if device.type == "cuda":
            peak = torch.cuda.max_memory_allocated(device) - base
        elif method.startswith("cpu peak RSS"):
            peak = (_proc_status_kib("VmHWM") or 0) * 1024 - base
        else:
            peak = tracemalloc.get_traced_memory()[1]
            tracemalloc.stop()
    flops = count_flops(cycle)  # after the memory measurement: its first cycle allocates
    median = statistics.median(times)
    p90 = sorted(times)[min(len(times) - 1, int(0.9 * len(times)))]
    return InferenceCost(name=name, parameters=count_parameters(modules), flops=flops,
                         latency_ms=1e3 * median, latency_p90_ms=1e3 * p90, fps=1.0 / median,
                         peak_memory_mb=max(peak, 0) / 2**20, memory_method=method,
                         device=str(device), batch_size=batch_size, repeats=repeats,
                         num_state_dict_keys=num_state_dict_keys)
