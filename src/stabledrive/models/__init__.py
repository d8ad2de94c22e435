"""The deployable planner and its parts (inference only: nothing here imports ``training``).

    anchors        compute_anchors / training_anchors: k-means plan anchors per command
    scene_encoder  SceneEncoder: SceneBatch -> SceneTokens (ego, agents, map, masks)
    planning_head  plan queries, interaction blocks, plan head, agent motion head
    memory         history_validity and the cache lifecycle; NoMemory, SMM, MomentumMemory
    selection      command branch, collision-aware rescoring, argmax (pure torch functions)
    planner        Planner(cfg, anchors): (batch, memory, command) -> (PlanOutput, MemoryState)
    runner         run_sequential: play scenes cycle by cycle with the memory carried per row
    ssm            MambaBlock, the selective state-space block SMM runs on
"""

from stabledrive.models.anchors import compute_anchors, training_anchors
from stabledrive.models.memory import (MomentumMemory, NoMemory, SelectiveMomentumMemory,
                                       history_validity)
from stabledrive.models.planner import Planner
from stabledrive.models.runner import RunResult, run_sequential
from stabledrive.models.selection import select_plan
from stabledrive.models.ssm import MambaBlock

__all__ = [
    "MambaBlock", "MomentumMemory", "NoMemory", "Planner", "RunResult",
    "SelectiveMomentumMemory", "compute_anchors", "history_validity", "run_sequential",
    "select_plan", "training_anchors",
]
