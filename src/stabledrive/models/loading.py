"""The one way to build a model from a stabledrive checkpoint (a path or a loaded dict).

Every model is rebuilt from the checkpoint's saved config and loaded ``strict=True``:

    load_planner                 a deployable planner of either perception (``CyclePlanner``)
    checkpoint_perception        which planner a checkpoint holds (oracle or camera)
    camera_planner_from_state_dict   a ``CameraPlanner`` from its state dict
    perception_from_checkpoint   the camera front end (``CameraPerception``) of a perception run
    detector_from_checkpoint     backbone + detector (``CameraDetector``)
    load_perception_weights      a checkpoint's front-end tensors into a camera module, by name
    camera_state_tensors / camera_state_from   the carried ``CameraState`` as a checkpoint
                                 stores it, and back

Camera modules are imported where they are built (the camera front end needs torchvision, an
optional extra), so the oracle path (the NAVSIM agent's) imports none of them.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import fields
from pathlib import Path
from typing import TYPE_CHECKING, Any, NamedTuple, Optional, Union

import torch
from torch import Tensor, nn

from stabledrive.checkpoint import (CheckpointError, Stage, check_state_dict_fits,
                                    load_checkpoint)
from stabledrive.config import (CameraArchitecture, DataConfig, EvalConfig, MemoryKind,
                               ModelConfig,
                               Perception, PerceptionConfig, ScaffoldConfig, StableDriveConfig,
                               from_dict)
from stabledrive.config.sparsedrive import SparseDriveConfig
from stabledrive.models.planner import OracleCyclePlanner, Planner
from stabledrive.models.protocol import CyclePlanner

if TYPE_CHECKING:
    from stabledrive.models.camera_planner import CameraPlanner
    from stabledrive.models.perception.detector import CameraDetector
    from stabledrive.models.perception.front_end import CameraPerception, CameraState

__all__ = ["CAMERA_PREFIXES", "PERCEPTION_CHECKPOINT_NOTE", "PERCEPTION_PARTS",
           "LoadedPlanner", "camera_planner_from_state_dict",
           "camera_state_from", "camera_state_tensors", "checkpoint_config", "checkpoint_label",
           "checkpoint_perception", "detector_from_checkpoint", "front_end_tensors",
           "load_perception_weights", "load_planner", "open_checkpoint",
           "is_perception_checkpoint", "perception_from_checkpoint"]

#: State-dict names that only a camera planner has (its perception parts): the compact front
#: end's, and SparseDrive-S's (upstream's names).
CAMERA_PREFIXES = ("backbone.", "detector.", "map_head.", "ego_instance.", "img_backbone.",
                   "head.det_head.")
#: The camera front end's submodules, named as in `CameraPerception` and `CameraPlanner`.
PERCEPTION_PARTS = ("backbone", "detector", "map_head")
#: Checkpoints written before the map head held ``perception.backbone.*`` and
#: ``perception.detector.*``; they still load (their map head stays at initialisation).
_LEGACY_PREFIX = "perception."

Checkpoint = Union[str, Path, dict]


class LoadedPlanner(NamedTuple):
    """A deployable planner, its config and the checkpoint it came from.

    Attributes:
        planner: the planner behind the planning-cycle protocol (``planner.model`` is the
            ``Planner`` or ``CameraPlanner`` module, in eval mode).
        config: the checkpoint's resolved config.
        checkpoint: the loaded checkpoint dict.
    """

    planner: CyclePlanner[Any]
    config: StableDriveConfig
    checkpoint: dict


#: What a perception-stage checkpoint is, and what takes it (every loader's refusal says it).
PERCEPTION_CHECKPOINT_NOTE = (
    "a perception-stage checkpoint (camera backbone, detector and map head; no planner): "
    "`stabledrive eval --checkpoint` scores its detection and map, and the camera planner's "
    "'base' stage starts from it (`train --stage base --preset camera-smoke --init FILE`)")


def is_perception_checkpoint(checkpoint: Checkpoint) -> bool:
    """Whether ``checkpoint`` (a path or loaded dict) is a perception-stage checkpoint."""
    return open_checkpoint(checkpoint).get("stage") == Stage.PERCEPTION.value


def checkpoint_label(checkpoint: Checkpoint) -> str:
    """How messages name ``checkpoint``: ``checkpoint PATH`` (or ``checkpoint`` for a dict)."""
    return "checkpoint" if isinstance(checkpoint, dict) else f"checkpoint {checkpoint}"


def open_checkpoint(checkpoint: Checkpoint, map_location: str = "cpu") -> dict:
    """The checkpoint dict (loaded with ``weights_only=True`` when given a path).

    Raises:
        ValueError: it has no config or no planner weights.
    """
    ckpt = checkpoint if isinstance(checkpoint, dict) else load_checkpoint(checkpoint,
                                                                            map_location)
    if "config" not in ckpt or "planner" not in ckpt:
        raise ValueError(f"{checkpoint_label(checkpoint)}: not a stabledrive checkpoint with a "
                         "config and planner weights")
    return ckpt


def imported_sparsedrive_config(section: dict[str, Any]) -> StableDriveConfig:
    """The config an imported SparseDrive checkpoint (``ckpt import --from sparsedrive``: only
    a ``sparsedrive`` section) runs with: the SparseDrive planner without memory (upstream's
    forward), its planner fields and the data horizon from the head, the image pipeline at
    upstream's 704 x 256."""
    sparsedrive = from_dict(SparseDriveConfig, section, ".sparsedrive")
    motion = sparsedrive.motion
    model = ModelConfig(perception=Perception.CAMERA, memory=MemoryKind.NONE, history_frames=1,
                        d_model=sparsedrive.embed_dims, num_modes=motion.ego_modes,
                        num_commands=motion.num_commands, horizon_steps=motion.ego_steps,
                        agent_modes=motion.agent_modes)
    return StableDriveConfig(
        data=DataConfig(horizon_steps=motion.ego_steps), model=model,
        eval=EvalConfig(horizon_steps=min(motion.ego_steps, EvalConfig().horizon_steps)),
        scaffold=ScaffoldConfig(d_model=sparsedrive.embed_dims),
        perception=PerceptionConfig(architecture=CameraArchitecture.SPARSEDRIVE),
        sparsedrive=sparsedrive)


