"""Inference cost of one camera planning cycle, whole and per part (SPEC §7, §9).

The whole cycle (``CameraPlanner`` forward on a continuing frame: batch 1, perception state and
memory from the previous frame, plus the MSTS refinement and re-selection for T1-on) is measured
as ``cost.measure_cost`` measures the oracle planner's: parameters, counted FLOPs, median
latency, FPS, peak memory, state-dict keys. Then each part runs alone on the inputs it had in
that cycle:

    backbone+neck   ResNet + FPN on the six images
    detection       the sparse detector (temporal propagation included)
    map             the online map head (temporal propagation included)
    planner         ego instance, camera scene encoder, plan queries, interaction, memory,
                    heads and selection (+ the scaffold and re-selection for T1-on)
    memory          the cross-cycle memory alone (SMM, momentum or none): a part *of* the
                    planner, so its share of the cycle is what the memory costs

Parameters and FLOPs of the first four add up to the whole cycle's (tested); their latencies
add up to it within timing noise. FLOPs are counted by ``torch.utils.flop_counter``, which has
no formula for ``grid_sample`` (the deformable aggregation's bilinear reads) nor for elementwise
ops (the scan's exp/multiply), so both perception heads and the memory are under-counted in
FLOPs, not in latency.
"""

from __future__ import annotations

import statistics
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from numpy.typing import NDArray
from torch import nn

from stabledrive.data.cache import PlanningCache
from stabledrive.data.camera_dataset import CameraDataset, collate_camera_items
from stabledrive.evaluation.cost import (InferenceCost, count_flops, count_parameters,
                                         cycle_times_s, measure_cost)

__all__ = ["CameraCost", "PartCost", "camera_checkpoint_cost", "camera_cost_table"]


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
class CameraCost:
    """The whole camera cycle and its parts.

    Attributes:
        cycle: the whole cycle (``InferenceCost``).
        parts: backbone+neck, detection, map, planner, memory (in that order).
        memory_kind: the planner's memory (``smm``, ``momentum``, ``none``).
        image_size: (width, height) of the network input [px].
    """

    cycle: InferenceCost
    parts: tuple[PartCost, ...]
    memory_kind: str
    image_size: tuple[int, int]

    def part(self, name: str) -> PartCost:
        return next(p for p in self.parts if p.name == name)

    def memory_share(self) -> dict[str, float]:
        """The memory's fraction of the whole cycle in parameters, FLOPs and latency."""
        memory, cycle = self.part("memory"), self.cycle
        return {"parameters": memory.parameters / max(cycle.parameters, 1),
                "flops": memory.flops / max(cycle.flops, 1),
                "latency": memory.latency_ms / cycle.latency_ms}

    def to_dict(self) -> dict[str, Any]:
        return {"cycle": self.cycle.to_dict(), "parts": [asdict(p) for p in self.parts],
                "memory_kind": self.memory_kind, "image_size": list(self.image_size),
                "memory_share": self.memory_share()}

    @staticmethod
    def from_dict(values: dict[str, Any]) -> CameraCost:
        return CameraCost(InferenceCost(**values["cycle"]),
                          tuple(PartCost(**p) for p in values["parts"]),
                          values["memory_kind"], tuple(values["image_size"]))


def _median_ms(fn: Callable[[], Any], warmup: int, repeats: int, device: torch.device) -> float:
    with torch.no_grad():
        return 1e3 * statistics.median(cycle_times_s(fn, warmup, repeats, device))


