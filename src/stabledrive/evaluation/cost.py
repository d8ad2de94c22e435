"""Inference cost of one planning cycle: parameters, FLOPs, latency, FPS, peak memory (SPEC §7).

* parameters: every parameter of the modules that run at inference (planner, plus the scaffold
  for the T1-on variant);
* FLOPs: counted by ``torch.utils.flop_counter.FlopCounterMode`` over one cycle (matrix
  multiplies, convolutions and attention kernels, 2 FLOPs per multiply-add; elementwise ops,
  e.g. the scan's exp/multiply, are not counted by PyTorch's counter);
* latency: median (and 90th percentile) wall time of ``repeats`` steady-state cycles after
  ``warmup`` cycles, batch 1, memory valid (the second cycle of a scene); FPS = 1 / median;
* peak memory: CUDA ``max_memory_allocated`` growth; on CPU the peak resident-set growth over the
  warm-up and timed cycles (Linux: ``VmHWM`` after resetting it through ``/proc/self/clear_refs``,
  minus ``VmRSS`` before), else the tracemalloc peak of Python allocations (named in
  ``memory_method``). The model weights are loaded before, so they are not part of the growth.
"""

from __future__ import annotations

import statistics
import time
import tracemalloc
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Callable, Iterable

import torch
from torch import nn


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


def cost_table(costs: Iterable[InferenceCost]) -> str:
    """A Markdown table of several variants' costs."""
    lines = ["| variant | params | GFLOPs/cycle | latency (ms, median) | p90 (ms) | FPS | "
             "peak mem (MiB) |", "|---|---|---|---|---|---|---|"]
    for c in costs:
        lines.append(f"| {c.name} | {c.parameters:,} | {c.flops / 1e9:.4f} | {c.latency_ms:.2f} "
                     f"| {c.latency_p90_ms:.2f} | {c.fps:.1f} | {c.peak_memory_mb:.2f} |")
    return "\n".join(lines)


def checkpoint_cost(name: str, cache: Any, checkpoint: str | Path, frames: Any,
                    scaffold_on: bool = False, device: str = "cpu", warmup: int = 10,
                    repeats: int = 50) -> InferenceCost:
    """Cost of one cycle of a checkpoint's planner on real data (batch 1, valid memory).

    The memory comes from running the planner on the sample before the timed one, so SMM and
    momentum pay for their history path. ``scaffold_on`` adds the MSTS refinement and the
    re-selection (the T1-on variant).
    """
    from stabledrive.evaluation.inference import load_planner, scaffold_refiner

    if len(frames) < 12:
        raise ValueError(f"cost: need at least 12 frames of one scene, got {len(frames)}")
    previous, current = int(frames[10]), int(frames[11])
    if cache.arrays["scene_id"][previous] != cache.arrays["scene_id"][current]:
        raise ValueError("cost: frames 10 and 11 must be consecutive samples of one scene")
    planner, cfg, ckpt = load_planner(checkpoint)
    planner.to(device)
    modules: list[nn.Module] = [planner]
    refine = None
    if scaffold_on:
        scaffold, refine = scaffold_refiner(ckpt, cfg)
        scaffold.to(device)
        modules.append(scaffold)
    with torch.no_grad():
        batch0, targets0 = cache.batch([previous], cfg.model.max_agents, cfg.model.max_polylines)
        _, memory = planner(batch0.to(device), planner.initial_memory(1, device),
                            targets0.command.to(device))
        batch, targets = cache.batch([current], cfg.model.max_agents, cfg.model.max_polylines)
    batch, command = batch.to(device), targets.command.to(device)

    def cycle() -> Any:
        output, new_memory = planner(batch, memory, command)
        if refine is not None:
            positions = refine(output, batch).cumsum(dim=-2)
            planner.select(positions, output.logits, command, batch, output.agent_increments,
                           output.agent_logits)
        return new_memory

    return measure_cost(name, cycle, modules, len(planner.state_dict()), device=device,
                        warmup=warmup, repeats=repeats)


def checkpoint_cost_isolated(name: str, cache_root: str | Path, checkpoint: str | Path,
                             split: str, scaffold_on: bool = False, device: str = "cpu",
                             warmup: int = 10, repeats: int = 50, threads: int = 0
                             ) -> InferenceCost:
    """``checkpoint_cost`` in a fresh Python process, so that its peak-memory growth is the
    variant's own (allocator caches of earlier variants do not hide it)."""
    import json
    import subprocess
    import sys
    import tempfile

    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "cost.json"
        target = f"{name}={checkpoint}" + (":on" if scaffold_on else "")
        command = [sys.executable, "-m", "stabledrive", "cost", target, "--cache",
                   str(cache_root), "--split", split, "--device", device, "--warmup",
                   str(warmup), "--repeats", str(repeats), "--threads", str(threads),
                   "--json", str(out)]
        run = subprocess.run(command, capture_output=True, text=True)
        if run.returncode != 0:
            raise RuntimeError(f"cost of {name} failed: {run.stderr.strip()[-500:]}")
        return InferenceCost(**json.loads(out.read_text())[0])