def checkpoint_config(checkpoint: Checkpoint, ckpt: Optional[dict] = None) -> StableDriveConfig:
    """The resolved config a checkpoint saved (``ckpt``: it, loaded).

    Raises:
        CheckpointError: the saved config has a field of the wrong type, an unknown key or an
            invalid value (one line naming the checkpoint and the field).
    """
    ckpt = open_checkpoint(checkpoint) if ckpt is None else ckpt
    try:
        if "model" not in ckpt["config"] and "sparsedrive" in ckpt["config"]:
            return imported_sparsedrive_config(ckpt["config"]["sparsedrive"])
        return StableDriveConfig.from_dict(ckpt["config"])
    except (ValueError, TypeError) as error:
        raise CheckpointError(f"{checkpoint_label(checkpoint)}: its saved config is not one "
                              f"this version reads: {error}") from None


def checkpoint_perception(checkpoint: Checkpoint, ckpt: Optional[dict] = None) -> Perception:
    """``oracle`` or ``camera``: which planner a checkpoint holds (``ckpt``: it, loaded).

    Raises:
        CheckpointError: its config's ``model.perception`` and its weights disagree.
    """
    ckpt = open_checkpoint(checkpoint) if ckpt is None else ckpt
    if ckpt.get("stage") == Stage.PERCEPTION.value:
        raise CheckpointError(f"{checkpoint_label(checkpoint)}: {PERCEPTION_CHECKPOINT_NOTE}")
    cfg = checkpoint_config(checkpoint, ckpt)
    camera_weights = any(name.startswith(CAMERA_PREFIXES) for name in ckpt["planner"])
    said = cfg.model.perception
    label = checkpoint_label(checkpoint)
    if said == Perception.CAMERA and not camera_weights:
        raise CheckpointError(f"{label}: its config says model.perception=camera but its "
                              "weights are an oracle planner's (no backbone.* / detector.* / "
                              "map_head.* tensors)")
    if said == Perception.ORACLE and camera_weights:
        raise CheckpointError(f"{label}: its config says model.perception=oracle but its "
                              "weights are a camera planner's (backbone.* / detector.* / "
                              "map_head.* tensors); a camera checkpoint is evaluated with its "
                              "own config, model.perception=camera")
    return said


