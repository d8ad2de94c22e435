"""Golden reference data from the real upstream SparseDrive model code (issue #24 item 6).

Runs swc-17/SparseDrive's own model classes (imported at run time from ``--sparsedrive-repo``; no
upstream code is copied here) on CPU in fp32 with ``use_deformable_func=False`` and writes:

- ``stage1_state_shapes.json`` / ``stage2_state_shapes.json``: every state-dict key (parameters and
  buffers) of the paper-size models built from ``projects/configs/sparsedrive_small_stage{1,2}.py``,
  with its shape and dtype;
- ``reduced_stage2.pth``: the seeded weights of the reduced model of ``tests/data/sparsedrive/
  README.md`` in mmcv checkpoint layout (``{"state_dict": ..., "meta": ...}``);
- ``reduced_stage2_outputs.npz`` + ``reduced_stage2_outputs.json``: the reduced model's inputs
  (metas, sha256 of the image tensor) and its raw and post-processed outputs on scene-0916
  keyframes 0, 1, 2 fed in sequence, with the temporal instance bank / queue state after each;
- ``reduced_stage2_train.npz`` + ``.json``: the loss terms and a few gradient norms of one
  ``forward_train`` on frame 0.

The environment it was run in (mmcv 1.7.2 lite, mmdet 2.28.2, torch 2.14.1) and the two run-time
substitutions it needs are described in ``tests/data/sparsedrive/README.md``. Command (from the
stabledrive repository root)::

    python3 -m venv /work/venv-upstream && . /work/venv-upstream/bin/activate
    pip install torch==2.14.1 torchvision==0.29.1 "setuptools<70" wheel
    MMCV_WITH_OPS=0 pip install --no-build-isolation mmcv==1.7.2 mmdet==2.28.2
    pip install opencv-python-headless einops nuscenes-devkit scipy
    git clone https://github.com/swc-17/SparseDrive /work/upstream/SparseDrive  # at ec0225d
    PYTHONPATH=src OMP_NUM_THREADS=1 /work/venv-upstream/bin/python scripts/sparsedrive_golden.py \
        --sparsedrive-repo /work/upstream/SparseDrive --out tests/data/sparsedrive

This script is a tool, not part of the package: nothing in ``src/`` or ``tests/`` imports it.
"""

from __future__ import annotations

import argparse
import copy
import hashlib
import json
import logging
import sys
import tempfile
import types
from collections import OrderedDict
from pathlib import Path
from typing import Any, Dict, List

import numpy as np
import torch

STANDINS = Path(__file__).resolve().parent / "sparsedrive_standins"
PLUGIN = "projects.mmdet3d_plugin"


def install_upstream_imports(sparsedrive_repo: Path) -> Dict[str, Any]:
    """Make ``projects.mmdet3d_plugin.models`` importable from the upstream checkout.

    The plugin's package ``__init__`` files also import the dataset/evaluation code (mmdet3d,
    nuscenes-devkit); they are skipped by registering the two parent packages as bare packages
    whose ``__path__`` points into the checkout, so only the model code is executed. The compiled
    ``deformable_aggregation_ext`` is replaced by an empty module (only
    ``use_deformable_func=False`` is used); ``flash_attn`` and ``mmcv.ops`` come from
    ``scripts/sparsedrive_standins`` (import names only).

    Returns:
        The upstream modules the script patches or calls, by short name.
    """
    sys.path.insert(0, str(STANDINS))
    sys.path.insert(0, str(sparsedrive_repo))
    for name, folder in [
        ("projects", "projects"),
        (PLUGIN, "projects/mmdet3d_plugin"),
        (f"{PLUGIN}.datasets", "projects/mmdet3d_plugin/datasets"),
    ]:
        package = types.ModuleType(name)
        package.__path__ = [str(sparsedrive_repo / folder)]
        sys.modules[name] = package
    sys.modules[f"{PLUGIN}.ops.deformable_aggregation_ext"] = types.ModuleType(
        f"{PLUGIN}.ops.deformable_aggregation_ext"
    )
    import importlib

    importlib.import_module("mmcv_ops").install()

    modules = {
        "models": importlib.import_module(f"{PLUGIN}.models"),
        "attention": importlib.import_module(f"{PLUGIN}.models.attention"),
        "instance_queue": importlib.import_module(f"{PLUGIN}.models.motion.instance_queue"),
        "ops": importlib.import_module(f"{PLUGIN}.ops"),
        "motion_head": importlib.import_module(f"{PLUGIN}.models.motion.motion_planning_head"),
    }
    patch_cpu_attention(modules["attention"])
    patch_ego_feature_map_format(modules["instance_queue"], modules["ops"])
    return modules


def exact_attention(
    self: Any, q: torch.Tensor, kv: torch.Tensor, causal: bool = False, key_padding_mask: Any = None
) -> Any:
    """Exact fp32 softmax attention with the call signature of upstream's ``FlashAttention``.

    Upstream's ``FlashAttention.forward`` casts to fp16 and calls the CUDA-only flash-attn kernel
    (it asserts ``is_cuda``); the reference semantics used here is the exact scaled-dot-product
    attention that kernel approximates: ``softmax(q k^T / sqrt(d)) v`` per head, no mask.

    Args:
        q: (B, T, H, D) queries after the input projection.
        kv: (B, S, 2, H, D) keys and values after the input projection.

    Returns:
        ((B, T, H, D) attention output, None).
    """
    if causal or key_padding_mask is not None:
        raise NotImplementedError("masked flash attention is not used by the SparseDrive configs")
    scale = self.softmax_scale if self.softmax_scale is not None else q.shape[-1] ** -0.5
    key, value = kv[:, :, 0], kv[:, :, 1]
    logits = torch.einsum("bthd,bshd->bhts", q, key) * scale
    weights = torch.nn.functional.dropout(
        logits.softmax(dim=-1), self.dropout_p if self.training else 0.0
    )
    return torch.einsum("bhts,bshd->bthd", weights, value), None


