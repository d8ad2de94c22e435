"""The deployable planner and its parts (inference only: nothing here imports ``training``).

    anchors         compute_anchors / training_anchors: k-means plan anchors per command
    scene_encoder   SceneEncoder: SceneBatch -> SceneTokens (ego, agents, map, masks)
    planning_head   plan queries, interaction blocks, plan head, agent motion head
    memory          history_validity and the cache lifecycle; NoMemory, SMM, MomentumMemory
    selection       command branch, collision-aware rescoring, argmax (pure torch functions)
    planner         Planner(cfg, anchors): (batch, memory, command) -> (PlanOutput, MemoryState)
    camera_planner  CameraPlanner: six images -> perception -> the planner (CameraState)
    protocol        CyclePlanner: initial_state / step(inputs, state) -> (output, state), the
                    one interface of both planners (OracleCyclePlanner, CameraCyclePlanner)
    loading         load_planner and every other model built from a checkpoint
    runner          run_sequential: play scenes cycle by cycle with the state carried per row
    ssm             MambaBlock, the selective state-space block SMM runs on
    perception/     the camera front end (imports neither the planner nor this package's names)

The names below are imported on first use (PEP 562), so that importing a submodule, e.g.
``stabledrive.models.perception``, does not import the planner.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from stabledrive.models.anchors import compute_anchors, training_anchors
    from stabledrive.models.memory import (MomentumMemory, NoMemory, SelectiveMomentumMemory,
                                           history_validity)
    from stabledrive.models.loading import load_planner
    from stabledrive.models.planner import OracleCyclePlanner, Planner
    from stabledrive.models.protocol import CycleInputs, CycleOutput, CyclePlanner
    from stabledrive.models.runner import RunResult, run_sequential
    from stabledrive.models.selection import select_plan
    from stabledrive.models.ssm import MambaBlock

#: Public name -> the submodule that defines it.
_WHERE = {
    "compute_anchors": "anchors", "training_anchors": "anchors",
    "MomentumMemory": "memory", "NoMemory": "memory", "SelectiveMomentumMemory": "memory",
    "history_validity": "memory", "Planner": "planner", "OracleCyclePlanner": "planner",
    "CycleInputs": "protocol", "CycleOutput": "protocol", "CyclePlanner": "protocol",
    "load_planner": "loading", "RunResult": "runner",
    "run_sequential": "runner", "select_plan": "selection", "MambaBlock": "ssm",
}

__all__ = [
    "CycleInputs", "CycleOutput", "CyclePlanner", "MambaBlock", "MomentumMemory", "NoMemory",
    "OracleCyclePlanner", "Planner", "RunResult", "SelectiveMomentumMemory", "compute_anchors",
    "history_validity", "load_planner", "run_sequential", "select_plan", "training_anchors",
]


def __getattr__(name: str) -> Any:
    if name not in _WHERE:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    return getattr(importlib.import_module(f"{__name__}.{_WHERE[name]}"), name)