def load_planner(checkpoint: Checkpoint, map_location: str = "cpu",
                 perception: Optional[Perception] = None,
                 ckpt: Optional[dict] = None) -> LoadedPlanner:
    """The deployable planner of a checkpoint (oracle or camera, as its config says).

    Args:
        checkpoint: a checkpoint path or loaded dict.
        map_location: where its tensors are loaded.
        perception: the kind the caller can run (None: either).
        ckpt: ``checkpoint`` already loaded (`open_checkpoint`): its file is not read again,
            and messages still name it.

    Raises:
        CheckpointError: it holds the other kind than ``perception``, its config and weights
            disagree, or its tensors do not fit its config's planner (one line each).
    """
    ckpt = open_checkpoint(checkpoint, map_location) if ckpt is None else ckpt
    kind = checkpoint_perception(checkpoint, ckpt)
    label = checkpoint_label(checkpoint)
    if perception is not None and kind != perception:
        if kind == Perception.CAMERA:
            raise CheckpointError(f"{label} is a camera planner (model.perception=camera); "
                                  "this path runs oracle planners only")
        raise CheckpointError(f"{label} is an oracle planner (model.perception=oracle, no "
                              "camera front end); the camera path needs a camera checkpoint "
                              "(train with --set model.perception=camera)")
    cfg = checkpoint_config(checkpoint, ckpt)
    planner: CyclePlanner[Any]
    if cfg.uses_sparsedrive:
        from stabledrive.models.sparsedrive.planner import (SparseDriveCyclePlanner,
                                                            SparseDrivePlanner)

        model = SparseDrivePlanner(cfg.sparsedrive, cfg.model)
        check_state_dict_fits(model.state_dict(), ckpt["planner"], label)
        model.load_state_dict(ckpt["planner"], strict=True)
        planner = SparseDriveCyclePlanner(model.eval(), cfg.perception.images)
    elif kind == Perception.CAMERA:
        from stabledrive.models.camera_planner import CameraCyclePlanner

        planner = CameraCyclePlanner(camera_planner_from_state_dict(cfg, ckpt["planner"],
                                                                    label).eval())
    else:
        planner = OracleCyclePlanner(Planner.from_state_dict(cfg.model, ckpt["planner"],
                                                             label).eval())
    return LoadedPlanner(planner, cfg, ckpt)


def camera_planner_from_state_dict(cfg: StableDriveConfig, state_dict: dict,
                                   source: str = "camera planner state dict") -> CameraPlanner:
    """A ``CameraPlanner`` of ``cfg`` with the anchors and weights of ``state_dict``
    (``strict=True``; no backbone weights are fetched).

    Raises:
        CheckpointError: the tensors do not fit the planner of ``cfg`` (one line naming
            ``source``: `check_state_dict_fits`).
    """
    from stabledrive.models.camera_planner import CameraPlanner

    anchors = {}
    for key in ("planner.anchors", "detector.bank.anchors", "map_head.anchors"):
        if key not in state_dict:
            raise CheckpointError(f"{source}: no {key!r} entry")
        anchors[key] = state_dict[key]
    planner = CameraPlanner(cfg.model, cfg.perception, anchors["planner.anchors"],
                            anchors["detector.bank.anchors"], anchors["map_head.anchors"],
                            max_gap_s=cfg.data.max_continuity_gap_s,
                            load_backbone_weights=False)
    check_state_dict_fits(planner.state_dict(), state_dict, source)
    planner.load_state_dict(state_dict, strict=True)
    return planner


def front_end_tensors(checkpoint: dict[str, Any]) -> dict[str, Tensor]:
    """The checkpoint's ``backbone.*`` / ``detector.*`` / ``map_head.*`` tensors (legacy
    ``perception.``-prefixed names unprefixed)."""
    state = {}
    for name, tensor in checkpoint["planner"].items():
        name = name[len(_LEGACY_PREFIX):] if name.startswith(_LEGACY_PREFIX) else name
        if name.partition(".")[0] in PERCEPTION_PARTS:
            state[name] = tensor
    return state