def camera_checkpoint_cost(name: str, cache: PlanningCache, checkpoint: str | Path | dict,
                           frames: NDArray[np.int64], scaffold_on: bool = False,
                           device: str = "cpu", warmup: int = 2, repeats: int = 5,
                           dataset: Any = None) -> CameraCost:
    """Cost of one cycle of a camera checkpoint on real images (batch 1, state valid).

    Args:
        name: the variant's name.
        cache: the planning cache (with camera fields).
        checkpoint: a camera planner checkpoint (path or loaded).
        frames: time-ordered samples with images of one split; frames 10 and 11 (consecutive,
            one scene) are the previous and the measured cycle.
        scaffold_on: keep the MSTS scaffold and re-select (T1-on).
        device: where it runs.
        warmup, repeats: untimed and timed runs of the cycle and of each part.
        dataset: the camera items (default ``CameraDataset`` with the checkpoint's pipeline).
    """
    from stabledrive.evaluation.inference import load_camera_planner, scaffold_refiner
    from stabledrive.models.runner import refined_positions

    if len(frames) < 12:
        raise ValueError(f"cost: need at least 12 frames with images of one scene, got "
                         f"{len(frames)}")
    previous, current = int(frames[10]), int(frames[11])
    if cache.arrays["scene_id"][previous] != cache.arrays["scene_id"][current]:
        raise ValueError("cost: frames 10 and 11 must be consecutive samples of one scene")
    planner, cfg, ckpt = load_camera_planner(checkpoint)
    planner.to(device).eval()
    where = torch.device(device)
    modules: list[nn.Module] = [planner]
    refine = None
    if scaffold_on:
        scaffold, refine = scaffold_refiner(ckpt, cfg)
        scaffold.to(device)
        modules.append(scaffold)
    for module in modules:
        # Inference only; FlopCounterMode's module hooks need parameters without grads here.
        module.requires_grad_(False)
    items = dataset if dataset is not None else CameraDataset(cache, cfg.perception.images)
    model = cfg.model

    def inputs(index: int) -> tuple[Any, Any, torch.Tensor]:
        batch, targets = cache.batch([index], model.max_agents, model.max_polylines)
        camera, _ = collate_camera_items([items[index]])
        return batch.to(device), camera.to(device), targets.command.to(device)

    with torch.no_grad():
        batch0, camera0, command0 = inputs(previous)
        _, memory, state = planner(batch0, camera0, planner.initial_state(1, device),
                                   planner.initial_memory(1, device), command0)
    batch, camera, command = inputs(current)

    def cycle() -> Any:
        output, new_memory, new_state = planner(batch, camera, state, memory, command)
        if refine is not None:
            plan, scene = output.plan, output.scene
            positions = refined_positions(refine, plan, scene.batch)
            planner.planner.select(positions, plan.logits, command, scene.batch,
                                   plan.agent_increments, plan.agent_logits,
                                   scene.agent_confidence)
        return new_memory, new_state

    whole = measure_cost(name, cycle, modules, len(planner.state_dict()), device=device,
                         warmup=warmup, repeats=repeats)

    # Each part's inputs as the cycle had them (the memory's from a forward hook).
    captured: dict[str, Any] = {}

    def keep(module: nn.Module, args: tuple[Any, ...]) -> None:
        captured["memory"] = args

    hook = planner.planner.memory.register_forward_pre_hook(keep)
    try:
        with torch.no_grad():
            cycle()
    finally:
        hook.remove()
    with torch.no_grad():
        pyramid = planner.backbone(camera.images)
        detections, _ = planner.detector(pyramid, camera, state.detection)
        polylines, _ = planner.map_head(pyramid, camera, state.map)

    def planning() -> Any:
        ego = planner.ego_instance(pyramid, camera.camera_mask)
        scene = planner.planner.encoder(batch, detections.final, polylines.final, ego)
        plan, new_memory = planner.planner.plan(scene.tokens, scene.batch, memory, command,
                                                scene.agent_confidence)
        if refine is not None:
            positions = refined_positions(refine, plan, scene.batch)
            planner.planner.select(positions, plan.logits, command, scene.batch,
                                   plan.agent_increments, plan.agent_logits,
                                   scene.agent_confidence)
        return new_memory

    planner_modules: list[nn.Module] = [planner.ego_instance, planner.planner] + modules[1:]
    parts: list[tuple[str, Callable[[], Any], list[nn.Module]]] = [
        ("backbone+neck", lambda: planner.backbone(camera.images), [planner.backbone]),
        ("detection", lambda: planner.detector(pyramid, camera, state.detection),
         [planner.detector]),
        ("map", lambda: planner.map_head(pyramid, camera, state.map), [planner.map_head]),
        ("planner", planning, planner_modules),
        ("memory", lambda: planner.planner.memory(*captured["memory"]),
         [planner.planner.memory]),
    ]
    costs = tuple(PartCost(part, count_parameters(owners), count_flops(fn),
                           _median_ms(fn, warmup, repeats, where))
                  for part, fn, owners in parts)
    images = cfg.perception.images
    return CameraCost(whole, costs, model.memory.value, (images.image_width, images.image_height))


def camera_cost_table(costs: list[CameraCost]) -> str:
    """Markdown: one block of rows per variant, each part with its share of the cycle."""
    lines = ["| variant | part | params | GFLOPs | latency (ms, median) | share of cycle "
             "(params / FLOPs / latency) |", "|---|---|---|---|---|---|"]
    for c in costs:
        cycle = c.cycle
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
