"""Stand-ins for NAVSIM's agent and training API (navsim is not installable here: it needs
nuplan-devkit), written from autonomousvision/navsim at tags v1.1 and v2.2:

* ``navsim/agents/abstract_agent.py``: ``AbstractAgent(torch.nn.Module, ABC)``; v2.2 takes
  ``trajectory_sampling`` first and passes it to ``Trajectory`` in ``compute_trajectory``, v1.1
  takes only ``requires_scene`` and builds ``Trajectory(poses)`` (8 poses at 0.5 s);
  ``compute_trajectory`` is the same otherwise (eval mode, every feature builder on the
  ``AgentInput``, a batch axis added, ``forward`` under ``no_grad``,
  ``predictions["trajectory"].squeeze(0).numpy()``);
* ``navsim/planning/training/abstract_feature_target_builder.py`` (the same in both);
* ``navsim/planning/training/dataset.py``'s ``Dataset`` without a cache path (the scene's own
  ``get_agent_input()`` into the feature builders, the scene into the target builders);
* ``navsim/planning/training/agent_lightning_module.py``'s ``AgentLightningModule``
  (``training_step``: ``features, targets = batch``, ``agent.forward(features)``,
  ``agent.compute_loss(features, targets, prediction)``; ``configure_optimizers`` returns
  ``agent.get_optimizers()``) and, in place of ``pytorch_lightning.Trainer.fit``, the loop of
  Lightning's automatic optimisation for one optimiser (zero_grad, step's loss, backward,
  optional norm clipping, optimiser step, the scheduler stepped per ``interval``);
  ``lightning_module_class`` is the same module on the real ``pytorch_lightning`` where it is
  installed.

``install(monkeypatch, version)`` puts them (and ``helpers.navsim_loader``'s dataclasses) into
``sys.modules`` under NAVSIM's and nuPlan's module names.
"""

from __future__ import annotations

import abc
import sys
import types
from typing import Any, Dict, List, Tuple

import torch
from helpers import navsim_loader as nl

VERSIONS = ("v1.1", "v2.2")


class AbstractFeatureBuilder:
    def __init__(self) -> None:
        pass

    @abc.abstractmethod
    def get_unique_name(self) -> str: ...

    @abc.abstractmethod
    def compute_features(self, agent_input: Any) -> Dict[str, torch.Tensor]: ...


class AbstractTargetBuilder:
    def __init__(self) -> None:
        pass

    @abc.abstractmethod
    def get_unique_name(self) -> str: ...

    @abc.abstractmethod
    def compute_targets(self, scene: Any) -> Dict[str, torch.Tensor]: ...


class _AgentBase(torch.nn.Module, abc.ABC):
    @abc.abstractmethod
    def name(self) -> str: ...

    @abc.abstractmethod
    def get_sensor_config(self) -> nl.SensorConfig: ...

    @abc.abstractmethod
    def initialize(self) -> None: ...

    def forward(self, features: Dict[str, torch.Tensor]) -> Dict[str, torch.Tensor]:
        raise NotImplementedError

    def get_feature_builders(self) -> List[AbstractFeatureBuilder]:
        raise NotImplementedError("No feature builders. Agent does not support training.")

    def get_target_builders(self) -> List[AbstractTargetBuilder]:
        raise NotImplementedError("No target builders. Agent does not support training.")

    def _trajectory(self, poses: Any) -> nl.Trajectory:
        raise NotImplementedError

    def compute_trajectory(self, agent_input: nl.AgentInput) -> nl.Trajectory:
        self.eval()
        features: Dict[str, torch.Tensor] = {}
        for builder in self.get_feature_builders():
            features.update(builder.compute_features(agent_input))
        features = {k: v.unsqueeze(0) for k, v in features.items()}
        with torch.no_grad():
            predictions = self.forward(features)
            poses = predictions["trajectory"].squeeze(0).numpy()
        return self._trajectory(poses)

    def compute_loss(self, features: Dict[str, torch.Tensor], targets: Dict[str, torch.Tensor],
                     predictions: Dict[str, torch.Tensor]) -> torch.Tensor:
        raise NotImplementedError("No loss. Agent does not support training.")

    def get_optimizers(self) -> Any:
        raise NotImplementedError("No optimizers. Agent does not support training.")

    def get_training_callbacks(self) -> List[Any]:
        return []


class AbstractAgentV11(_AgentBase):
    def __init__(self, requires_scene: bool = False) -> None:
        super().__init__()
        self.requires_scene = requires_scene

    def _trajectory(self, poses: Any) -> nl.Trajectory:
        return nl.Trajectory(poses)


class AbstractAgentV22(_AgentBase):
    def __init__(self, trajectory_sampling: nl.TrajectorySampling,
                 requires_scene: bool = False) -> None:
        super().__init__()
        self.requires_scene = requires_scene
        self._trajectory_sampling = trajectory_sampling

    def _trajectory(self, poses: Any) -> nl.Trajectory:
        return nl.Trajectory(poses, self._trajectory_sampling)


