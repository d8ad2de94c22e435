"""Detections against ground truth for one sample: a BEV panel and the six camera images.

Boxes are given in the sample's current LIDAR_TOP frame (x right, y forward). The BEV shows the
footprints (GT green, detections orange, their score beside them); each camera panel draws the
3-D box edges projected with the cache's ``camera_lidar2img`` over the original JPEG.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from matplotlib.figure import Figure

from stabledrive.camera_geometry import project_points
from stabledrive.data.cache import PlanningCache
from stabledrive.geometry import box_corners
from stabledrive.nuscenes_names import CAMERA_CHANNELS
from stabledrive.outputs import write_figure

GT_COLOUR = "tab:green"
DETECTION_COLOUR = "tab:orange"

# Corner order of `box_corners_3d`: 4 bottom corners (front-left, rear-left, rear-right,
# front-right), then the 4 top corners in the same order.
_EDGES = ((0, 1), (1, 2), (2, 3), (3, 0), (4, 5), (5, 6), (6, 7), (7, 4),
          (0, 4), (1, 5), (2, 6), (3, 7))


@dataclass(frozen=True)
class BoxSet:
    """Boxes of one sample in its lidar frame.

    Attributes:
        center: (M, 3) box centres [m]. size: (M, 3) width, length, height [m].
        yaw: (M,) heading [rad]. score: (M,) confidence (ones for GT).
    """

    center: NDArray[np.float64]
    size: NDArray[np.float64]
    yaw: NDArray[np.float64]
    score: NDArray[np.float64]


def box_corners_3d(center: NDArray[np.float64], size: NDArray[np.float64],
                   yaw: NDArray[np.float64]) -> NDArray[np.float64]:
    """(M, 8, 3) corners of boxes (M, 3) / (M, 3) width-length-height / (M,) yaw [m]."""
    footprint = box_corners(center[:, :2], size[:, 1], size[:, 0], yaw)  # (M, 4, 2)
    bottom = center[:, 2:3] - size[:, 2:3] / 2
    top = center[:, 2:3] + size[:, 2:3] / 2
    low = np.concatenate([footprint, np.repeat(bottom[:, None], 4, axis=1)], axis=-1)
    high = np.concatenate([footprint, np.repeat(top[:, None], 4, axis=1)], axis=-1)
    return np.concatenate([low, high], axis=1)


#: The camera panels of the detection figure, rows of three left to right (front, then back).
CAMERA_PANEL_ORDER = ("CAM_FRONT_LEFT", "CAM_FRONT", "CAM_FRONT_RIGHT",
                      "CAM_BACK_LEFT", "CAM_BACK", "CAM_BACK_RIGHT")


def sample_detections_figure(cache: PlanningCache, index: int, gt: BoxSet, detections: BoxSet,
                             score_threshold: float = 0.3, bev_range_m: float = 50.0,
                             dataroot: str | Path | None = None) -> Figure:
    """The BEV + six-camera figure of cache sample ``index`` (all six images are read here);
    detections below ``score_threshold`` are not drawn. Save it with ``save_figure``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from stabledrive.data.camera_dataset import read_image

    a = cache.arrays
    root = Path(dataroot if dataroot is not None else cache.manifest["dataroot"])
    token = str(a["sample_token"][index])
    context = f"sample {token} ({a['scene_name'][index]} k{a['index_in_scene'][index]})"
    shown = detections.score >= score_threshold
    fig = plt.figure(figsize=(20, 8))
    grid = fig.add_gridspec(2, 4, width_ratios=[1.3, 1, 1, 1])
    bev = fig.add_subplot(grid[:, 0])
    # GT wide and solid underneath, detections thin and dashed on top: both stay visible
    # where they coincide.
    styles = ((gt, np.ones(len(gt.yaw), bool), GT_COLOUR, "GT", 2.0, "-"),
              (detections, shown, DETECTION_COLOUR, "detections", 0.8, "--"))
    for boxes, keep, colour, label, line_width, line in styles:
        corners = box_corners(boxes.center[keep, :2], boxes.size[keep, 1], boxes.size[keep, 0],
                              boxes.yaw[keep])
        for k, c in enumerate(corners):
            closed = np.vstack([c, c[:1]])
            bev.plot(closed[:, 0], closed[:, 1], color=colour, lw=line_width, ls=line,
                     label=label if k == 0 else None)
            bev.plot(c[[0, 3], 0], c[[0, 3], 1], color=colour, lw=2 * line_width)  # front
        if colour == DETECTION_COLOUR:
            for centre, score in zip(boxes.center[keep], boxes.score[keep]):
                bev.text(centre[0], centre[1], f"{score:.2f}", fontsize=6, color=colour)
    bev.plot([0], [0], marker="^", color="black", ms=8, label="ego (lidar origin)")
    bev.set_xlim(-bev_range_m, bev_range_m)
    bev.set_ylim(-bev_range_m, bev_range_m)
    bev.set_aspect("equal")
    bev.set_xlabel("x, right [m]")
    bev.set_ylabel("y, forward [m]")
    bev.legend(loc="upper right", fontsize=8)
    bev.set_title(f"{context}\nBEV: {int(shown.sum())} detections (score >= "
                  f"{score_threshold}), {len(gt.yaw)} GT", fontsize=9)
    for v, channel in enumerate(CAMERA_CHANNELS):
        panel = CAMERA_PANEL_ORDER.index(channel)  # left to right as the driver sees them
        ax = fig.add_subplot(grid[panel // 3, 1 + panel % 3])
        width, height = (int(x) for x in a["camera_image_size"][index, v])
        image = read_image(root / str(a["camera_image_path"][index, v]), (width, height),
                           f"{context} {channel}")
        ax.imshow(image.permute(1, 2, 0).numpy().astype(np.uint8))
        for boxes, keep, colour, _, line_width, line in styles:
            if not keep.any():
                continue
            corners = box_corners_3d(boxes.center[keep], boxes.size[keep], boxes.yaw[keep])
            uv, depth = project_points(a["camera_lidar2img"][index, v], corners)  # (M, 8, 2)
            for box_uv, box_depth in zip(uv, depth):
                # Only boxes wholly in front of the camera and touching the image.
                if (box_depth <= 0.1).any():
                    continue
                if (box_uv[:, 0].max() < 0 or box_uv[:, 0].min() > width
                        or box_uv[:, 1].max() < 0 or box_uv[:, 1].min() > height):
                    continue
                for i, j in _EDGES:
                    ax.plot(box_uv[[i, j], 0], box_uv[[i, j], 1], color=colour,
                            lw=line_width / 2, ls=line)
        ax.set_xlim(0, width)
        ax.set_ylim(height, 0)
        ax.set_axis_off()
        ax.set_title(channel, fontsize=9)
    fig.tight_layout()
    return fig


def save_figure(fig: Figure, out_path: str | Path) -> Path:
    """Write a figure as PNG through `stabledrive.outputs`; closes it."""
    import matplotlib.pyplot as plt

    out = Path(out_path)
    try:
        write_figure(fig, out, dpi=80)
    finally:
        plt.close(fig)
    return out
