"""Every configuration dataclass of stabledrive, the named presets and typed overrides.

Each module receives its own sub-config (``SceneEncoder(cfg.model)``), never the root. Configs
are frozen; cross-field checks live in ``__post_init__`` and name both fields.

    base.py        check_positive, to_dict / from_dict (the JSON form), replace
    data.py        DatasetConfig (the nuScenes release), DataConfig (the planning records)
    model.py       the planner, its memory and the training-only scaffold
    perception.py  the camera front end; map_head.py its online map head
    train.py       losses, optimiser, one training run
    protocol.py    evaluation, LT-nuScenes curation, reproduce budgets
    root.py        StableDriveConfig, one section per component
    presets.py     the named presets, complete in themselves
    overrides.py   section.field=value overrides and nested mappings
    files.py       --config FILE (JSON or YAML) over a preset
"""

from stabledrive.config.base import check_positive, from_dict, replace, to_dict
from stabledrive.config.data import DataConfig, DatasetConfig
from stabledrive.config.files import read_config_file, resolve_config, with_config_file
from stabledrive.config.map_head import MapHeadConfig, MapLossConfig
from stabledrive.config.model import (MambaConfig, MemoryKind, ModelConfig, NormStyle,
                                      Perception, PlanPrior, ScaffoldConfig)
from stabledrive.config.overrides import with_mapping, with_overrides
from stabledrive.config.perception import (BackboneKind, BackboneNorm, CameraArchitecture,
                                           CameraInputConfig,
                                           DetectionLossConfig, DetectorConfig,
                                           PerceptionConfig)
from stabledrive.config.presets import (CAMERA_LEARN, CAMERA_SMOKE, MINI_CPU, MINI_CPU_FULL,
                                        NUSCENES_FULL, NUSCENES_FULL_CAMERA, PRESETS,
                                        get_preset)
from stabledrive.config.protocol import EvalConfig, LTConfig, ReproduceConfig
from stabledrive.config.root import StableDriveConfig
from stabledrive.config.train import LossConfig, OptimConfig, Precision, TrainConfig

__all__ = [
    "BackboneKind", "BackboneNorm", "CAMERA_LEARN", "CAMERA_SMOKE", "CameraArchitecture",
    "CameraInputConfig",
    "DataConfig", "DatasetConfig", "DetectionLossConfig", "DetectorConfig", "EvalConfig",
    "LTConfig", "LossConfig", "MINI_CPU", "MINI_CPU_FULL", "MambaConfig", "MapHeadConfig",
    "MapLossConfig",
    "MemoryKind", "ModelConfig", "NUSCENES_FULL", "NUSCENES_FULL_CAMERA", "NormStyle",
    "OptimConfig", "PRESETS", "Perception", "PerceptionConfig", "PlanPrior", "Precision",
    "ReproduceConfig", "ScaffoldConfig", "StableDriveConfig", "TrainConfig", "check_positive",
    "from_dict", "get_preset", "read_config_file", "replace", "resolve_config", "to_dict",
    "with_config_file", "with_mapping", "with_overrides",
]