def load_perception_weights(module: nn.Module, checkpoint: dict[str, Any],
                            parts: Sequence[str] = PERCEPTION_PARTS) -> int:
    """Load the front-end tensors of a checkpoint into ``module`` (a `CameraPerception`,
    `CameraPlanner` or, with ``parts=("backbone", "detector")``, a `CameraDetector`): each of
    ``parts`` strictly, by name. A checkpoint without map head tensors (written before the map
    head) leaves ``map_head`` at initialisation. Returns the number of tensors loaded.

    Raises:
        CheckpointError: the checkpoint has no backbone or detector tensors, or a part's tensors
            do not fit (`check_state_dict_fits`: one line).
    """
    state = front_end_tensors(checkpoint)
    loaded = 0
    for part in parts:
        prefix = f"{part}."
        tensors = {name[len(prefix):]: t for name, t in state.items() if name.startswith(prefix)}
        if not tensors:
            if part == "map_head":
                continue
            raise CheckpointError(f"checkpoint of stage {checkpoint.get('stage')!r} has no "
                                  f"'{prefix}*' tensors (not a camera checkpoint)")
        target = getattr(module, part)
        check_state_dict_fits(target.state_dict(), tensors,
                              f"{part} of the checkpoint of stage {checkpoint.get('stage')!r}")
        target.load_state_dict(tensors, strict=True)
        loaded += len(tensors)
    return loaded


def front_end_anchors(checkpoint: dict[str, Any], name: str) -> Tensor:
    """The anchor tensor ``name`` (``detector.bank.anchors``, ``map_head.anchors``) of a camera
    checkpoint.

    Raises:
        CheckpointError: the checkpoint has none.
    """
    anchors = front_end_tensors(checkpoint).get(name)
    if anchors is None:
        raise CheckpointError(f"checkpoint of stage {checkpoint.get('stage')!r} has no {name!r}")
    return anchors


def detector_from_checkpoint(checkpoint: dict[str, Any]) -> CameraDetector:
    """Rebuild the `CameraDetector` (backbone + detector) of a perception or camera planner
    checkpoint (its config and weights)."""
    from stabledrive.models.perception.detector import CameraDetector

    cfg = StableDriveConfig.from_dict(checkpoint["config"])
    model = CameraDetector(cfg.perception, front_end_anchors(checkpoint, "detector.bank.anchors"),
                           max_gap_s=cfg.data.max_continuity_gap_s, load_backbone_weights=False)
    load_perception_weights(model, checkpoint, parts=("backbone", "detector"))
    return model


def perception_from_checkpoint(checkpoint: dict[str, Any],
                               with_heatmap: bool = True) -> CameraPerception:
    """Rebuild the `CameraPerception` of a perception checkpoint (its config and weights), or
    the front end of a camera planner's with ``with_heatmap=False``: without the training-only
    heatmap head, which inference does not need (and a planner checkpoint does not hold)."""
    from stabledrive.models.perception.front_end import CameraPerception

    cfg = StableDriveConfig.from_dict(checkpoint["config"])
    model = CameraPerception(cfg.perception,
                             front_end_anchors(checkpoint, "detector.bank.anchors"),
                             front_end_anchors(checkpoint, "map_head.anchors"),
                             max_gap_s=cfg.data.max_continuity_gap_s, load_backbone_weights=False,
                             with_heatmap=with_heatmap and cfg.perception.loss.heatmap_weight > 0)
    load_perception_weights(model, checkpoint)
    if model.heatmap is not None:
        model.heatmap.load_state_dict({name[len("heatmap."):]: tensor for name, tensor
                                       in checkpoint["planner"].items()
                                       if name.startswith("heatmap.")}, strict=True)
    return model


def _state_tensors(state: Any) -> dict[str, Tensor]:
    return {f.name: getattr(state, f.name).detach().cpu() for f in fields(state)}


def camera_state_tensors(state: CameraState) -> dict[str, dict[str, Tensor]]:
    """The tensors of a `CameraState` as a checkpoint stores them ("state": the detector's,
    "map_state": the map head's)."""
    return {"state": _state_tensors(state.detection), "map_state": _state_tensors(state.map)}


def camera_state_from(data: dict[str, Any], device: torch.device) -> CameraState:
    """The `CameraState` of a checkpoint's per-rank "data" (`camera_state_tensors`)."""
    from stabledrive.models.perception.front_end import CameraState
    from stabledrive.models.perception.map_head import MapState
    from stabledrive.models.perception.state import PerceptionState

    return CameraState(PerceptionState(**data["state"]),
                       MapState(**data["map_state"])).to(device)
