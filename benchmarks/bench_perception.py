"""Camera perception cost: backbone, FPN neck and sparse detector, and the aggregation kernel.

1. Batch-1 forward of `CameraDetector` (6 cameras, the default detector: N = 900 anchors, K = 600
   carried, 6 decoder layers, D = 256) for ResNet-18 at 352 x 128 and ResNet-50 at 704 x 256:
   median latency of the whole model and of each part (ResNet, FPN, detector; the detector on a
   continuing cycle, so temporal propagation runs), and FLOPs per part counted with
   ``torch.utils.flop_counter.FlopCounterMode``. That counter has no formula for
   ``grid_sample`` (the bilinear reads of the aggregation), so the detector's FLOPs cover its
   matmuls and the weighting einsums only.
2. The aggregation (its default path: sparse on CPU) against the naive per-point, per-camera
   loop it is tested against (`deformable_aggregation_reference`) on one small case, timed in
   the same run; the ratio is loop time / ours (above 1: ours faster), with their largest
   difference. Then the sparse path (visible samples only) against the dense ``grid_sample``
   path, forward and forward + backward, best of ``--repeats``, on that small case, at the
   learning-check sizes (192 x 64, N = 900, 9 keypoints, D = 64, G = 4) and at the default
   detector's (352 x 128, N = 900, 13 keypoints, D = 256, G = 8); keypoints spread like boxes
   around the car, so each is seen by about one of the six cameras (printed).
3. With ``--parts train``: the fastest of ``--train-steps`` full training steps (forward,
   matching, losses, backward, AdamW) at ``--train-batch`` rows, against the same model with
   the other aggregation path (dense on CPU, sparse on CUDA; the two take turns step by step)
   and with the ResNet in the channels-last layout, timed in the same run.

``--preset camera-smoke`` measures that preset's perception config (ResNet-18 at its image
size, its small detector) instead of the two default settings, with ``--set`` overrides as the
CLI's. Weights are random (``none``,
so the ResNet has GroupNorm): FLOPs and latency do not depend on their values. With
``--device cuda`` and ``--dtypes fp16,bf16`` the model runs under autocast (the projection stays
in fp32).

    python benchmarks/bench_perception.py [--repeats 3] [--threads 1] [--skip-resnet50]
    python benchmarks/bench_perception.py --preset camera-smoke --parts forward,train --threads 2
    python benchmarks/bench_perception.py --device cuda --dtypes fp32,fp16,bf16 --threads 0
    python benchmarks/bench_perception.py --device cuda --dtypes bf16 --parts train --train-batch 2
    python benchmarks/bench_perception.py --parts aggregation --repeats 5
    python benchmarks/bench_perception.py --preset camera-smoke --parts train \
        --set perception.images.image_width=192 --set perception.images.image_height=64 \
        --set perception.detector.num_anchors=900 --set perception.detector.num_temporal_instances=0
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import math
import statistics
import time
from collections.abc import Callable, Iterator

import torch
from torch.utils.flop_counter import FlopCounterMode

from stabledrive.camera_types import CameraBatch, DetectionTargets
from stabledrive.config import (BackboneKind, DetectorConfig, PerceptionConfig, get_preset,
                                with_overrides)
from stabledrive.models.perception.aggregation import (DeformableAggregation,
                                                       deformable_aggregation_reference,
                                                       project_points)
from stabledrive.models.perception.detector import CameraDetector
from stabledrive.models.perception.instance_bank import encode_boxes, kmeans_anchors

DTYPES = {"fp32": torch.float32, "fp16": torch.float16, "bf16": torch.bfloat16}
#: The default settings: (backbone, width, height), each with the full default detector.
SETTINGS = ((BackboneKind.RESNET18, 352, 128), (BackboneKind.RESNET50, 704, 256))
CAMERAS = 6


def camera_ring(width: int, height: int, device: torch.device) -> torch.Tensor:
    """(6, 4, 4) lidar2img of six outward cameras 60 deg apart (nuScenes-like focal length)."""
    focal = 1266.0 * width / 1600  # CAM_FRONT's focal length, scaled with the resize
    intrinsics = torch.tensor([[focal, 0, width / 2], [0, focal, height / 2], [0, 0, 1]])
    matrices = []
    for index in range(CAMERAS):
        angle = math.pi / 2 + index * math.pi / 3
        rotation = torch.tensor([[math.sin(angle), -math.cos(angle), 0.0], [0.0, 0.0, -1.0],
                                 [math.cos(angle), math.sin(angle), 0.0]])
        matrix = torch.eye(4)
        matrix[:3, :3] = intrinsics @ rotation
        matrix[:3, 3] = intrinsics @ torch.tensor([0.0, 1.5, 0.0])
        matrices.append(matrix)
    return torch.stack(matrices).to(device)


def synthetic_batch(rows: int, width: int, height: int, time_us: int,
                    device: torch.device) -> CameraBatch:
    return CameraBatch(
        sample_tokens=tuple(f"bench-{r}" for r in range(rows)),
        images=torch.randn(rows, CAMERAS, 3, height, width, device=device),
        lidar2img=camera_ring(width, height, device).expand(rows, -1, -1, -1).contiguous(),
        camera_mask=torch.ones(rows, CAMERAS, dtype=torch.bool, device=device),
        scene_ids=torch.zeros(rows, dtype=torch.int64, device=device),
        timestamps_us=torch.full((rows,), time_us, dtype=torch.int64, device=device),
        lidar2global=torch.eye(4, dtype=torch.float64, device=device).expand(rows, 4, 4).clone(),
        reset=torch.zeros(rows, dtype=torch.bool, device=device))


def random_boxes(count: int, generator: torch.Generator) -> torch.Tensor:
    return encode_boxes(torch.randn(count, 3, generator=generator) * torch.tensor([20., 20., 1.]),
                        torch.rand(count, 3, generator=generator) * 3 + 0.5,
                        torch.rand(count, generator=generator) * 6.28, torch.zeros(count, 2))


def synchronize(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize()


def _timings(fn: Callable[[], object], repeats: int, device: torch.device) -> list[float]:
    """Seconds of ``repeats`` calls after a warm-up call."""
    fn()
    synchronize(device)
    times = []
    for _ in range(repeats):
        began = time.perf_counter()
        fn()
        synchronize(device)
        times.append(time.perf_counter() - began)
    return times


def median_seconds(fn: Callable[[], object], repeats: int, device: torch.device) -> float:
    return statistics.median(_timings(fn, repeats, device))


def best_seconds(fn: Callable[[], object], repeats: int, device: torch.device) -> float:
    """Fastest of ``repeats`` calls after a warm-up (the machine is shared: the minimum is the
    least disturbed)."""
    return min(_timings(fn, repeats, device))


def flops(fn: Callable[[], object]) -> int:
    counter = FlopCounterMode(display=False)
    with counter:
        fn()
    return int(counter.get_total_flops())


@contextlib.contextmanager
def autocast(device: torch.device, dtype: torch.dtype) -> Iterator[None]:
    if dtype == torch.float32:
        yield
    else:
        with torch.autocast(device_type=device.type, dtype=dtype):
            yield


def default_config(kind: BackboneKind, width: int, height: int) -> PerceptionConfig:
    """The full default detector (N = 900, 6 layers, D = 256) on ``kind`` at width x height."""
    cfg = PerceptionConfig(backbone=kind, backbone_weights="none",
                           detector=DetectorConfig(dropout=0.0))
    return dataclasses.replace(cfg, images=dataclasses.replace(cfg.images, image_width=width,
                                                               image_height=height))


def bench_model(cfg: PerceptionConfig, dtype: torch.dtype, device: torch.device, repeats: int
                ) -> None:
    kind, width, height = cfg.backbone, cfg.images.image_width, cfg.images.image_height
    generator = torch.Generator().manual_seed(0)
    anchors = kmeans_anchors(random_boxes(4000, generator), cfg.detector.num_anchors, seed=0)
    torch.manual_seed(0)
    # no parameter needs a gradient here (and FlopCounterMode's module hooks expect none)
    model = CameraDetector(cfg, anchors).to(device).eval().requires_grad_(False)
    first = synthetic_batch(1, width, height, 0, device)
    batch = synthetic_batch(1, width, height, 500_000, device)
    backbone = model.backbone
    with torch.no_grad(), autocast(device, dtype):
        _, state = model(first, model.initial_state(1, device))

        def resnet() -> dict[str, torch.Tensor]:
            return backbone.resnet_features(batch.images.flatten(0, 1))

        named = resnet()
        pyramid = [level.unflatten(0, (1, CAMERAS)) for level in backbone.neck(named).values()]
        parts: dict[str, Callable[[], object]] = {
            "resnet": resnet,
            "fpn": lambda: backbone.neck(named),
            "detector": lambda: model.detector(pyramid, batch, state),
            "total": lambda: model(batch, state),
        }
        output, _ = model(batch, state)
        assert bool(output.temporal_valid.all()), "the timed cycle must continue the first"
        report = []
        for name, fn in parts.items():
            seconds = median_seconds(fn, repeats, device)
            report.append(f"{name} {seconds * 1e3:8.1f} ms {flops(fn) / 1e9:7.1f} GFLOP")
    label = str(dtype).removeprefix("torch.")
    print(f"{kind.value} {width}x{height} x{CAMERAS} cams, N={cfg.detector.num_anchors} "
          f"{cfg.detector.num_layers} layers D={cfg.d_model}, batch 1, {label}, {device.type}: "
          + " | ".join(report))


def bench_aggregation(device: torch.device, repeats: int) -> None:
    """grid_sample aggregation vs the naive loop (float64, small case)."""
    generator = torch.Generator().manual_seed(0)
    Q, P, V, L, D, G, H, W = 6, 13, CAMERAS, 4, 32, 4, 128, 352
    module = DeformableAggregation(D, V, L, P, num_groups=G, camera_embedding=False).double()
    with torch.no_grad():
        module.weight_head.weight.normal_(0, 0.3, generator=generator)
    features = [torch.randn(1, V, D, H // s, W // s, generator=generator, dtype=torch.float64)
                for s in (4, 8, 16, 32)]
    instance = torch.randn(1, Q, D, generator=generator, dtype=torch.float64)
    keypoints = torch.randn(1, Q, P, 3, generator=generator, dtype=torch.float64) * 10
    lidar2img = camera_ring(W, H, torch.device("cpu")).double()[None]
    with torch.no_grad():
        fast = median_seconds(lambda: module(instance, keypoints, features, lidar2img, (H, W)),
                              repeats, torch.device("cpu"))
        began = time.perf_counter()
        slow_out = deformable_aggregation_reference(module, instance, keypoints, features,
                                                    lidar2img, (H, W))
        slow = time.perf_counter() - began
        difference = float((module(instance, keypoints, features, lidar2img, (H, W))
                            - slow_out).abs().max())
    print(f"aggregation Q={Q} P={P} V={V} L={L} D={D} G={G} (cpu, fp64): ours {fast * 1e3:.2f} ms, "
          f"naive loop {slow * 1e3:.0f} ms, ratio {slow / fast:.0f}x, max |diff| {difference:.1e}")


#: (label, Q, P, D, G, H, W) of the sparse-vs-dense comparison.
PATH_CASES = (("small case", 6, 13, 32, 4, 128, 352),
              ("learning check", 900, 9, 64, 4, 64, 192),
              ("default detector", 900, 13, 256, 8, 128, 352))


def bench_aggregation_paths(device: torch.device, repeats: int) -> None:
    """Sparse (visible samples) vs dense (grid_sample) aggregation, fp32, batch 1."""
    for case in PATH_CASES:
        bench_aggregation_case(*case, device=device, repeats=repeats)


def bench_aggregation_case(label: str, Q: int, P: int, D: int, G: int, H: int, W: int,
                           device: torch.device, repeats: int) -> None:
    """One `PATH_CASES` row: Q queries of P keypoints, D channels in G groups, H x W input."""
    generator = torch.Generator().manual_seed(0)
    V, L = CAMERAS, 4
    module = DeformableAggregation(D, V, L, P, num_groups=G, camera_embedding=False).to(device)
    with torch.no_grad():
        module.weight_head.weight.normal_(0, 0.3, generator=generator)
    features = [torch.randn(1, V, D, H // s, W // s, generator=generator).to(device)
                .requires_grad_() for s in (4, 8, 16, 32)]
    instance = torch.randn(1, Q, D, generator=generator).to(device).requires_grad_()
    # box centres around the car (as the k-means anchors), keypoints within 2 m of them
    centres = torch.randn(1, Q, 1, 3, generator=generator) * torch.tensor([20.0, 20.0, 1.0])
    keypoints = (centres + torch.randn(1, Q, P, 3, generator=generator)).to(device)
    keypoints.requires_grad_()
    lidar2img = camera_ring(W, H, device)[None]
    _, visible = project_points(keypoints.detach(), lidar2img, (H, W))
    seen_by = float(visible.sum(1).float().mean())  # cameras per keypoint
    upstream = torch.randn(1, Q, D, generator=generator).to(device)
    times = {}
    outputs = {}
    for sparse in (True, False):
        module.sparse = sparse

        def forward() -> torch.Tensor:
            return module(instance, keypoints, features, lidar2img, (H, W))

        def forward_backward() -> None:
            (forward() * upstream).sum().backward()

        with torch.no_grad():
            times[sparse, "fwd"] = best_seconds(forward, repeats, device)
            outputs[sparse] = forward()
        times[sparse, "fwd+bwd"] = best_seconds(forward_backward, repeats, device)
    difference = float((outputs[True] - outputs[False]).abs().max())
    report = " | ".join(
        f"{part} sparse {times[True, part] * 1e3:.1f} ms dense {times[False, part] * 1e3:.1f}"
        f" ms ratio {times[False, part] / times[True, part]:.2f}x"
        for part in ("fwd", "fwd+bwd"))
    print(f"aggregation paths, {label}: Q={Q} P={P} V={V} L={L} D={D} G={G} {W}x{H} "
          f"({device.type}, fp32, best of {repeats}, {seen_by:.2f} cameras/keypoint): "
          f"{report} (above 1: sparse faster), max |diff| {difference:.1e}")


def training_seconds(cfg: PerceptionConfig, rows: int, steps: int, dtype: torch.dtype,
                     device: torch.device, channels_last: bool,
                     paths: tuple[bool | None, ...] = (None,)) -> dict[bool | None, float]:
    """Fastest of ``steps`` training steps of ``cfg`` on synthetic rows, per aggregation path in
    ``paths`` (`DeformableAggregation.sparse`; None: the default), after a warm-up step of each.
    The paths take turns step by step, so load changes of the shared machine hit them alike."""
    from stabledrive.training.perception.loop import build_perception_optimizer
    from stabledrive.training.perception.losses import detection_loss
    from stabledrive.training.perception.matcher import HungarianMatcher

    width, height = cfg.images.image_width, cfg.images.image_height
    generator = torch.Generator().manual_seed(0)
    anchors = kmeans_anchors(random_boxes(4000, generator), cfg.detector.num_anchors, seed=0)
    torch.manual_seed(0)
    model = CameraDetector(cfg, anchors).to(device).train()
    model.backbone.channels_last = channels_last
    aggregations = [m for m in model.modules() if isinstance(m, DeformableAggregation)]
    optimizer = build_perception_optimizer(model, cfg, lr=1e-4, weight_decay=1e-3)
    matcher = HungarianMatcher(cfg.loss)
    G = 40
    truth = random_boxes(rows * G, generator).reshape(rows, G, 10)
    targets = DetectionTargets(
        center=truth[..., :3], size=truth[..., 3:6].exp(),
        yaw=torch.atan2(truth[..., 6], truth[..., 7]), velocity=torch.zeros(rows, G, 2),
        velocity_mask=torch.ones(rows, G, dtype=torch.bool),
        label=torch.randint(0, 10, (rows, G), generator=generator),
        mask=torch.ones(rows, G, dtype=torch.bool)).to(device)
    scaler = torch.amp.GradScaler(device.type, enabled=dtype == torch.float16)
    state = model.initial_state(rows, device)

    def step(time_us: int) -> None:
        nonlocal state
        with autocast(device, dtype):
            output, state = model(synthetic_batch(rows, width, height, time_us, device), state)
            loss = detection_loss(output, targets, matcher, cfg.loss).total
        optimizer.zero_grad()
        scaler.scale(loss).backward()
        scaler.step(optimizer)
        scaler.update()

    times: dict[bool | None, list[float]] = {path: [] for path in paths}
    for index in range((steps + 1) * len(paths)):
        path = paths[index % len(paths)]
        for module in aggregations:
            module.sparse = path
        synchronize(device)
        began = time.perf_counter()
        step(index * 500_000)
        synchronize(device)
        if index >= len(paths):  # the first step of each path warms it up
            times[path].append(time.perf_counter() - began)
    return {path: min(seconds) for path, seconds in times.items()}


def bench_training(cfg: PerceptionConfig, rows: int, steps: int, dtype: torch.dtype,
                   device: torch.device) -> None:
    other = device.type != "cpu"  # the path that is not the device's default
    both = training_seconds(cfg, rows, steps, dtype, device, False, paths=(None, other))
    ours, theirs = both[None], both[other]
    alternative = training_seconds(cfg, rows, steps, dtype, device, channels_last=True)[None]
    label = str(dtype).removeprefix("torch.")
    path, other_path = ("dense", "sparse") if other else ("sparse", "dense")
    print(f"train step {cfg.backbone.value} {cfg.images.image_width}x{cfg.images.image_height} "
          f"N={cfg.detector.num_anchors} {cfg.detector.num_layers} layers D={cfg.d_model} "
          f"({cfg.resolved_backbone_norm.value}), batch {rows}, {label}, {device.type}: "
          f"best of {steps}: {ours * 1e3:.0f} ms/step ({path} aggregation, the default), "
          f"{rows / ours:.2f} samples/s; {other_path} aggregation {theirs * 1e3:.0f} ms/step, "
          f"ratio {theirs / ours:.2f}x (above 1: the default faster); channels-last ResNet "
          f"{alternative * 1e3:.0f} ms/step, ratio {ours / alternative:.2f}x (above 1: "
          "channels-last faster)")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--device", default="cpu", choices=["cpu", "cuda"])
    parser.add_argument("--dtypes", default="fp32", help="comma list of fp32, fp16, bf16")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--threads", type=int, default=1, help="CPU threads (0: torch's)")
    parser.add_argument("--skip-resnet50", action="store_true")
    parser.add_argument("--parts", default="forward,aggregation",
                        help="comma list of forward, aggregation, train")
    parser.add_argument("--train-steps", type=int, default=5,
                        help="timed steps per variant (train part; the best is printed)")
    parser.add_argument("--train-batch", type=int, default=1)
    parser.add_argument("--preset", default=None,
                        help="measure this preset's perception config (e.g. camera-smoke) "
                             "instead of the default settings")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                        help="override the preset's config (as `stabledrive train --set`)")
    return parser


def main() -> None:
    args = build_parser().parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    device = torch.device(args.device)
    dtypes = [DTYPES[name] for name in args.dtypes.split(",")]
    if args.preset:
        # random weights of the preset's architecture and normalisation (nothing downloaded)
        preset = with_overrides(get_preset(args.preset), args.set).perception
        configs = [dataclasses.replace(preset, backbone_weights="none",
                                       backbone_norm=preset.resolved_backbone_norm)]
    else:
        configs = [default_config(*setting)
                   for setting in (SETTINGS[:1] if args.skip_resnet50 else SETTINGS)]
    parts = set(args.parts.split(","))
    if "forward" in parts:
        for cfg in configs:
            for dtype in dtypes:
                bench_model(cfg, dtype, device, args.repeats)
    if "aggregation" in parts:
        bench_aggregation(device, args.repeats)
        bench_aggregation_paths(device, args.repeats)
    if "train" in parts:
        for cfg in configs:
            for dtype in dtypes:
                bench_training(cfg, args.train_batch, args.train_steps, dtype, device)


if __name__ == "__main__":
    main()
