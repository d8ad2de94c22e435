"""Inference cost of one planning cycle: parameters, FLOPs, latency, FPS, peak memory (SPEC §7);
for a camera planner also per part (SPEC §9).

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

``checkpoint_cost`` measures either planner's cycle through the planning-cycle protocol
(``models.protocol``). With camera perception each part then runs alone on the inputs it had
in that cycle (``CycleCost.parts``):

    backbone+neck   ResNet + FPN on the six images
    detection       the sparse detector (temporal propagation included)
    map             the online map head (temporal propagation included)
    planner         ego instance, camera scene encoder, plan queries, interaction, memory,
                    heads and selection (+ the scaffold and re-selection for T1-on)
    memory          the cross-cycle memory alone (SMM, momentum or none): a part *of* the
                    planner, so its share of the cycle is what the memory costs

Parameters and FLOPs of the first four add up to the whole cycle's (tested); their latencies
add up to it within timing noise. ``torch.utils.flop_counter`` has no formula for
``grid_sample`` (the deformable aggregation's bilinear reads), so both perception heads are
under-counted in FLOPs, not in latency.
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Any, Callable, Iterable

import numpy as np
import torch
from numpy.typing import NDArray
from torch import nn

from stabledrive.config import Perception
from stabledrive.data.cache import PlanningCache
from stabledrive.evaluation.cost_measurement import (CycleCost, InferenceCost, PartCost,
                                                     count_flops, count_parameters,
                                                     cycle_times_s, measure_cost,
                                                     median_latency_ms)
from stabledrive.evaluation.inference import scaffold_refiner
from stabledrive.models.loading import load_planner
from stabledrive.models.protocol import CycleInputs
from stabledrive.models.runner import ScaffoldRefine, refined_positions

if TYPE_CHECKING:  # the camera front end needs torchvision, an optional extra
    from stabledrive.models.camera_planner import CameraPlanner

__all__ = ["CycleCost", "InferenceCost", "PartCost", "checkpoint_cost",
           "checkpoint_cost_isolated", "cost_report", "cost_table", "count_flops",
           "count_parameters", "cycle_times_s", "measure_cost", "median_latency_ms",
           "parts_table"]


def cost_table(costs: Iterable[InferenceCost]) -> str:
    """A Markdown table of several variants' costs."""
    lines = ["| variant | params | GFLOPs/cycle | latency (ms, median) | p90 (ms) | FPS | "
             "peak mem (MiB) |", "|---|---|---|---|---|---|---|"]
    for c in costs:
        lines.append(f"| {c.name} | {c.parameters:,} | {c.flops / 1e9:.4f} | {c.latency_ms:.2f} "
                     f"| {c.latency_p90_ms:.2f} | {c.fps:.1f} | {c.peak_memory_mb:.2f} |")
    return "\n".join(lines)


def checkpoint_cost(name: str, cache: PlanningCache, checkpoint: str | Path | dict,
                    frames: NDArray[np.int64], scaffold_on: bool = False, device: str = "cpu",
                    warmup: int = 10, repeats: int = 50, camera_items: Any = None,
                    ckpt: dict | None = None) -> CycleCost:
    """Cost of one cycle of a checkpoint's planner on real data (batch 1, valid state), and
    with camera perception of each part (module docstring).

    The state comes from running the planner on the sample before the timed one, so SMM and
    momentum pay for their history path (and the camera heads for their carried instances).

    Args:
        name: the variant's name.
        cache: the planning cache (with camera fields for a camera planner).
        checkpoint: a planner checkpoint (path or loaded).
        frames: time-ordered samples of one split (for a camera planner: with images); frames
            10 and 11 (consecutive, one scene) are the previous and the measured cycle.
        scaffold_on: keep the MSTS scaffold and re-select (T1-on).
        device: where it runs.
        warmup, repeats: untimed and timed runs of the cycle (and of each part).
        camera_items: camera planner only: the camera items (default ``CameraDataset`` with
            the checkpoint's pipeline).
        ckpt: ``checkpoint`` already loaded (`open_checkpoint`): its file is not read again,
            and messages still name it.
    """
    if len(frames) < 12:
        raise ValueError(f"cost: need at least 12 frames of one scene, got {len(frames)}")
    previous, current = int(frames[10]), int(frames[11])
    if cache.arrays["scene_id"][previous] != cache.arrays["scene_id"][current]:
        raise ValueError("cost: frames 10 and 11 must be consecutive samples of one scene")
    planner, cfg, ckpt = load_planner(checkpoint, ckpt=ckpt)
    model = planner.model.to(device).eval()
    modules: list[nn.Module] = [model]
    refine = None
    if scaffold_on:
        scaffold, refine = scaffold_refiner(ckpt, cfg)
        scaffold.to(device)
        modules.append(scaffold)
    for module in modules:
        # Inference only; FlopCounterMode's module hooks need parameters without grads here.
        module.requires_grad_(False)
    camera = planner.perception == Perception.CAMERA
    if camera and camera_items is None:
        from stabledrive.data.camera_dataset import CameraDataset

        camera_items = CameraDataset(cache, cfg.perception.images)

    def inputs(index: int) -> CycleInputs:
        batch, targets = cache.batch([index], cfg.model.max_agents, cfg.model.max_polylines)
        images = None
        if camera:
            from stabledrive.data.camera_dataset import collate_camera_items

            images = collate_camera_items([camera_items[index]])[0].to(device)
        return CycleInputs(batch.to(device), targets.command.to(device), images)

    with torch.no_grad():
        _, state = planner.step(inputs(previous), planner.initial_state(1, device))
    measured = inputs(current)

    def cycle() -> Any:
        output, new_state = planner.step(measured, state)
        if refine is not None:
            positions = refined_positions(refine, output.plan, output.batch)
            planner.reselect(output, positions, measured.command)
        return new_state

    whole = measure_cost(name, cycle, modules, len(model.state_dict()), device=device,
                         warmup=warmup, repeats=repeats)
    if not camera:
        return CycleCost(whole)
    image_size = (cfg.perception.images.image_width, cfg.perception.images.image_height)
    if cfg.uses_sparsedrive:
        from stabledrive.evaluation.sparsedrive_cost import planner_part_costs
        from stabledrive.models.sparsedrive.planner import SparseDrivePlanner

        assert isinstance(model, SparseDrivePlanner)
        parts = planner_part_costs(model, measured.camera, measured.command, state, cycle,
                                   warmup, repeats, torch.device(device))
        return CycleCost(whole, parts, cfg.model.memory.value, image_size)
    from stabledrive.models.camera_planner import CameraPlanner

    assert isinstance(model, CameraPlanner)
    return CycleCost(whole, camera_part_costs(model, measured, state, cycle, modules[1:],
                                              refine, warmup, repeats, torch.device(device)),
                     cfg.model.memory.value, image_size)