class Dataset(torch.utils.data.Dataset):
    """NAVSIM's training ``Dataset`` without a cache (features and targets on the fly)."""

    def __init__(self, scene_loader: nl.SceneLoader, feature_builders: List[Any],
                 target_builders: List[Any]) -> None:
        super().__init__()
        self._scene_loader = scene_loader
        self._feature_builders = feature_builders
        self._target_builders = target_builders

    def __len__(self) -> int:
        return len(self._scene_loader)

    def __getitem__(self, idx: int) -> Tuple[Dict[str, torch.Tensor], Dict[str, torch.Tensor]]:
        scene = self._scene_loader.get_scene_from_token(self._scene_loader.tokens[idx])
        agent_input = scene.get_agent_input()
        features: Dict[str, torch.Tensor] = {}
        targets: Dict[str, torch.Tensor] = {}
        for builder in self._feature_builders:
            features.update(builder.compute_features(agent_input))
        for builder in self._target_builders:
            targets.update(builder.compute_targets(scene))
        return features, targets


class AgentLightningModule(torch.nn.Module):
    """NAVSIM's Lightning wrapper of a learnable agent (its ``_step`` without the logging)."""

    def __init__(self, agent: Any) -> None:
        super().__init__()
        self.agent = agent

    def training_step(self, batch: Tuple[Dict[str, torch.Tensor], Dict[str, torch.Tensor]],
                      batch_idx: int) -> torch.Tensor:
        features, targets = batch
        prediction = self.agent.forward(features)
        return self.agent.compute_loss(features, targets, prediction)

    def configure_optimizers(self) -> Any:
        return self.agent.get_optimizers()


def lightning_module_class() -> type:
    """NAVSIM's ``AgentLightningModule`` as a real ``pytorch_lightning.LightningModule`` (its
    ``_step`` logging ``{prefix}/loss`` on step and epoch), for when Lightning is installed."""
    import pytorch_lightning as pl

    class LightningAgentModule(pl.LightningModule):
        def __init__(self, agent: Any) -> None:
            super().__init__()
            self.agent = agent

        def _step(self, batch: Tuple[Dict[str, torch.Tensor], Dict[str, torch.Tensor]],
                  logging_prefix: str) -> torch.Tensor:
            features, targets = batch
            prediction = self.agent.forward(features)
            loss = self.agent.compute_loss(features, targets, prediction)
            self.log(f"{logging_prefix}/loss", loss, on_step=True, on_epoch=True,
                     prog_bar=True, sync_dist=True)
            return loss

        def training_step(self, batch: Any, batch_idx: int) -> torch.Tensor:
            return self._step(batch, "train")

        def validation_step(self, batch: Any, batch_idx: int) -> torch.Tensor:
            return self._step(batch, "val")

        def configure_optimizers(self) -> Any:
            return self.agent.get_optimizers()

    return LightningAgentModule


def fit(module: AgentLightningModule, loader: Any, max_steps: int,
        gradient_clip_val: float | None = None) -> List[float]:
    """Lightning's automatic optimisation for one optimiser (module docstring); the losses of
    the ``max_steps`` steps (the loader cycled)."""
    configured = module.configure_optimizers()
    if isinstance(configured, torch.optim.Optimizer):
        optimizer, scheduler, interval = configured, None, "epoch"
    else:
        optimizer = configured["optimizer"]
        scheduler_config = configured.get("lr_scheduler")
        if isinstance(scheduler_config, dict):
            scheduler, interval = scheduler_config["scheduler"], scheduler_config.get(
                "interval", "epoch")
        else:
            scheduler, interval = scheduler_config, "epoch"
    module.train()
    losses: List[float] = []
    while len(losses) < max_steps:
        for batch_idx, batch in enumerate(loader):
            optimizer.zero_grad()
            loss = module.training_step(batch, batch_idx)
            loss.backward()
            if gradient_clip_val is not None:
                torch.nn.utils.clip_grad_norm_(module.parameters(), gradient_clip_val)
            optimizer.step()
            if scheduler is not None and interval == "step":
                scheduler.step()
            losses.append(float(loss.detach()))
            if len(losses) == max_steps:
                break
        if scheduler is not None and interval == "epoch":
            scheduler.step()
    return losses


def install(monkeypatch: Any, version: str) -> None:
    """NAVSIM ``version``'s agent API (and the loader's dataclasses) under NAVSIM's and nuPlan's
    module names, for the duration of the test."""
    if version not in VERSIONS:
        raise ValueError(f"version: expected one of {VERSIONS}, got {version!r}")
    agent_class = AbstractAgentV22 if version == "v2.2" else AbstractAgentV11
    contents = {
        "navsim.agents.abstract_agent": {"AbstractAgent": agent_class},
        "navsim.common.dataclasses": {name: getattr(nl, name) for name in (
            "AgentInput", "Scene", "SensorConfig", "Trajectory", "Camera", "Cameras")},
        "navsim.planning.training.abstract_feature_target_builder": {
            "AbstractFeatureBuilder": AbstractFeatureBuilder,
            "AbstractTargetBuilder": AbstractTargetBuilder},
        "navsim.planning.training.agent_lightning_module": {
            "AgentLightningModule": AgentLightningModule},
        "nuplan.planning.simulation.trajectory.trajectory_sampling": {
            "TrajectorySampling": nl.TrajectorySampling},
    }
    for name, values in contents.items():
        parts = name.split(".")
        for end in range(1, len(parts)):
            parent = ".".join(parts[:end])
            if not isinstance(sys.modules.get(parent), types.ModuleType) or \
                    not getattr(sys.modules[parent], "__stand_in__", False):
                package = types.ModuleType(parent)
                package.__stand_in__ = True  # type: ignore[attr-defined]
                package.__path__ = []
                monkeypatch.setitem(sys.modules, parent, package)
        module = types.ModuleType(name)
        module.__dict__.update(values)
        module.__stand_in__ = True  # type: ignore[attr-defined]
        monkeypatch.setitem(sys.modules, name, module)