def patch_cpu_attention(attention_module: Any) -> None:
    """Run upstream's ``FlashAttention`` core as exact fp32 attention (``exact_attention``)."""
    attention_module.FlashAttention.forward = exact_attention


def patch_ego_feature_map_format(instance_queue_module: Any, ops_module: Any) -> None:
    """Let the motion head's ego feature read the ``use_deformable_func=False`` feature maps.

    Upstream's ``InstanceQueue.prepare_planning`` always calls ``feature_maps_format(maps,
    inverse=True)``, which only accepts the flattened layout of the compiled path; on the
    ``use_deformable_func=False`` path the maps are a list of (B, N_cam, C, H, W) tensors and the
    call fails. This wraps the module's name so that a list is first flattened with upstream's own
    ``feature_maps_format`` and then inverted by it (a pure reshape round trip): the ego feature is
    then the last FPN level of camera 0, exactly as on the compiled path.
    """
    upstream_format = ops_module.feature_maps_format

    def format_either_layout(feature_maps: Any, inverse: bool = False) -> Any:
        if inverse and isinstance(feature_maps, list) and feature_maps[0].dim() == 5:
            feature_maps = upstream_format(feature_maps)
        return upstream_format(feature_maps, inverse=inverse)

    instance_queue_module.feature_maps_format = format_either_layout


def patch_sine_embedding_width(motion_head_module: Any, embed_dims: int) -> None:
    """Make the motion head's mode-query sine embedding ``embed_dims`` wide (reduced model only).

    ``MotionPlanningHead.forward`` calls ``gen_sineembed_for_position(anchor_end_point)`` with the
    default ``hidden_dim=256``, which equals ``embed_dims`` only at the paper size; its
    ``motion_anchor_encoder`` / ``plan_anchor_encoder`` take ``embed_dims`` inputs, so any other
    width fails. The reduced model passes ``hidden_dim=embed_dims`` (identical at 256).
    """
    upstream_embedding = motion_head_module.gen_sineembed_for_position

    def embedding_of_model_width(pos_tensor: torch.Tensor, hidden_dim: int = embed_dims) -> Any:
        return upstream_embedding(pos_tensor, hidden_dim=hidden_dim)

    motion_head_module.gen_sineembed_for_position = embedding_of_model_width


def set_everywhere(config: Any, key: str, value: Any) -> None:
    """Set ``key`` to ``value`` in every (nested) dict of ``config`` that has it."""
    if isinstance(config, dict):
        if key in config:
            config[key] = value
        for item in config.values():
            set_everywhere(item, key, value)
    elif isinstance(config, (list, tuple)):
        for item in config:
            set_everywhere(item, key, value)