def camera_part_costs(model: CameraPlanner, measured: CycleInputs, state: Any,
                      cycle: Callable[[], Any], scaffold: list[nn.Module],
                      refine: ScaffoldRefine | None, warmup: int, repeats: int, device: torch.device
                      ) -> tuple[PartCost, ...]:
    """Each part of a camera cycle alone, on the inputs it had in ``cycle`` (module
    docstring); ``scaffold``: the T1-on scaffold (or nothing), part of the planner row."""
    batch, camera, command = measured.batch, measured.camera, measured.command
    memory, perceived = state.memory, state.perception
    # The memory's inputs as the cycle had them (from a forward hook).
    captured: dict[str, Any] = {}

    def keep(module: nn.Module, args: tuple[Any, ...]) -> None:
        captured["memory"] = args

    hook = model.planner.memory.register_forward_pre_hook(keep)
    try:
        with torch.no_grad():
            cycle()
    finally:
        hook.remove()
    with torch.no_grad():
        pyramid = model.backbone(camera.images)
        detections, _ = model.detector(pyramid, camera, perceived.detection)
        polylines, _ = model.map_head(pyramid, camera, perceived.map)

    def planning() -> Any:
        ego = model.ego_instance(pyramid, camera.camera_mask)
        scene = model.planner.encoder(batch, detections.final, polylines.final, ego)
        plan, new_memory = model.planner.plan(scene.tokens, scene.batch, memory, command,
                                              scene.agent_confidence)
        if refine is not None:
            positions = refined_positions(refine, plan, scene.batch)
            model.planner.select(positions, plan.logits, command, scene.batch,
                                 plan.agent_increments, plan.agent_logits,
                                 scene.agent_confidence)
        return new_memory

    planner_modules: list[nn.Module] = [model.ego_instance, model.planner] + scaffold
    parts: list[tuple[str, Callable[[], Any], list[nn.Module]]] = [
        ("backbone+neck", lambda: model.backbone(camera.images), [model.backbone]),
        ("detection", lambda: model.detector(pyramid, camera, perceived.detection),
         [model.detector]),
        ("map", lambda: model.map_head(pyramid, camera, perceived.map), [model.map_head]),
        ("planner", planning, planner_modules),
        ("memory", lambda: model.planner.memory(*captured["memory"]), [model.planner.memory]),
    ]
    return tuple(PartCost(part, count_parameters(owners), count_flops(fn),
                          median_latency_ms(fn, warmup, repeats, device))
                 for part, fn, owners in parts)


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


def parts_table(costs: list[CycleCost]) -> str:
    """Markdown: one block of rows per camera variant, each part with its share of the
    cycle."""
    lines = ["| variant | part | params | GFLOPs | latency (ms, median) | share of cycle "
             "(params / FLOPs / latency) |", "|---|---|---|---|---|---|"]
    for c in costs:
        cycle = c.cycle
        assert c.image_size is not None
        lines.append(f"| {cycle.name} | **whole cycle** ({c.image_size[0]} x {c.image_size[1]},"
                     f" {cycle.device}) | {cycle.parameters:,} | {cycle.flops / 1e9:.3f} | "
                     f"{cycle.latency_ms:.1f} ({cycle.fps:.2f} FPS) | 1 / 1 / 1 |")
        for p in c.parts:
            label = f"memory ({c.memory_kind})" if p.name == "memory" else p.name
            lines.append(
                f"| {cycle.name} | {label} | {p.parameters:,} | {p.flops / 1e9:.3f} | "
                f"{p.latency_ms:.1f} | {p.parameters / max(cycle.parameters, 1):.2%} / "
                f"{p.flops / max(cycle.flops, 1):.2%} / {p.latency_ms / cycle.latency_ms:.2%} |")
    return "\n".join(lines)


def cost_report(costs: list[CycleCost]) -> str:
    """Markdown of several checkpoints' costs: the cycle table of those without parts, then
    the per-part table of those with parts (camera planners)."""
    whole = [c.cycle for c in costs if not c.parts]
    parted = [c for c in costs if c.parts]
    return "\n".join(([cost_table(whole)] if whole else [])
                        + ([parts_table(parted)] if parted else []))
