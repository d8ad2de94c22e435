"""Online-map average precision by Chamfer distance (the MapTR / SparseDrive protocol).

Per class and per threshold tau in (0.5, 1.0, 1.5) m:

1. every polyline, predicted or ground truth, is resampled to ``interp_points`` (200) points
   evenly spaced in arc length;
2. the Chamfer distance of a prediction and a GT polyline is the mean of the two directed mean
   nearest-point distances, ((1/n) sum_i min_j |p_i - g_j| + (1/n) sum_j min_i |p_i - g_j|) / 2;
3. within each sample, predictions are visited in descending score; each is compared with its
   *nearest* GT polyline only: a true positive if that distance is <= tau and that GT is not yet
   taken, otherwise a false positive (it is not offered the second-nearest GT);
4. over all samples the predictions are sorted by score, cumulative TP/FP give precision and
   recall (recall over the class's GT count), and AP is the area under the precision envelope
   (VOC "area" mode).

A class's AP is the mean over the thresholds; mAP is the mean over classes. Decision where the
upstream code is silent: a class without any GT polyline in the evaluated samples has no AP (NaN,
reported, left out of the mean), since its recall is undefined.

Inputs are plain arrays in one frame (the current lidar frame, metres); nothing here reads a
dataset and no input is modified.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from scipy.spatial.distance import cdist

from stabledrive.data.map_targets import resample_polyline

#: Chamfer thresholds of the protocol [m].
MAP_AP_THRESHOLDS_M: tuple[float, ...] = (0.5, 1.0, 1.5)
#: Points per polyline for the distance (the protocol's resampling).
INTERP_POINTS = 200


@dataclass(frozen=True)
class MapPolylines:
    """The polylines of one sample, predicted or ground truth.

    Attributes:
        points: (L, N, 2) float polyline points [m], current lidar frame (N >= 2).
        labels: (L,) int64 class index into the evaluation's class names.
        scores: (L,) float confidence in [0, 1] (predictions; ignored for ground truth).
    """

    points: NDArray[np.floating]
    labels: NDArray[np.int64]
    scores: NDArray[np.floating]

    @staticmethod
    def ground_truth(points: NDArray[np.floating], labels: NDArray[np.int64]) -> MapPolylines:
        """GT polylines (no scores)."""
        return MapPolylines(points, labels, np.ones(len(labels)))

    def check(self, name: str) -> None:
        """A clear error naming ``name`` and the field if shapes disagree."""
        points = np.asarray(self.points)
        if points.ndim != 3 or points.shape[-1] != 2 or (len(points) and points.shape[1] < 2):
            raise ValueError(f"{name}.points: expected (L, N >= 2, 2), got {points.shape}")
        for field in ("labels", "scores"):
            value = np.asarray(getattr(self, field))
            if value.shape != (len(points),):
                raise ValueError(f"{name}.{field}: expected ({len(points)},), got {value.shape}")
        if not np.isfinite(points).all() or not np.isfinite(np.asarray(self.scores)).all():
            raise ValueError(f"{name}: contains NaN or inf")


@dataclass(frozen=True)
class MapAPResult:
    """Map AP over a set of samples.

    Attributes:
        class_names: the evaluated classes, in label order.
        thresholds_m: the Chamfer thresholds [m].
        ap: (classes, thresholds) float64 AP per class and threshold (NaN: class without GT).
        num_gt: (classes,) int64 GT polylines per class.
        num_predictions: (classes,) int64 predicted polylines per class.
    """

    class_names: tuple[str, ...]
    thresholds_m: tuple[float, ...]
    ap: NDArray[np.float64]
    num_gt: NDArray[np.int64]
    num_predictions: NDArray[np.int64]

    @property
    def class_ap(self) -> NDArray[np.float64]:
        """(classes,) AP of each class: its mean over the thresholds."""
        return self.ap.mean(axis=1)

    @property
    def mean_ap(self) -> float:
        """mAP over the classes that have GT (NaN if none has)."""
        values = self.class_ap[self.num_gt > 0]
        return float(values.mean()) if len(values) else float("nan")

    def as_dict(self) -> dict[str, float]:
        """Flat JSON-ready values: ``<class>/AP@<tau>``, ``<class>/AP`` and ``mAP``."""
        out: dict[str, float] = {}
        for c, name in enumerate(self.class_names):
            for t, tau in enumerate(self.thresholds_m):
                out[f"{name}/AP@{tau:g}"] = float(self.ap[c, t])
            out[f"{name}/AP"] = float(self.class_ap[c])
        out["mAP"] = self.mean_ap
        return out


def chamfer_distances(predictions: NDArray[np.floating], ground_truth: NDArray[np.floating],
                      block: int = 16) -> NDArray[np.float64]:
    """Symmetric Chamfer distance of every (prediction, GT) pair.

    Args:
        predictions: (M, n, 2) resampled polylines [m].
        ground_truth: (G, n, 2) resampled polylines [m].
        block: predictions per block (bounds memory to block * G * n * n floats).

    Returns:
        (M, G) float64: (mean_i min_j d_ij + mean_j min_i d_ij) / 2.
    """
    pred = np.asarray(predictions, dtype=np.float64)
    gt = np.asarray(ground_truth, dtype=np.float64)
    out = np.zeros((len(pred), len(gt)))
    if not len(pred) or not len(gt):
        return out
    G, n = gt.shape[:2]
    for start in range(0, len(pred), block):
        p = pred[start:start + block]  # (m, n, 2)
        d = cdist(p.reshape(-1, 2), gt.reshape(-1, 2)).reshape(len(p), n, G, n)  # (m, n, G, n)
        out[start:start + block] = 0.5 * (d.min(axis=3).mean(axis=1) + d.min(axis=1).mean(axis=2))
    return out


def match_sample(distances: NDArray[np.floating], scores: NDArray[np.floating],
                 threshold_m: float) -> NDArray[np.bool_]:
    """True positives of one sample and class (protocol step 3).

    Args:
        distances: (M, G) Chamfer distances of its predictions to its GT polylines [m].
        scores: (M,) prediction scores.
        threshold_m: the distance at or below which a prediction may match [m].

    Returns:
        (M,) bool, True where the prediction is a true positive (the rest are false positives).
    """
    M, G = distances.shape
    true_positive = np.zeros(M, dtype=bool)
    if G == 0:
        return true_positive
    nearest = distances.argmin(axis=1)
    nearest_distance = distances[np.arange(M), nearest]
    taken = np.zeros(G, dtype=bool)
    for i in np.argsort(-np.asarray(scores), kind="stable"):
        if nearest_distance[i] <= threshold_m and not taken[nearest[i]]:
            taken[nearest[i]] = True
            true_positive[i] = True
    return true_positive


def average_precision(true_positive: NDArray[np.bool_], scores: NDArray[np.floating],
                      num_gt: int) -> float:
    """Area under the precision envelope of score-ranked detections (VOC "area" mode).

    Args:
        true_positive: (M,) bool over all samples' predictions of a class.
        scores: (M,) their scores.
        num_gt: GT polylines of the class (> 0).

    Returns:
        AP in [0, 1].
    """
    if num_gt <= 0:
        raise ValueError(f"average_precision: num_gt must be > 0, got {num_gt}")
    order = np.argsort(-np.asarray(scores), kind="stable")
    tp = np.cumsum(true_positive[order].astype(np.float64))
    fp = np.cumsum(~true_positive[order]).astype(np.float64)
    recall = tp / num_gt
    precision = tp / np.maximum(tp + fp, np.finfo(np.float64).eps)
    recall = np.concatenate([[0.0], recall, [1.0]])
    precision = np.concatenate([[0.0], precision, [0.0]])
    precision = np.maximum.accumulate(precision[::-1])[::-1]  # the envelope
    steps = np.nonzero(recall[1:] != recall[:-1])[0]
    return float(np.sum((recall[steps + 1] - recall[steps]) * precision[steps + 1]))


def map_average_precision(predictions: Sequence[MapPolylines],
                          ground_truth: Sequence[MapPolylines], class_names: Sequence[str],
                          thresholds_m: Sequence[float] = MAP_AP_THRESHOLDS_M,
                          interp_points: int = INTERP_POINTS) -> MapAPResult:
    """Map AP of predictions against ground truth, sample by sample (see the module docstring).

    Args:
        predictions: one ``MapPolylines`` per sample.
        ground_truth: one ``MapPolylines`` per sample, aligned with ``predictions``.
        class_names: names of the label indices 0 .. C-1.
        thresholds_m: Chamfer thresholds [m].
        interp_points: points per polyline for the distance.

    Returns:
        ``MapAPResult``.
    """
    if len(predictions) != len(ground_truth):
        raise ValueError(f"map_average_precision: {len(predictions)} prediction samples but "
                         f"{len(ground_truth)} ground-truth samples")
    C, taus = len(class_names), tuple(float(t) for t in thresholds_m)
    hits: list[list[list[NDArray[np.bool_]]]] = [[[] for _ in taus] for _ in range(C)]
    all_scores: list[list[NDArray[np.float64]]] = [[] for _ in range(C)]
    num_gt = np.zeros(C, np.int64)
    num_pred = np.zeros(C, np.int64)
    for index, (pred, gt) in enumerate(zip(predictions, ground_truth)):
        pred.check(f"predictions[{index}]")
        gt.check(f"ground_truth[{index}]")
        for sample, name in ((pred, "predictions"), (gt, "ground_truth")):
            labels = np.asarray(sample.labels)
            if len(labels) and (labels.min() < 0 or labels.max() >= C):
                raise ValueError(f"{name}[{index}].labels: must lie in [0, {C}), got "
                                 f"[{labels.min()}, {labels.max()}]")
        for c in range(C):
            p_rows = np.nonzero(np.asarray(pred.labels) == c)[0]
            g_rows = np.nonzero(np.asarray(gt.labels) == c)[0]
            num_gt[c] += len(g_rows)
            num_pred[c] += len(p_rows)
            if not len(p_rows):
                continue
            scores = np.asarray(pred.scores, dtype=np.float64)[p_rows]
            p_lines = np.stack([resample_polyline(line, interp_points)
                                for line in np.asarray(pred.points)[p_rows]])
            g_lines = (np.stack([resample_polyline(line, interp_points)
                                 for line in np.asarray(gt.points)[g_rows]])
                       if len(g_rows) else np.zeros((0, interp_points, 2)))
            distances = chamfer_distances(p_lines, g_lines)
            all_scores[c].append(scores)
            for t, tau in enumerate(taus):
                hits[c][t].append(match_sample(distances, scores, tau))
    ap = np.full((C, len(taus)), np.nan)
    for c in range(C):
        if num_gt[c] == 0:
            continue
        scores = np.concatenate(all_scores[c]) if all_scores[c] else np.zeros(0)
        for t in range(len(taus)):
            tp = np.concatenate(hits[c][t]) if hits[c][t] else np.zeros(0, bool)
            ap[c, t] = average_precision(tp, scores, int(num_gt[c])) if len(tp) else 0.0
    return MapAPResult(class_names=tuple(class_names), thresholds_m=taus, ap=ap,
                       num_gt=num_gt, num_predictions=num_pred)


def map_predictions(points: NDArray[np.floating], class_logits: NDArray[np.floating]
                    ) -> list[MapPolylines]:
    """The evaluated predictions of a map head's final layer, SparseDrive's decoding: per row,
    the M best (instance, class) pairs by sigmoid score over all M x C pairs.

    Args:
        points: (B, M, N, 2) predicted polylines [m].
        class_logits: (B, M, C) class logits.

    Returns:
        One ``MapPolylines`` per row (M entries).
    """
    logits = np.asarray(class_logits, dtype=np.float64)
    B, M, C = logits.shape
    scores = 1.0 / (1.0 + np.exp(-logits.reshape(B, M * C)))
    out = []
    for b in range(B):
        best = np.argsort(-scores[b], kind="stable")[:M]
        out.append(MapPolylines(points=np.asarray(points[b])[best // C],
                                labels=(best % C).astype(np.int64), scores=scores[b, best]))
    return out
