"""A training-only dense head: per-class centre heatmaps on one FPN level of every camera.

The sparse detector's gradient reaches the backbone only at the few thousand points where its
keypoints are sampled, each weighted by a softmax over cameras x levels x points. From random
weights the backbone then learns slowly what an object looks like. A dense auxiliary target --
every pixel of every camera told whether a box centre of class c projects near it (CenterNet's
heatmaps, as the 2-D auxiliary heads of StreamPETR / Far3D) -- gives the backbone that signal
directly. The head is used only by the perception stage's loss
(`training.perception.heatmap`); inference and the planner never run it, and its tensors
(``heatmap.*``) are not part of the front end a planner loads.

Shapes: B rows, V cameras, D channels, NC detection classes, h x w the level's map.
"""

from __future__ import annotations

import math

from torch import Tensor, nn

__all__ = ["HEATMAP_PRIOR", "HeatmapHead"]

#: Prior probability of the output bias (CenterNet's -2.19 logit).
HEATMAP_PRIOR = 0.1


class HeatmapHead(nn.Module):
    """(B, V, D, h, w) features -> (B, V, NC, h, w) centre-heatmap logits.

    A 3 x 3 convolution, ReLU and a 1 x 1 convolution to the classes, shared by all cameras.

    Args:
        channels: D. num_classes: NC. level: the pyramid level it reads (0 = stride 4).
    """

    def __init__(self, channels: int, num_classes: int, level: int) -> None:
        super().__init__()
        self.level = level
        self.body = nn.Sequential(nn.Conv2d(channels, channels, 3, padding=1), nn.ReLU(),
                                  nn.Conv2d(channels, num_classes, 1))
        last = self.body[-1]
        assert isinstance(last, nn.Conv2d) and last.bias is not None
        nn.init.constant_(last.bias, -math.log((1 - HEATMAP_PRIOR) / HEATMAP_PRIOR))

    def forward(self, pyramid: list[Tensor] | tuple[Tensor, ...]) -> Tensor:
        feature = pyramid[self.level]
        B, V = feature.shape[:2]
        logits = self.body(feature.flatten(0, 1))
        return logits.reshape(B, V, *logits.shape[1:])
