"""Image backbone and neck: a torchvision ResNet and a 4-level FPN (torchvision.ops).

``CameraBackbone`` maps the V camera images of each sample to a feature pyramid of D channels at
strides 4, 8, 16 and 32 (ResNet stages C2..C5 -> FPN levels P2..P5), the input of the deformable
aggregation.

Normalisation (``PerceptionConfig.backbone_norm``, `BackboneNorm`): with pretrained weights the
batch-norm statistics and affine terms are frozen (``torchvision.ops.FrozenBatchNorm2d``, as
torchvision's detection models do): camera batches are small and highly correlated, so batch
statistics would be noise, and the ImageNet statistics are kept. From a random initialisation
(``none``) the ResNet uses trainable GroupNorm with 32 groups instead, independent of the batch
(so training and evaluation compute the same function): frozen statistics of a fresh network
(mean 0, variance 1) normalise nothing, so nothing holds the activation scale while the weights
move (camera-smoke, one real frame: FPN outputs of standard deviation ~500 after three AdamW
steps at lr 1e-3 with frozen statistics, ~5 with GroupNorm).

``channels_last=True`` runs the ResNet in the channels-last memory layout (values equal up to
floating-point summation order). It is off by default: on the shared CPU here the evidence was
mixed (a training step of camera-smoke took 0.67x as long contiguous in ``bench_perception.py
--parts train``, a bare ResNet-18 step ~1.7x shorter channels-last in a separate timing);
``--parts train`` times both layouts in one run, so a GPU user can decide from numbers.

Weights (``PerceptionConfig.backbone_weights``): ``none`` (random initialisation; tests and
CPU smoke runs), ``imagenet`` (torchvision's ``IMAGENET1K_V1`` weights enum, downloaded into the
torch hub cache on first use; a clear error where that is impossible), or the path of a local
ResNet state dict (``.pt``/``.pth`` read with ``torch.load(weights_only=True)``, or
``.safetensors``), e.g. torchvision's or mmcv's ``resnet50-19c8e357.pth``. The classifier (``fc``)
tensors of such files are ignored; every other tensor must match.
"""

from __future__ import annotations

import contextlib
import io
from collections import OrderedDict
from pathlib import Path
from typing import Any, Callable

import torch
from torch import Tensor, nn

try:
    import torchvision
    from torchvision.ops import FeaturePyramidNetwork, FrozenBatchNorm2d
except ImportError as error:  # the camera front end is an optional extra
    raise ImportError("the camera front end needs torchvision: pip install "
                      "'stabledrive[camera]' (the torchvision matching your torch)") from error

from stabledrive.config import BackboneKind, BackboneNorm

__all__ = ["BACKBONE_LEVEL_STRIDES", "CameraBackbone", "WeightsError", "backbone_parameters"]

#: Strides of the four pyramid levels with respect to the input image [px].
BACKBONE_LEVEL_STRIDES = (4, 8, 16, 32)
#: GroupNorm groups of ``BackboneNorm.GROUP_NORM`` (every ResNet width is a multiple of 32).
GROUP_NORM_GROUPS = 32

_RESNETS: dict[BackboneKind, tuple[Callable[..., torchvision.models.ResNet], Any,
                                   tuple[int, int, int, int]]] = {
    BackboneKind.RESNET18: (torchvision.models.resnet18,
                            torchvision.models.ResNet18_Weights.IMAGENET1K_V1,
                            (64, 128, 256, 512)),
    BackboneKind.RESNET34: (torchvision.models.resnet34,
                            torchvision.models.ResNet34_Weights.IMAGENET1K_V1,
                            (64, 128, 256, 512)),
    BackboneKind.RESNET50: (torchvision.models.resnet50,
                            torchvision.models.ResNet50_Weights.IMAGENET1K_V1,
                            (256, 512, 1024, 2048)),
}


class WeightsError(ValueError):
    """Backbone weights cannot be obtained or do not fit the architecture."""


def _imagenet_state_dict(kind: BackboneKind) -> dict[str, Tensor]:
    weights = _RESNETS[kind][1]
    try:
        # torch.hub announces the download on stderr; the error below says all that matters.
        with contextlib.redirect_stderr(io.StringIO()):
            state = weights.get_state_dict(progress=False, check_hash=True)
    except Exception as error:  # URLError, HTTPError, hash mismatch, disk full, ...
        raise WeightsError(
            f"perception.backbone_weights=imagenet: cannot download {weights} from "
            f"{weights.url} ({type(error).__name__}: {error}); fetch that file elsewhere and "
            "pass its path as perception.backbone_weights, or use 'none'") from None
    return dict(state)


def _local_state_dict(path: Path) -> dict[str, Tensor]:
    if not path.is_file():
        raise WeightsError(f"perception.backbone_weights: {path} is not a file (expected "
                           "'none', 'imagenet' or the path of a ResNet state dict)")
    try:
        if path.suffix == ".safetensors":
            from safetensors.torch import load_file
            state: Any = load_file(str(path))
        else:
            state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as error:
        raise WeightsError(f"perception.backbone_weights: cannot read {path} as a state dict "
                           f"({type(error).__name__}: {error})") from None
    if isinstance(state, dict) and isinstance(state.get("state_dict"), dict):
        state = state["state_dict"]  # mmcv/mmengine checkpoints nest the weights
    if not isinstance(state, dict) or not all(isinstance(v, Tensor) for v in state.values()):
        raise WeightsError(f"perception.backbone_weights: {path} holds no name -> tensor dict")
    return {name.removeprefix("backbone."): tensor for name, tensor in state.items()}


