"""The camera dataset: JPEGs decoded in DataLoader workers, the SparseDrive image pipeline.

``CameraDataset(cache, cfg)[key]`` reads the six keyframe images of one cache sample from the
dataroot, decodes them (Pillow; ``torchvision.io``'s decoders are deprecated since 0.29), and
applies, per camera:

1. the geometric pipeline of ``camera_geometry.ImageAugmentation``: an antialiased bilinear
   resize, a crop keeping the bottom rows (the sky is cut), at training time also a random
   resize factor, horizontal offset, left-right flip and small rotation — with ``lidar2img``
   updated by the same matrix, so a 3-D point lands on the same image content;
2. at training time the photometric distortion of SparseDrive (brightness, contrast,
   saturation, hue, channel order; each with probability 1/2);
3. ImageNet normalisation.

Keys: ``dataset[i]`` is sample ``i`` of the cache; at training time ``dataset[(i, draw)]``
uses augmentation number ``draw``: the geometric part (shared by the six cameras) depends on
(seed, draw) only, so a trainer passes its step for a fresh draw every cycle, or the row's
segment id for SparseDrive's one-draw-per-sequence (``keep_consistent_seq_aug``); the
photometric part also depends on the sample and camera. Every draw is reproducible in any
worker.
Items are ``CameraItem``s; ``collate_camera_items`` turns a list of them into a
``CameraBatch`` and padded ``DetectionTargets``.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import numpy as np
import torch
import torch.nn.functional as F
from PIL import Image, UnidentifiedImageError
from torch import Tensor

from stabledrive.camera_geometry import (ImageAugmentation, image_transform_4x4,
                                         random_augmentation, rotation_matrix,
                                         inference_augmentation)
from stabledrive.camera_types import CameraBatch, DetectionTargets, detection_labels
from stabledrive.config import CameraInputConfig
from stabledrive.data.cache import PlanningCache
from stabledrive.data.nuscenes import DataError
from stabledrive.nuscenes_names import CAMERA_CHANNELS

#: ImageNet statistics of RGB pixels on the 0-255 scale (torchvision's ResNet weights).
IMAGENET_MEAN = (123.675, 116.28, 103.53)
IMAGENET_STD = (58.395, 57.12, 57.375)


class CameraInputError(DataError):
    """A camera input that cannot be read, in one line even from a DataLoader worker.

    torch re-raises a worker's exception in the main process by calling its class with the
    worker's whole traceback as the message ("Caught ... in DataLoader worker process 0.
    Original Traceback ..."); this class keeps only the original one-line message.
    """

    def __init__(self, message: str) -> None:
        super().__init__(worker_original_message(message, type(self).__name__))


def worker_original_message(message: str, class_name: str) -> str:
    """The original message inside torch's worker re-raise text (``message`` itself when it is
    not one): the last traceback line, less its ``module.ClassName: `` prefix."""
    if not (message.startswith("Caught ") and "\nOriginal Traceback" in message):
        return message
    last = message.rstrip().splitlines()[-1]
    prefix, separator, original = last.partition(f"{class_name}: ")
    where = message.splitlines()[0].removeprefix(f"Caught {class_name} ").rstrip(".")
    return f"{original if separator else last} ({where})"


def read_image(path: Path, expected_size: tuple[int, int], context: str) -> Tensor:
    """Decode one camera JPEG into a (3, H, W) float32 RGB tensor on the 0-255 scale.

    Raises:
        DataError naming ``context`` (sample and channel) and the file: missing, unreadable,
            truncated or not the expected (width, height).
    """
    if not path.is_file():
        raise CameraInputError(f"{context}: image file not found: {path}")
    try:
        with Image.open(path) as image:
            image.load()  # Pillow raises here on a truncated file
            rgb = np.asarray(image.convert("RGB"))
    except (OSError, UnidentifiedImageError, SyntaxError) as error:
        raise CameraInputError(f"{context}: cannot decode image {path} ({error})") from None
    height, width = rgb.shape[:2]
    if (width, height) != tuple(expected_size):
        raise CameraInputError(f"{context}: image {path} is {width} x {height} px, its "
                               f"sample_data record says {expected_size[0]} x "
                               f"{expected_size[1]}")
    return torch.from_numpy(rgb.copy()).permute(2, 0, 1).to(torch.float32)  # (3, H, W)


def apply_geometry(image: Tensor, augmentation: ImageAugmentation) -> Tensor:
    """The geometric pipeline on a (C, H, W) float image -> (C, out_h, out_w).

    Realises the edge-pixel map ``augmentation.matrix()``: an antialiased bilinear resize
    (``align_corners=False``: u -> s u on pixel edges), a crop with zero padding, a mirror, a
    bilinear rotation about the centre with zero fill. (Antialiasing truncates its filter to
    whole pixels, so content can sit up to ~0.05 source px off the exact map; the map itself is
    exact.)
    """
    a = augmentation
    if image.shape[-2:] != (a.source_height, a.source_width):
        raise ValueError(f"apply_geometry: image is {tuple(image.shape[-2:])}, the augmentation "
                         f"expects ({a.source_height}, {a.source_width})")
    resized = F.interpolate(image[None], size=(a.resized_height, a.resized_width),
                            mode="bilinear", align_corners=False, antialias=True)[0]
    out = image.new_zeros(image.shape[0], a.output_height, a.output_width)
    # Intersection of the crop window with the resized image, in both images' pixels.
    top, left = max(a.crop_top, 0), max(a.crop_left, 0)
    bottom = min(a.crop_top + a.output_height, a.resized_height)
    right = min(a.crop_left + a.output_width, a.resized_width)
    if bottom > top and right > left:
        out[:, top - a.crop_top:bottom - a.crop_top, left - a.crop_left:right - a.crop_left] = \
            resized[:, top:bottom, left:right]
    if a.flip:
        out = out.flip(-1)
    if a.rotation_deg:
        out = _rotate(out, a.rotation_deg)
    return out


def _rotate(image: Tensor, angle_deg: float) -> Tensor:
    """Rotate (C, H, W) content counter-clockwise on screen about its centre (bilinear)."""
    C, H, W = image.shape
    source_from_output = torch.from_numpy(np.linalg.inv(rotation_matrix(angle_deg, W, H)))
    # Edge pixels of the output pixel centres, and the source position each one reads.
    v, u = torch.meshgrid(torch.arange(H, dtype=torch.float64) + 0.5,
                          torch.arange(W, dtype=torch.float64) + 0.5, indexing="ij")
    m = source_from_output
    su = m[0, 0] * u + m[0, 1] * v + m[0, 2]  # (H, W)
    sv = m[1, 0] * u + m[1, 1] * v + m[1, 2]
    grid = torch.stack([2 * su / W - 1, 2 * sv / H - 1], dim=-1)  # (H, W, 2)
    return F.grid_sample(image[None], grid[None].to(image.dtype), mode="bilinear",
                         padding_mode="zeros", align_corners=False)[0]


def photometric_distortion(image: Tensor, rng: np.random.Generator, cfg: CameraInputConfig
                           ) -> Tensor:
    """SparseDrive's photometric distortion of a (3, H, W) RGB image on the 0-255 scale.

    Each step with probability 1/2: brightness shift, contrast scale (before or after the colour
    steps, a fair coin), saturation scale, hue shift, random channel order. Values are clipped
    to [0, 255] before the colour steps (they work on a [0, 1] image); geometry is untouched.
    """
    from torchvision.transforms.v2 import functional as TF

    x = image.clone()
    if rng.integers(2):
        x = x + float(rng.uniform(-cfg.brightness_delta, cfg.brightness_delta))
    contrast_first = bool(rng.integers(2))
    contrast = float(rng.uniform(*cfg.contrast_range)) if rng.integers(2) else 1.0
    if contrast_first:
        x = x * contrast
    x = x.clamp(0.0, 255.0) / 255.0
    if rng.integers(2):
        x = TF.adjust_saturation(x, float(rng.uniform(*cfg.saturation_range)))
    if rng.integers(2):
        x = TF.adjust_hue(x, float(rng.uniform(-cfg.hue_delta_deg, cfg.hue_delta_deg)) / 360.0)
    x = x * 255.0
    if not contrast_first:
        x = x * contrast
    if rng.integers(2):
        x = x[torch.from_numpy(rng.permutation(3))]
    return x


def normalize_imagenet(image: Tensor) -> Tensor:
    """(3, H, W) RGB on the 0-255 scale -> ImageNet-normalised."""
    mean = image.new_tensor(IMAGENET_MEAN)[:, None, None]
    std = image.new_tensor(IMAGENET_STD)[:, None, None]
    return (image - mean) / std


@dataclass(frozen=True)
class CameraItem:
    """One sample from ``CameraDataset`` (B = 1), before collation."""

    cameras: CameraBatch
    targets: DetectionTargets
    augmentations: tuple[ImageAugmentation, ...]


class CameraDataset(torch.utils.data.Dataset):
    """Camera inputs (and detection targets) of the samples of a planning cache.

    Args:
        cache: an opened planning cache (with camera fields: builder version >= 2).
        cfg: image pipeline settings.
        train: draw random augmentations (else the deterministic test pipeline).
        seed: seeds the augmentation draws together with the key.
        dataroot: where the images are; default the cache manifest's dataroot.
    """

    def __init__(self, cache: PlanningCache, cfg: CameraInputConfig, train: bool = False,
                 seed: int = 0, dataroot: str | Path | None = None) -> None:
        missing = [f for f in ("camera_present", "camera_lidar2img") if f not in cache.arrays]
        if missing:
            raise DataError(f"{cache.root}: no camera fields ({missing}); rebuild the cache "
                            f"with `stabledrive data build`")
        self.cache = cache
        self.cfg = cfg
        self.train = train
        self.seed = seed
        self.dataroot = Path(dataroot if dataroot is not None else cache.manifest["dataroot"])

    def __len__(self) -> int:
        return self.cache.num_samples

    def samples_with_all_cameras(self) -> np.ndarray:
        """Cache indices of the samples that have all six cameras."""
        return np.nonzero(self.cache.arrays["camera_present"].all(axis=1))[0]

    def __getitem__(self, key: int | tuple[int, int]) -> CameraItem:
        index, draw = (key, 0) if isinstance(key, (int, np.integer)) else key
        index = int(index)
        a = self.cache.arrays
        if not 0 <= index < self.cache.num_samples:
            raise IndexError(f"sample index {index} not in [0, {self.cache.num_samples})")
        token = str(a["sample_token"][index])
        context = f"sample {token} ({a['scene_name'][index]} k{a['index_in_scene'][index]})"
        absent = [c for c, ok in zip(CAMERA_CHANNELS, a["camera_present"][index]) if not ok]
        if absent:
            raise CameraInputError(
                f"{context}: no {absent[0]} image (missing: {', '.join(absent)}); camera "
                f"inputs need all six cameras, which "
                f"{int(a['camera_present'].all(axis=1).sum())} samples of this cache have")
        cfg = self.cfg
        images, projections, augmentations = [], [], []
        for v, channel in enumerate(CAMERA_CHANNELS):
            width, height = (int(x) for x in a["camera_image_size"][index, v])
            image = read_image(self.dataroot / str(a["camera_image_path"][index, v]),
                               (width, height), f"{context} {channel}")
            if self.train:
                # One geometric draw for all six cameras (a fresh generator per camera gives
                # the same draw), depending on (seed, draw) only, as SparseDrive draws one per
                # sample; the photometric draw differs per camera and sample.
                aug = random_augmentation(np.random.default_rng([self.seed, int(draw)]), width,
                                          height, cfg.image_width, cfg.image_height,
                                          cfg.resize_range, cfg.rotation_range_deg, cfg.flip)
            else:
                aug = inference_augmentation(width, height, cfg.image_width, cfg.image_height)
            image = apply_geometry(image, aug)
            if self.train and cfg.photometric:
                image = photometric_distortion(
                    image, np.random.default_rng([self.seed, int(draw), index, v]), cfg)
            images.append(normalize_imagenet(image))
            # The cached lidar2img is in calibration pixels of the original image.
            projections.append(image_transform_4x4(aug.network_matrix())
                               @ a["camera_lidar2img"][index, v])
            augmentations.append(aug)
        V = len(CAMERA_CHANNELS)
        cameras = CameraBatch(
            sample_tokens=(token,),
            images=torch.stack(images)[None],
            lidar2img=torch.from_numpy(np.stack(projections)[None]).to(torch.float32),
            camera_mask=torch.ones(1, V, dtype=torch.bool),
            scene_ids=torch.tensor([int(a["scene_id"][index])]),
            timestamps_us=torch.tensor([int(a["timestamp_us"][index])]),
            lidar2global=torch.from_numpy(a["lidar2global"][index][None].copy()),
            reset=torch.zeros(1, dtype=torch.bool),
        )
        return CameraItem(cameras, detection_targets(self.cache, [index]), tuple(augmentations))


def collate_camera_items(items: Sequence[CameraItem]) -> tuple[CameraBatch, DetectionTargets]:
    """Stack items into a ``CameraBatch`` and ``DetectionTargets`` padded to the largest G."""
    cameras = CameraBatch.collate([item.cameras for item in items])
    G = max(int(item.targets.mask.shape[1]) for item in items)
    padded = [pad_targets(item.targets, G) for item in items]
    return cameras, DetectionTargets.collate(padded)


def detection_rows(cache: PlanningCache, indices: Sequence[int]) -> list[np.ndarray]:
    """Per sample, the cache agent rows that are detection targets, in target order: the ten
    detection classes with at least one lidar or radar point."""
    a = cache.arrays
    offsets = cache.offsets["agent_counts"]
    rows: list[np.ndarray] = []
    for i in indices:
        start, stop = int(offsets[i]), int(offsets[i + 1])
        _, is_class = detection_labels(a["agent_category"][start:stop])
        keep = is_class & (a["agent_num_points"][start:stop] > 0)
        rows.append(start + np.nonzero(keep)[0])
    return rows


def detection_targets(cache: PlanningCache, indices: Sequence[int]) -> DetectionTargets:
    """GT boxes of the given cache samples, padded to the largest count.

    Keeps the annotations of the ten detection classes with at least one lidar or radar point
    (what the devkit evaluator keeps); boxes are in each sample's LIDAR_TOP frame.
    """
    a = cache.arrays
    rows = detection_rows(cache, indices)
    B, G = len(rows), max((len(r) for r in rows), default=0)
    centre = np.zeros((B, G, 3))
    size = np.zeros((B, G, 3))
    yaw = np.zeros((B, G))
    velocity = np.zeros((B, G, 2))
    velocity_mask = np.zeros((B, G), dtype=bool)
    label = np.zeros((B, G), dtype=np.int64)
    mask = np.zeros((B, G), dtype=bool)
    for b, r in enumerate(rows):
        n = len(r)
        centre[b, :n, :2] = a["agent_xy"][r]
        centre[b, :n, 2] = a["agent_z"][r]
        length, width, height = a["agent_size"][r].T  # the planning cache stores l, w, h
        size[b, :n] = np.stack([width, length, height], axis=-1)
        yaw[b, :n] = a["agent_yaw"][r]
        velocity[b, :n] = a["agent_box_velocity"][r]
        velocity_mask[b, :n] = a["agent_box_velocity_mask"][r]
        label[b, :n] = detection_labels(a["agent_category"][r])[0]
        mask[b, :n] = True
    f32 = torch.float32
    return DetectionTargets(
        center=torch.from_numpy(centre).to(f32), size=torch.from_numpy(size).to(f32),
        yaw=torch.from_numpy(yaw).to(f32), velocity=torch.from_numpy(velocity).to(f32),
        velocity_mask=torch.from_numpy(velocity_mask), label=torch.from_numpy(label),
        mask=torch.from_numpy(mask))


def pad_targets(targets: DetectionTargets, num_boxes: int) -> DetectionTargets:
    """``targets`` with the G axis zero-padded (mask False) to ``num_boxes``."""
    extra = num_boxes - int(targets.mask.shape[1])
    if extra < 0:
        raise ValueError(f"pad_targets: {targets.mask.shape[1]} boxes do not fit in {num_boxes}")

    def pad(x: Tensor) -> Tensor:
        shape = (x.shape[0], extra) + tuple(x.shape[2:])
        return torch.cat([x, x.new_zeros(shape)], dim=1)

    return DetectionTargets(**{name: pad(getattr(targets, name)) for name in
                               ("center", "size", "yaw", "velocity", "velocity_mask", "label",
                                "mask")})