def anchor_files(folder: Path, model_config: Dict[str, Any], seed: int,
                 plan_anchor_steps: int | None = None) -> None:
    """Replace the k-means anchor files of the config (absent from the repository) by seeded arrays.

    Shapes as upstream's ``tools/kmeans`` writes them: detection (num_anchor, 11) boxes
    [x, y, z, log w, log l, log h, sin yaw, cos yaw, vx, vy, vz]; map (num_anchor, num_sample, 2)
    polylines in the roi; motion (num_classes, fut_mode, fut_ts, 2) and plan (3, ego_fut_mode,
    ego_fut_ts, 2) cumulative positions. Metres, LIDAR_TOP frame (x right, y forward).
    ``plan_anchor_steps`` overrides ego_fut_ts for the plan anchors (the 6 s config loads the
    6-step ``kmeans_plan_6.npy``).
    """
    generator = np.random.default_rng(seed)
    head = model_config["head"]
    det_bank = head["det_head"]["instance_bank"]
    count = det_bank["num_anchor"]
    det = np.zeros((count, 11), dtype=np.float32)
    det[:, 0:2] = generator.uniform(-40.0, 40.0, (count, 2))
    # A fifth of the anchors near the ego, so that planned trajectories can collide with agents.
    det[: count // 5, 0:2] = generator.uniform(-8.0, 8.0, (count // 5, 2))
    det[:, 2] = generator.uniform(-2.0, 1.0, count)
    det[:, 3:6] = np.log(generator.uniform(0.5, 4.0, (count, 3)))
    yaw = generator.uniform(-np.pi, np.pi, count)
    det[:, 6], det[:, 7] = np.sin(yaw), np.cos(yaw)
    det_bank["anchor"] = det
    map_head = head["map_head"]
    map_bank = map_head["instance_bank"]
    num_sample = map_head["anchor_encoder"]["num_sample"]
    start = generator.uniform([-15.0, -30.0], [15.0, 30.0], (map_bank["num_anchor"], 1, 2))
    direction = generator.normal(size=(map_bank["num_anchor"], 1, 2))
    direction /= np.linalg.norm(direction, axis=-1, keepdims=True)
    steps = np.linspace(0.0, 8.0, num_sample)[None, :, None]
    map_bank["anchor"] = (start + direction * steps).astype(np.float32)
    if "motion_plan_head" in head:
        motion = head["motion_plan_head"]
        num_classes = head["det_head"]["refine_layer"]["num_cls"]
        shapes = {
            "motion_anchor": (num_classes, motion["fut_mode"], motion["fut_ts"], 2),
            "plan_anchor": (3, motion["ego_fut_mode"], plan_anchor_steps or motion["ego_fut_ts"],
                            2),
        }
        for key, shape in shapes.items():
            speed = generator.uniform(-1.0, 6.0, shape[:-2] + (1, 2)).astype(np.float32)
            steps_ahead = np.arange(1, shape[-2] + 1, dtype=np.float32)[:, None] * 0.5
            positions = speed * steps_ahead
            path = folder / f"{key}.npy"
            np.save(path, positions.astype(np.float32))
            motion[key] = str(path)


def load_config(sparsedrive_repo: Path, stage: int) -> Dict[str, Any]:
    """The ``model`` dict of ``sparsedrive_small_stage{stage}.py``: CPU path, no pretrained."""
    from mmcv import Config

    config = Config.fromfile(
        str(sparsedrive_repo / f"projects/configs/sparsedrive_small_stage{stage}.py")
    )
    model = config.to_dict()["model"]
    set_everywhere(model, "use_deformable_func", False)
    model["img_backbone"]["pretrained"] = None
    model["img_backbone"]["with_cp"] = False
    return model


def build_model(model_config: Dict[str, Any], folder: Path, seed: int,
                plan_anchor_steps: int | None = None) -> torch.nn.Module:
    """Build upstream's ``SparseDrive`` from a model dict, anchors seeded, ``init_weights`` run."""
    from mmdet.models import build_detector

    model_config = copy.deepcopy(model_config)
    anchor_files(folder, model_config, seed, plan_anchor_steps)
    torch.manual_seed(seed)
    model = build_detector(model_config)
    logging.getLogger("mmcv").setLevel(logging.WARNING)  # one INFO line per tensor otherwise
    model.init_weights()
    return model


def state_shapes(model: torch.nn.Module) -> Dict[str, Dict[str, Any]]:
    """``{key: {"shape": [...], "dtype": "float32", "parameter": bool}}`` of the state dict."""
    parameter_names = {name for name, _ in model.named_parameters()}
    return {
        key: {
            "shape": list(value.shape),
            "dtype": str(value.dtype).replace("torch.", ""),
            "parameter": key in parameter_names,
        }
        for key, value in model.state_dict().items()
    }


def write_json(path: Path, payload: Any) -> None:
    """Write ``payload`` as indented JSON."""
    path.write_text(json.dumps(payload, indent=1, sort_keys=False) + "\n")


def paper_size_shapes(sparsedrive_repo: Path, out: Path, work: Path) -> None:
    """Write ``stage{1,2}_state_shapes.json`` of the paper-size models."""
    for stage in (1, 2):
        model = build_model(load_config(sparsedrive_repo, stage), work, seed=0)
        shapes = state_shapes(model)
        parameters = sum(p.numel() for p in model.parameters())
        write_json(
            out / f"stage{stage}_state_shapes.json",
            {
                "config": f"projects/configs/sparsedrive_small_stage{stage}.py",
                "use_deformable_func": False,
                "num_keys": len(shapes),
                "num_parameters": parameters,
                "state_dict": shapes,
            },
        )
        print(f"stage {stage}: {len(shapes)} keys, {parameters} parameters")
    # MomAD's open_loop/projects/configs/sparsedrive_small_stage2_6s.py differs from stage 2 in its
    # model only by ego_fut_ts = 12 (and loads the same 6-step plan anchors).
    stage2 = json.loads((out / "stage2_state_shapes.json").read_text())["state_dict"]
    config = load_config(sparsedrive_repo, 2)
    set_everywhere(config["head"]["motion_plan_head"], "ego_fut_ts", 12)
    model = build_model(config, work, seed=0, plan_anchor_steps=6)
    shapes = state_shapes(model)
    parameters = sum(p.numel() for p in model.parameters())
    write_json(
        out / "stage2_6s_state_shapes.json",
        {
            "config": "sparsedrive_small_stage2.py with ego_fut_ts = 12 (= the model of MomAD's "
            "open_loop/projects/configs/sparsedrive_small_stage2_6s.py; plan anchors 6 steps)",
            "use_deformable_func": False,
            "num_keys": len(shapes),
            "num_parameters": parameters,
            "differs_from_stage2": sorted(k for k in shapes if shapes[k] != stage2.get(k)),
            "state_dict": shapes,
        },
    )
    print(f"stage 2 6 s: {len(shapes)} keys, {parameters} parameters")


#: Text edits of ``sparsedrive_small_stage2.py`` that give the reduced model (each must occur once).
REDUCED_TEXT_EDITS = [
    ("embed_dims = 256", "embed_dims = 32"),
    ("num_groups = 8", "num_groups = 4"),
    ("embed_dims=[128, 32, 32, 64] if decouple_attn", "embed_dims=[16, 4, 4, 8] if decouple_attn"),
    ("input_shape = (704, 256)", "input_shape = (176, 64)"),
    ("num_anchor=900,", "num_anchor=50,"),
    ("num_temp_instances=600 if temporal", "num_temp_instances=30 if temporal"),
    ("num_anchor=100,", "num_anchor=20,"),
    ("num_temp_instances=33 if temporal_map", "num_temp_instances=7 if temporal_map"),
]
REDUCED_EMBED_DIMS = 32
#: Reduced image size (H, W) [px]: 256 x 704 / 4.
REDUCED_IMAGE_HW = (64, 176)
#: Post-processing size of the reduced model (upstream 300 of 900 anchors).
REDUCED_NUM_OUTPUT = 30
SCENE = "scene-0916"
FRAMES = (0, 1, 2)
SEED = 2024


def reduced_config(sparsedrive_repo: Path, train: bool = False) -> Dict[str, Any]:
    """The reduced Stage-2 model dict (see ``tests/data/sparsedrive/README.md``).

    Args:
        train: also switch off GridMask and every dropout (``drop_out`` 0.1 -> 0, the deformable
            aggregation's ``attn_drop`` 0.15 -> 0) for the deterministic one-step training check.
    """
    from mmcv import Config

    text = (sparsedrive_repo / "projects/configs/sparsedrive_small_stage2.py").read_text()
    edits = list(REDUCED_TEXT_EDITS)
    if train:
        edits += [("drop_out = 0.1", "drop_out = 0.0"), ("attn_drop=0.15,", "attn_drop=0.0,")]
    for old, new in edits:
        count = text.count(old)
        expected = 2 if old == "attn_drop=0.15," else 1
        if count != expected:
            raise ValueError(f"sparsedrive_small_stage2.py: {old!r} occurs {count} times, "
                             f"expected {expected}")
        text = text.replace(old, new)
    model = Config.fromstring(text, ".py").to_dict()["model"]
    set_everywhere(model, "use_deformable_func", False)
    backbone = model["img_backbone"]
    backbone.update(base_channels=8, pretrained=None, with_cp=False)
    model["img_neck"]["in_channels"] = [32, 64, 128, 256]
    head = model["head"]
    head["det_head"]["decoder"]["num_output"] = REDUCED_NUM_OUTPUT
    # The stride-32 map of a 64 x 176 input is 2 x 6 (ResNet rounds up); the config's formula gives
    # (2, 5.5) and an ego AvgPool of (1, 2) that would skip the last column. (2, 6) pools the whole
    # 1 x 3 map, as (8, 22) -> (4, 11) does at 256 x 704.
    head["motion_plan_head"]["instance_queue"]["feature_map_scale"] = (2, 6)
    if train:
        model["use_grid_mask"] = False
    return model


def perturb_constant_tensors(model: torch.nn.Module, seed: int) -> List[str]:
    """Give every tensor that upstream's ``init_weights`` leaves constant a seeded random value.

    Upstream initialises biases, norms, BatchNorm statistics, the deformable aggregation's
    ``weights_fc`` (zeros: uniform weights whatever the input, hiding the camera embedding) and the
    detection instance features (zeros) to constants, and the classification biases to
    logit(0.01) (every score ~0.01, so no threshold of the tracking, regression gate or rescore is
    ever crossed). A golden test on such weights cannot see a wrong path. Rule: anchors and
    ``num_batches_tracked`` are kept; a tensor equal to logit(0.01) everywhere becomes N(0, 1.5^2)
    (scores spread over (0, 1)); a BatchNorm ``running_var`` becomes U(0.5, 1.5); any other
    constant tensor c becomes c + N(0, 0.1^2). Returns the names changed.
    """
    generator = torch.Generator().manual_seed(seed)
    changed = []
    state = model.state_dict(keep_vars=True)
    for name, tensor in state.items():
        if "anchor" in name.split(".")[-1] or name.endswith("num_batches_tracked"):
            continue
        data = tensor.data
        if data.numel() == 0 or not torch.all(data == data.flatten()[0]):
            continue
        value = float(data.flatten()[0])
        noise = torch.randn(data.shape, generator=generator)
        if abs(value - (-4.59512)) < 1e-4:
            data.copy_(noise * 1.5)
        elif name.endswith("running_var"):
            data.copy_(0.5 + torch.rand(data.shape, generator=generator))
        else:
            data.add_(noise * 0.1)
        changed.append(name)
    return changed


#: Gains of the last layer of the motion / plan regression branches (see ``spread_trajectories``).
MOTION_REGRESSION_GAIN = 4.0
PLAN_REGRESSION_GAIN = 8.0


def spread_trajectories(model: torch.nn.Module) -> None:
    """Scale the last layer of the motion and plan regression branches (weight and bias).

    With initial weights the per-step increments are a few decimetres, so every planning mode
    stays inside the ego box's footprint and the decoder's collision rescore (``use_rescore``)
    either sees no collision or a collision of every mode (then it changes nothing); the gains make
    the modes diverge over metres so the rescore changes some scores.
    """
    refine = model.head.motion_plan_head.layers[-1]
    with torch.no_grad():
        for branch, gain in [(refine.motion_reg_branch, MOTION_REGRESSION_GAIN),
                             (refine.plan_reg_branch, PLAN_REGRESSION_GAIN)]:
            branch[-1].weight.mul_(gain)
            branch[-1].bias.mul_(gain)


def calibrate_batch_norm(model: torch.nn.Module, images: torch.Tensor) -> None:
    """Set the backbone's BatchNorm statistics to those of ``images`` (B, N_cam, 3, H, W).

    Randomly initialised ResNet-50 activations grow block by block with unit statistics; one
    train-mode backbone pass with momentum 1 makes every running mean / var the statistics of the
    frame-0 camera images, so the eval-mode features stay O(1).
    """
    backbone = model.img_backbone
    norms = [m for m in backbone.modules() if isinstance(m, torch.nn.modules.batchnorm._BatchNorm)]
    for norm in norms:
        norm.momentum = 1.0
    backbone.train()
    with torch.no_grad():
        backbone(images.flatten(end_dim=1))
    for norm in norms:
        norm.momentum = 0.1
    backbone.eval()


def frame_inputs(cache_dir: Path, dataroot: Path) -> List[Dict[str, Any]]:
    """The three frames' inputs, built by stabledrive's own camera data path.

    Image tensor: ``stabledrive.data.camera_dataset.CameraDataset`` in test mode with
    ``CameraInputConfig(image_width=176, image_height=64)`` (antialiased bilinear resize by
    176 / 1600 = 0.11 to 176 x 99, crop the top 35 rows, ImageNet normalisation), (1, 6, 3, 64, 176)
    float32, cameras in ``CAMERA_CHANNELS`` order; ``projection_mat`` is that item's ``lidar2img``
    (LIDAR_TOP metres -> network-input pixels); ``T_global`` the cache's ``lidar2global``.
    """
    from stabledrive.config import CameraInputConfig
    from stabledrive.data.cache import PlanningCache
    from stabledrive.data.camera_dataset import CameraDataset

    cache = PlanningCache.open(cache_dir)
    arrays = cache.arrays
    height, width = REDUCED_IMAGE_HW
    dataset = CameraDataset(
        cache, CameraInputConfig(image_width=width, image_height=height), dataroot=dataroot
    )
    rows = np.nonzero(arrays["scene_name"] == SCENE)[0]
    frames = []
    for frame in FRAMES:
        index = int(rows[np.nonzero(arrays["index_in_scene"][rows] == frame)[0][0]])
        item = dataset[index]
        images = item.cameras.images.contiguous()
        lidar2global = np.asarray(arrays["lidar2global"][index], dtype=np.float64)
        command = np.zeros((1, 3), dtype=np.float32)
        command[0, int(arrays["command"][index])] = 1.0
        frames.append(
            {
                "cache_index": index,
                "sample_token": str(arrays["sample_token"][index]),
                "images": images,
                "image_sha256": hashlib.sha256(images.numpy().tobytes()).hexdigest(),
                # (6, 3) per camera and channel, float64: a tolerance check where CPU kernels
                # make the bytes (and the sha) differ; no pixel values are kept.
                "image_mean": images[0].double().mean(dim=(-2, -1)).tolist(),
                "image_std": images[0].double().std(dim=(-2, -1)).tolist(),
                "projection_mat": item.cameras.lidar2img.to(torch.float32),
                "image_wh": torch.tensor([[[float(width), float(height)]] * 6]),
                "timestamp": float(arrays["timestamp_us"][index]) / 1e6,
                "T_global": lidar2global,
                "T_global_inv": np.linalg.inv(lidar2global),
                "gt_ego_fut_cmd": torch.from_numpy(command),
            }
        )
    return frames


def test_data(frame: Dict[str, Any]) -> Dict[str, Any]:
    """The keyword inputs of upstream's ``SparseDrive.forward`` in test mode for one frame (B=1)."""
    return {
        "img_metas": [
            {
                "T_global": frame["T_global"],
                "T_global_inv": frame["T_global_inv"],
                "timestamp": frame["timestamp"],
            }
        ],
        "timestamp": torch.tensor([frame["timestamp"]], dtype=torch.float64),
        "projection_mat": frame["projection_mat"],
        "image_wh": frame["image_wh"],
        "gt_ego_fut_cmd": frame["gt_ego_fut_cmd"],
    }


def flatten_arrays(prefix: str, value: Any, out: Dict[str, np.ndarray]) -> None:
    """Store every tensor / array / number inside nested dicts and lists under ``prefix/...``."""
    if value is None:
        return
    if isinstance(value, torch.Tensor):
        out[prefix] = value.detach().cpu().numpy()
    elif isinstance(value, np.ndarray):
        out[prefix] = value
    elif isinstance(value, (int, float, np.integer, np.floating)):
        out[prefix] = np.asarray(value)
    elif isinstance(value, dict):
        for key, item in value.items():
            flatten_arrays(f"{prefix}/{key}", item, out)
    elif isinstance(value, (list, tuple)):
        if value and all(isinstance(v, np.ndarray) for v in value):
            out[prefix] = np.stack(value)
        else:
            for index, item in enumerate(value):
                flatten_arrays(f"{prefix}/{index}", item, out)
    else:
        raise TypeError(f"{prefix}: cannot store a {type(value).__name__}")


#: Attributes of the temporal caches saved after each frame.
BANK_STATE = ["cached_feature", "cached_anchor", "confidence", "temp_confidence", "instance_id",
              "prev_id", "mask"]
QUEUE_STATE = ["period", "instance_feature_queue", "anchor_queue", "prev_instance_id",
               "prev_confidence", "prev_ego_status", "ego_period", "ego_feature_queue",
               "ego_anchor_queue"]


def temporal_state(model: torch.nn.Module) -> Dict[str, Any]:
    """The det / map instance banks' and the motion instance queue's state (after a frame)."""
    head = model.head
    state: Dict[str, Any] = {}
    for name, bank in [("det_bank", head.det_head.instance_bank),
                       ("map_bank", head.map_head.instance_bank)]:
        state[name] = {key: getattr(bank, key) for key in BANK_STATE}
    queue = head.motion_plan_head.instance_queue
    state["motion_queue"] = {
        key: torch.stack(value, dim=1) if isinstance(value, list) and value else getattr(queue, key)
        for key in QUEUE_STATE
        for value in [getattr(queue, key)]
    }
    return state


#: What each stored array is, by its path after ``frameN/`` (first match of a prefix wins).
MEANINGS = [
    ("fpn_mean/", "FPN output level i (strides 4/8/16/32): mean over H x W per (camera, channel)"),
    ("fpn_std/", "FPN output level i: std (unbiased) over H x W per (camera, channel)"),
    ("det/classification/", "det refine layer i class logits (B, N_anchor, 10), pre-sigmoid"),
    ("det/prediction/", "det refine layer i boxes (B, N_anchor, 11) [x, y, z, log w, log l, "
     "log h, sin yaw, cos yaw, vx, vy, vz], LIDAR_TOP frame, m and m/s"),
    ("det/quality/", "det refine layer i quality logits (B, N_anchor, 2) [centerness, yawness]"),
    ("det/instance_feature", "det instance features after the last layer (B, N_anchor, C)"),
    ("det/anchor_embed", "det anchor embedding of the last layer's anchors (B, N_anchor, C)"),
    ("det/instance_id", "det instance ids (B, N_anchor), int64, -1 = none"),
    ("map/classification/", "map refine layer i class logits (B, N_map, 3) [ped_crossing, "
     "divider, boundary]"),
    ("map/prediction/", "map refine layer i polylines (B, N_map, 40) = 20 (x, y) points, m"),
    ("map/instance_feature", "map instance features after the last layer (B, N_map, C)"),
    ("map/anchor_embed", "map anchor embedding (B, N_map, C)"),
    ("motion/classification/", "motion mode logits of refine i (B, N_anchor, fut_mode)"),
    ("motion/prediction/", "motion per-step increments (B, N_anchor, fut_mode, fut_ts, 2), m, "
     "agent positions are box centre + cumsum"),
    ("motion/period", "instance queue period per agent (B, N_anchor) int64, after the frame"),
    ("motion/anchor_queue/", "instance queue anchors, entry i oldest first (B, N_anchor, 11)"),
    ("planning/classification/", "plan mode logits (B, 1, 3 * ego_fut_mode), command-major "
     "[right, left, straight] x modes"),
    ("planning/prediction/", "plan per-step increments (B, 1, 3 * ego_fut_mode, ego_fut_ts * 2)"),
    ("planning/status/", "predicted ego status (B, 1, 10)"),
    ("planning/period", "ego queue period (B, 1) int64"),
    ("planning/anchor_queue/", "ego anchor queue entry i (B, 1, 11)"),
    ("result/boxes_3d", "decoded top boxes (num_output, 10) [x, y, z, w, l, h, yaw, vx, vy, vz]"),
    ("result/scores_3d", "top box scores = sigmoid(max class logit) * sigmoid(centerness), "
     "sorted descending"),
    ("result/labels_3d", "top box class ids"),
    ("result/cls_scores", "top box sigmoid class scores before the centerness factor"),
    ("result/instance_ids", "top box instance ids"),
    ("result/vectors", "map polylines (N_map, 20, 2), sorted by score, m"),
    ("result/scores", "map scores (sigmoid), sorted descending"),
    ("result/labels", "map class ids"),
    ("result/trajs_3d", "agent trajectories of the top boxes (num_output, fut_mode, fut_ts, 2) "
     "absolute positions, m"),
    ("result/trajs_score", "agent trajectory mode scores (sigmoid)"),
    ("result/anchor_queue", "decoded queue boxes of the top boxes (num_output, queue, 10)"),
    ("result/period", "queue period of the top boxes"),
    ("result/planning_score", "plan scores (3, ego_fut_mode) sigmoid, commanded branch rescored"),
    ("result/planning", "all plans (3, ego_fut_mode, ego_fut_ts, 2) positions, m"),
    ("result/final_planning", "selected plan (ego_fut_ts, 2) positions in LIDAR_TOP, m"),
    ("result/ego_period", "ego queue period"),
    ("result/ego_anchor_queue", "decoded ego anchor queue (1, queue, 10)"),
    ("state/det_bank/", "det InstanceBank attribute after the frame (cached_feature (B, 30, C), "
     "cached_anchor (B, 30, 11), confidence (B, 30), temp_confidence (B, 50), instance_id, "
     "prev_id, mask (B,) temporal validity)"),
    ("state/map_bank/", "map InstanceBank attribute after the frame (cached_* (B, 7, ...))"),
    ("state/motion_queue/", "motion InstanceQueue attribute after the frame; lists stacked on "
     "dim 1 oldest first: instance_feature_queue (B, Q, N_anchor, C), anchor_queue "
     "(B, Q, N_anchor, 11), ego_feature_queue (B, Q, 1, C), ego_anchor_queue (B, Q, 1, 11)"),
    ("input/img_metas/T_global", "lidar2global (4, 4) float64 of the frame"),
    ("input/img_metas/T_global_inv", "inverse of T_global (4, 4) float64"),
    ("input/img_metas/timestamp", "timestamp [s] float (sample timestamp_us / 1e6)"),
    ("input/timestamp", "timestamp [s] (B,) float64"),
    ("input/projection_mat", "lidar2img (B, 6, 4, 4) float32: LIDAR_TOP m -> input pixels"),
    ("input/image_wh", "(B, 6, 2) [W, H] of the input images [px]"),
    ("input/gt_ego_fut_cmd", "command one-hot (B, 3) [right, left, straight]"),
]


def meaning(name: str) -> str:
    """The description of a stored array, from ``MEANINGS``."""
    path = name.split("/", 1)[1]
    for prefix, text in MEANINGS:
        if path.startswith(prefix):
            return text
    return ""


def run_reduced(sparsedrive_repo: Path, out: Path, work: Path, cache_dir: Path,
                dataroot: Path) -> None:
    """Build, perturb, calibrate and save the reduced model; run it on the three frames."""
    frames = frame_inputs(cache_dir, dataroot)
    model = build_model(reduced_config(sparsedrive_repo), work, seed=SEED)
    changed = perturb_constant_tensors(model, SEED + 1)
    spread_trajectories(model)
    calibrate_batch_norm(model, frames[0]["images"])
    model.eval()
    # SparseBox3DMotionDecoder's __init__ takes no arguments (num_output fixed at 300 > 50 anchors).
    model.head.motion_plan_head.motion_decoder.num_output = REDUCED_NUM_OUTPUT
    state_dict = OrderedDict((k, v.detach().clone()) for k, v in model.state_dict().items())
    meta = {
        "source": "swc-17/SparseDrive ec0225d, scripts/sparsedrive_golden.py",
        "config": "sparsedrive_small_stage2.py reduced (tests/data/sparsedrive/README.md)",
        "seed": SEED,
        "perturbed_constant_tensors": changed,
    }
    torch.save({"state_dict": state_dict, "meta": meta}, out / "reduced_stage2.pth")
    arrays: Dict[str, np.ndarray] = {}
    neck_outputs: List[Any] = []
    head_outputs: List[Any] = []
    model.img_neck.register_forward_hook(lambda m, i, o: neck_outputs.append(o))
    model.head.register_forward_hook(lambda m, i, o: head_outputs.append(o))
    for frame_index, frame in enumerate(frames):
        data = test_data(frame)
        with torch.no_grad():
            result = model(frame["images"], **data)[0]["img_bbox"]
        det, map_, motion, planning = head_outputs[-1]
        prefix = f"frame{frame_index}"
        # Per (camera, channel) statistics of the FPN levels only: the maps themselves would be
        # a derivative of the nuScenes images, which the repository must not hold.
        levels = [level.reshape(6, level.shape[1], -1) for level in neck_outputs[-1]]
        flatten_arrays(f"{prefix}/fpn_mean", [level.mean(dim=-1) for level in levels], arrays)
        flatten_arrays(f"{prefix}/fpn_std", [level.std(dim=-1) for level in levels], arrays)
        flatten_arrays(f"{prefix}/det", det, arrays)
        flatten_arrays(f"{prefix}/map", map_, arrays)
        flatten_arrays(f"{prefix}/motion", motion, arrays)
        flatten_arrays(f"{prefix}/planning", planning, arrays)
        flatten_arrays(f"{prefix}/result", dict(result), arrays)
        flatten_arrays(f"{prefix}/state", temporal_state(model), arrays)
        flatten_arrays(f"{prefix}/input", {k: v for k, v in data.items() if k != "img_metas"},
                       arrays)
        flatten_arrays(f"{prefix}/input/img_metas", data["img_metas"][0], arrays)
    np.savez_compressed(out / "reduced_stage2_outputs.npz", **arrays)
    index = {
        "frames": [
            {key: frame[key] for key in ("cache_index", "sample_token", "image_sha256",
                                         "image_mean", "image_std", "timestamp")}
            | {"scene": SCENE, "keyframe": keyframe}
            for keyframe, frame in zip(FRAMES, frames)
        ],
        "arrays": {
            name: {"shape": list(value.shape), "dtype": str(value.dtype),
                   "frame": int(name.split("/")[0][len("frame"):]),
                   "meaning": meaning(name)}
            for name, value in arrays.items()
        },
    }
    write_json(out / "reduced_stage2_outputs.json", index)
    print(f"reduced: {len(state_dict)} keys, {sum(v.numel() for v in state_dict.values())} "
          f"values, {len(arrays)} arrays")


#: The three map classes of the training check: the bundled lanes files have no map expansion,
#: so stabledrive's ``POLYLINE_KINDS`` stand in for upstream's [ped_crossing, divider, boundary].
TRAIN_MAP_CLASSES = ("ped_crossing", "lane_divider", "road_boundary")
#: Upstream's ``CircleObjectRangeFilter`` radius for every class [m].
TRAIN_BOX_RANGE_M = 55.0

TRAIN_NOTES = [
    "One upstream forward_train + backward on frame 0 (scene-0916 keyframe 0) of a fresh model "
    "with the reduced_stage2.pth weights, config as the inference run but drop_out 0, "
    "attn_drop 0 and use_grid_mask False; model.train() (BatchNorm uses batch statistics); "
    "no gt_depth, so no dense-depth loss; no instance_id in img_metas (num_dn_groups is 0).",
    "gt_bboxes_3d (N, 9) [x, y, z (box centre), l, w, h, yaw, vx, vy] in LIDAR_TOP (upstream's "
    "info['gt_boxes'] layout + gt_velocity): the cache's agent rows of sample cache_index whose "
    "detection_labels() is a detection class, agent_num_lidar_pts > 0 (upstream's train mask), "
    "|xy| <= 55 m (CircleObjectRangeFilter), in cache order; size = agent_size (l, w, h); "
    "velocity = agent_box_velocity (0 where its mask is False); gt_labels_3d = detection_labels.",
    "gt_agent_fut_trajs (N, 12, 2): per-step increments of [agent_xy, agent_future_xy] with the "
    "increment set to 0 where agent_future_mask is False; gt_agent_fut_masks = that mask (float).",
    "gt_ego_fut_trajs (1, 6, 2) = cache ego_future_increments[:6]; gt_ego_fut_masks (1, 6) = "
    "ego_future_mask[:6] (float); gt_ego_fut_cmd = one-hot of cache command; ego_status (1, 10) "
    "zeros (no CAN bus in the bundled data; upstream also writes zeros then).",
    "gt_map_pts (M, 38, 20, 2), gt_map_labels (M,): stabledrive MapTargetBuilder(cache, "
    "LanesJsonMapSource(dataroot/maps), TRAIN_MAP_CLASSES, (30, 60), 20).sample(cache_index) "
    "polylines, each permuted by upstream's VectorizeMap.permute_line (closed: 19 rolls x 2 "
    "directions of the 19 distinct points + the closing point; open: forward, reversed, then "
    "36 rows of padding 1e5).",
    "loss values are float32 scalars as upstream returns them; total = sum of every 'loss' "
    "term (mmdet's parse_losses); grad_norm/<name> is the L2 norm of each parameter's .grad "
    "after total.backward() (absent: no gradient reached it).",
]


def train_targets(cache_dir: Path, dataroot: Path, index: int, permute_line: Any
                  ) -> Dict[str, Any]:
    """Frame-0 GT in the layout of upstream's train pipeline (see ``TRAIN_NOTES``)."""
    from stabledrive.camera_types import detection_labels
    from stabledrive.data.cache import PlanningCache
    from stabledrive.data.map_targets import MapTargetBuilder
    from stabledrive.data.maps import LanesJsonMapSource

    cache = PlanningCache.open(cache_dir)
    a = cache.arrays
    start, stop = (int(x) for x in cache.offsets["agent_counts"][index:index + 2])
    rows = np.arange(start, stop)
    labels, is_class = detection_labels(a["agent_category"][rows])
    distance = np.linalg.norm(a["agent_xy"][rows], axis=-1)
    keep = is_class & (a["agent_num_lidar_pts"][rows] > 0) & (distance <= TRAIN_BOX_RANGE_M)
    rows, labels = rows[keep], labels[keep]
    velocity = np.where(a["agent_box_velocity_mask"][rows][:, None],
                        a["agent_box_velocity"][rows], 0.0)
    boxes = np.concatenate([a["agent_xy"][rows], a["agent_z"][rows][:, None],
                            a["agent_size"][rows], a["agent_yaw"][rows][:, None], velocity],
                           axis=-1)
    positions = np.concatenate([a["agent_xy"][rows][:, None], a["agent_future_xy"][rows]], axis=1)
    future_mask = a["agent_future_mask"][rows]
    increments = np.where(future_mask[..., None], np.diff(positions, axis=1), 0.0)
    builder = MapTargetBuilder(cache, LanesJsonMapSource(dataroot / "maps"), TRAIN_MAP_CLASSES,
                               (30.0, 60.0), 20)
    sample_map = builder.sample(index)
    map_points = np.stack([permute_line(line.astype(np.float64)) for line in sample_map.points])
    command = np.zeros((1, 3), dtype=np.float32)
    command[0, int(a["command"][index])] = 1.0
    f32 = torch.float32
    return {
        "gt_bboxes_3d": [torch.from_numpy(boxes).to(f32)],
        "gt_labels_3d": [torch.from_numpy(labels).long()],
        "gt_agent_fut_trajs": [torch.from_numpy(increments).to(f32)],
        "gt_agent_fut_masks": [torch.from_numpy(future_mask).to(f32)],
        "gt_map_pts": [torch.from_numpy(map_points).to(f32)],
        "gt_map_labels": [torch.from_numpy(sample_map.labels).long()],
        "gt_ego_fut_trajs": torch.from_numpy(a["ego_future_increments"][index][None, :6]).to(f32),
        "gt_ego_fut_masks": torch.from_numpy(a["ego_future_mask"][index][None, :6]).to(f32),
        "gt_ego_fut_cmd": torch.from_numpy(command),
        "ego_status": torch.zeros(1, 10),
    }


def import_permute_line(sparsedrive_repo: Path) -> Any:
    """Upstream's ``VectorizeMap.permute_line`` (only its module is imported, not the pipelines)."""
    import importlib

    name = f"{PLUGIN}.datasets.pipelines"
    package = types.ModuleType(name)
    package.__path__ = [str(sparsedrive_repo / "projects/mmdet3d_plugin/datasets/pipelines")]
    sys.modules[name] = package
    vectorize = importlib.import_module(f"{name}.vectorize").VectorizeMap
    transform = vectorize.__new__(vectorize)
    transform.coords_dim = 2
    return transform.permute_line


def run_train_step(sparsedrive_repo: Path, out: Path, work: Path, cache_dir: Path,
                   dataroot: Path) -> None:
    """One upstream ``forward_train`` + backward on frame 0: every loss term and gradient norm."""
    frame = frame_inputs(cache_dir, dataroot)[0]
    checkpoint = torch.load(out / "reduced_stage2.pth", map_location="cpu", weights_only=True)
    model = build_model(reduced_config(sparsedrive_repo, train=True), work, seed=SEED)
    model.load_state_dict(checkpoint["state_dict"])
    model.head.motion_plan_head.motion_decoder.num_output = REDUCED_NUM_OUTPUT
    model.train()
    targets = train_targets(cache_dir, dataroot, frame["cache_index"],
                            import_permute_line(sparsedrive_repo))
    data = test_data(frame) | targets
    losses = model(frame["images"], **data)
    total = sum(value for name, value in losses.items() if "loss" in name)
    total.backward()
    arrays: Dict[str, np.ndarray] = {}
    for name, value in losses.items():
        arrays[f"loss/{name}"] = value.detach().numpy()
    arrays["loss/total"] = total.detach().numpy()
    for name, parameter in model.named_parameters():
        if parameter.grad is not None:
            arrays[f"grad_norm/{name}"] = parameter.grad.norm().detach().numpy()
    np.savez_compressed(out / "reduced_stage2_train.npz", **arrays)
    write_json(out / "reduced_stage2_train.json", {
        "frame": {key: frame[key] for key in ("cache_index", "sample_token", "image_sha256")},
        "num_gt": {"boxes": int(len(targets["gt_labels_3d"][0])),
                   "map": int(len(targets["gt_map_labels"][0]))},
        "map_classes": list(TRAIN_MAP_CLASSES),
        "notes": TRAIN_NOTES,
        "arrays": {name: {"shape": list(v.shape), "dtype": str(v.dtype)}
                   for name, v in arrays.items()},
    })
    print(f"train: {len(losses)} loss terms, total {total.item():.6f}, "
          f"{sum(k.startswith('grad_norm/') for k in arrays)} gradient norms")


def main(argv: List[str] | None = None) -> None:
    """Parse the command line and write every golden file into ``--out``."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--sparsedrive-repo", type=Path, required=True)
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--dataroot", type=Path, default=Path("../shared/data/nuscenes-mini-kf"),
                        help="the bundled nuScenes mini keyframes")
    parser.add_argument("--cache", type=Path, default=None,
                        help="a stabledrive planning cache of v1.0-mini (default: built in a "
                        "temporary folder with stabledrive.data.cache.build_cache)")
    parser.add_argument(
        "--only", choices=["shapes", "reduced", "train", "all"], default="all"
    )
    arguments = parser.parse_args(argv)
    arguments.out.mkdir(parents=True, exist_ok=True)
    modules = install_upstream_imports(arguments.sparsedrive_repo.resolve())
    with tempfile.TemporaryDirectory() as work_name:
        work = Path(work_name)
        cache = arguments.cache
        if cache is None and arguments.only != "shapes":
            from stabledrive.data.cache import build_cache

            cache = build_cache(arguments.dataroot, "v1.0-mini", work / "cache",
                                show_progress=False)
        if arguments.only in ("shapes", "all"):
            paper_size_shapes(arguments.sparsedrive_repo, arguments.out, work)
        if arguments.only in ("reduced", "train", "all"):
            patch_sine_embedding_width(modules["motion_head"], REDUCED_EMBED_DIMS)
        if arguments.only in ("reduced", "all"):
            run_reduced(arguments.sparsedrive_repo, arguments.out, work, cache,
                        arguments.dataroot)
        if arguments.only in ("train", "all"):
            run_train_step(arguments.sparsedrive_repo, arguments.out, work, cache,
                           arguments.dataroot)


if __name__ == "__main__":
    main()
