"""The planning-cycle protocol (``models.protocol``) and the one loader (``models.loading``):
the oracle adapter is the planner's own forward, state rows regroup any nested state, a
checkpoint loads as the planner of its kind (and the other kind is refused in one line), and the
reproduce package's imports go one way (run -> report -> plan)."""

from __future__ import annotations

import ast
import dataclasses
from pathlib import Path

import pytest
import torch
from helpers.camera_checkpoints import CONFIG, camera_planner, oracle_planner

from stabledrive.checkpoint import CheckpointError
from stabledrive.config import Perception
from stabledrive.models.camera_planner import (CameraCyclePlanner, CameraPlanner,
                                               CameraPlannerState)
from stabledrive.models.loading import load_planner
from stabledrive.models.planner import OracleCyclePlanner, Planner
from stabledrive.models.protocol import CycleInputs, put_state_rows, state_rows
from stabledrive.types import MemoryState

SRC = Path(__file__).resolve().parents[2] / "src" / "stabledrive"


def _checkpoint(planner: torch.nn.Module) -> dict:
    """A checkpoint of ``planner`` with the config of its kind."""
    if isinstance(planner, CameraPlanner):
        model = planner.model_cfg
    else:
        assert isinstance(planner, Planner)
        model = planner.cfg
    return {"config": dataclasses.replace(CONFIG, model=model).to_dict(),
            "planner": planner.state_dict()}


def test_oracle_step_is_the_planners_forward(mini_cache) -> None:
    planner = oracle_planner().eval()
    cycle = OracleCyclePlanner(planner)
    cfg = cycle.model_config
    batch, targets = mini_cache.batch([0, 1], cfg.max_agents, cfg.max_polylines)
    with torch.no_grad():
        expected, expected_memory = planner(batch, planner.initial_memory(2), targets.command)
        output, memory = cycle.step(CycleInputs(batch, targets.command), cycle.initial_state(2))
        positions = output.plan.positions.flip(2)  # another slot order: another selection
        selected, mode = cycle.reselect(output, positions, targets.command)
        wanted = planner.select(positions, output.plan.logits, targets.command, batch,
                                output.plan.agent_increments, output.plan.agent_logits)
    assert output.batch is batch and output.agent_confidence is None
    assert output.perception is None
    assert torch.equal(output.plan.selected, expected.selected)
    for f in dataclasses.fields(MemoryState):
        assert torch.equal(getattr(memory, f.name), getattr(expected_memory, f.name)), f.name
    assert torch.equal(selected, wanted[0]) and torch.equal(mode, wanted[1])


def test_state_rows_regroup_a_nested_state_and_leave_it_untouched() -> None:
    cycle = CameraCyclePlanner(camera_planner())
    state = cycle.initial_state(3)
    assert isinstance(state, CameraPlannerState)
    filled = dataclasses.replace(state, memory=dataclasses.replace(
        state.memory, queries=torch.arange(state.memory.queries.numel(), dtype=torch.float32)
        .view_as(state.memory.queries)))
    rows = torch.tensor([2, 0])
    part = state_rows(filled, rows)
    assert torch.equal(part.memory.queries, filled.memory.queries[rows])
    assert part.perception.detection.valid.shape[0] == 2
    back = put_state_rows(state, rows, part)
    assert torch.equal(back.memory.queries[rows], filled.memory.queries[rows])
    assert torch.equal(back.memory.queries[1], state.memory.queries[1])
    assert not state.memory.queries.any()  # the input is not written into


def test_a_checkpoint_loads_as_the_planner_of_its_kind() -> None:
    oracle = load_planner(_checkpoint(oracle_planner()))
    assert isinstance(oracle.planner, OracleCyclePlanner) and not oracle.planner.model.training
    assert oracle.planner.perception == Perception.ORACLE
    camera = load_planner(_checkpoint(camera_planner()))
    assert isinstance(camera.planner, CameraCyclePlanner)
    assert camera.config.model.perception == Perception.CAMERA
    with pytest.raises(CheckpointError, match="is a camera planner"):
        load_planner(_checkpoint(camera_planner()), perception=Perception.ORACLE)
    with pytest.raises(CheckpointError, match="is an oracle planner"):
        load_planner(_checkpoint(oracle_planner()), perception=Perception.CAMERA)


def _imported_modules(path: Path) -> set[str]:
    """Every ``stabledrive`` module a file imports, at any depth (TYPE_CHECKING included)."""
    found = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom) and node.module:
            found.add(node.module)
        elif isinstance(node, ast.Import):
            found.update(alias.name for alias in node.names)
    return {m for m in found if m.startswith("stabledrive.")}


@pytest.mark.parametrize(("module", "higher"), [
    ("report", {"stabledrive.reproduce.run"}),
    ("plan", {"stabledrive.reproduce.run", "stabledrive.reproduce.report"}),
])
def test_reproduce_imports_go_one_way(module: str, higher: set[str]) -> None:
    assert not _imported_modules(SRC / "reproduce" / f"{module}.py") & higher