def _load_resnet_weights(resnet: nn.Module, state: dict[str, Tensor], source: str,
                         norm: BackboneNorm) -> None:
    state = {k: v for k, v in state.items()
             if not k.startswith("fc.") and not k.endswith("num_batches_tracked")}
    target = {k: v for k, v in resnet.state_dict().items() if not k.startswith("fc.")}
    missing = sorted(set(target) - set(state))
    unknown = sorted(set(state) - set(target))
    shapes = sorted(k for k in set(target) & set(state) if target[k].shape != state[k].shape)
    if missing or unknown or shapes:
        raise WeightsError(f"perception.backbone_weights={source}: does not fit the backbone "
                           f"(ResNet with {norm.value} layers): "
                           f"{len(missing)} missing {missing[:5]}, {len(unknown)} unknown "
                           f"{unknown[:5]}, {len(shapes)} of another shape {shapes[:5]}")
    resnet.load_state_dict(state, strict=False)


def _group_norm(num_channels: int) -> nn.GroupNorm:
    return nn.GroupNorm(GROUP_NORM_GROUPS, num_channels)


class CameraBackbone(nn.Module):
    """ResNet stages C2..C5 + FPN: camera images -> a 4-level pyramid of D channels.

    Args:
        kind: resnet18, resnet34 or resnet50.
        channels: D, the FPN output width.
        weights: ``"none"``, ``"imagenet"`` or the path of a local ResNet state dict.
        norm: the normalisation layers, ``frozen_bn`` or ``group_norm`` (``auto``: decided by
            ``weights``; pass the config's ``resolved_backbone_norm`` when the weights given
            here are not the ones the model was configured with, e.g. before loading a
            checkpoint).
        channels_last: run the ResNet in the channels-last layout (module docstring).

    Input ``images`` (B, V, 3, H, W) float32, ImageNet-normalised; output 4 tensors
    (B, V, D, ceil(H / s), ceil(W / s)) for s in `BACKBONE_LEVEL_STRIDES`.
    """

    def __init__(self, kind: BackboneKind, channels: int, weights: str = "none",
                 norm: BackboneNorm = BackboneNorm.AUTO, channels_last: bool = False) -> None:
        super().__init__()
        build, _, stage_channels = _RESNETS[kind]
        if norm == BackboneNorm.AUTO:
            norm = BackboneNorm.GROUP_NORM if weights == "none" else BackboneNorm.FROZEN_BN
        if norm == BackboneNorm.GROUP_NORM:
            resnet = build(weights=None, norm_layer=_group_norm)
        else:
            resnet = build(weights=None, norm_layer=FrozenBatchNorm2d)
        self.norm = norm
        self.channels_last = channels_last
        if weights == "imagenet":
            _load_resnet_weights(resnet, _imagenet_state_dict(kind), "imagenet", norm)
        elif weights != "none":
            _load_resnet_weights(resnet, _local_state_dict(Path(weights)), weights, norm)
        self.stem = nn.Sequential(resnet.conv1, resnet.bn1, resnet.relu, resnet.maxpool)
        self.stages = nn.ModuleList([resnet.layer1, resnet.layer2, resnet.layer3, resnet.layer4])
        self.neck = FeaturePyramidNetwork(list(stage_channels), channels)
        self.channels = channels

    def resnet_features(self, images: Tensor) -> OrderedDict[str, Tensor]:
        """(B*V, 3, H, W) images -> the ResNet stages ``c2``..``c5`` (B*V, C_l, H_l, W_l)."""
        x = images
        if self.channels_last:
            x = x.contiguous(memory_format=torch.channels_last)
        x = self.stem(x)  # (B*V, 64, H/4, W/4)
        stages: OrderedDict[str, Tensor] = OrderedDict()
        for index, stage in enumerate(self.stages):
            x = stage(x)
            stages[f"c{index + 2}"] = x
        return stages

    def forward(self, images: Tensor) -> list[Tensor]:
        B, V = images.shape[:2]
        pyramid = self.neck(self.resnet_features(images.flatten(0, 1)))  # 4 x (B*V, D, H_l, W_l)
        return [level.unflatten(0, (B, V)) for level in pyramid.values()]


def backbone_parameters(module: nn.Module) -> tuple[list[nn.Parameter], list[nn.Parameter]]:
    """(ResNet parameters, the rest) of a module holding a `CameraBackbone` somewhere.

    The ResNet stages train at ``perception.backbone_lr_mult`` times the learning rate (the
    paper: x 0.1); the FPN neck and everything else at the full rate.
    """
    resnet_ids: set[int] = set()
    for sub in module.modules():
        if isinstance(sub, CameraBackbone):
            resnet_ids |= {id(p) for part in (sub.stem, sub.stages) for p in part.parameters()}
    resnet = [p for p in module.parameters() if id(p) in resnet_ids]
    rest = [p for p in module.parameters() if id(p) not in resnet_ids]
    return resnet, rest
