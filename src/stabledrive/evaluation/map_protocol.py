"""Which map GT the map AP scores against: the bundled protocol or SparseDrive's.

``MapHeadConfig.evaluation_protocol`` picks one (``map_evaluation``):

* ``"bundled"`` (the default): the map head's training targets at full resolution — every
  polyline of a head class clipped to the ROI, pieces shorter than 1 m dropped, not simplified,
  the head's classes.
* ``"upstream"``: SparseDrive's evaluation GT (its ``eval_pipeline``'s ``VectorizeMap(
  simplify=True)``): no length filter, each clipped piece simplified by shapely's
  ``simplify(0.2, preserve_topology=True)``. Its classes are ``ped_crossing`` / ``divider``
  (lane and road dividers) / ``boundary`` (``UPSTREAM_MAP_CLASSES``) when the head's classes
  provide all three (a head trained on the nuScenes map expansion); otherwise (the bundled
  lanes have no pedestrian crossings) the head's own classes stay, and the report labels them
  "bundled-lanes fallback classes".

Predictions and GT are relabelled to the evaluation's classes the same way; a prediction or GT
piece of a head class outside them (e.g. a lane centreline under upstream's classes) is left
out. A GT-as-prediction run scores mAP 1.0 under either protocol as long as the predictions are
the evaluation GT itself (resampled to the head's points): see ``docs/camera.md`` for why the
training targets do not (nearest-GT-only matching on near-duplicate lane connectors).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import shapely
from numpy.typing import NDArray

from stabledrive.config import MapHeadConfig
from stabledrive.data.maps import (BUNDLED_CLASSES_LABEL, UPSTREAM_CLASSES_LABEL,
                                   UPSTREAM_MAP_CLASSES)
from stabledrive.evaluation.map_ap import MapPolylines

__all__ = ["MapEvaluation", "SIMPLIFY_TOLERANCE_M", "map_evaluation",
           "simplify_pieces"]

#: Tolerance of the evaluation GT's simplification [m] (upstream's ``simplify(0.2)``).
SIMPLIFY_TOLERANCE_M = 0.2
#: Pieces shorter than this are dropped by the bundled protocol [m].
BUNDLED_MIN_LENGTH_M = 1.0


@dataclass(frozen=True)
class MapEvaluation:
    """How one map head's output is scored.

    Attributes:
        protocol: ``"upstream"`` or ``"bundled"``.
        class_names: the evaluated classes, in label order.
        classes_label: what those classes are, for the reports (``"upstream classes"``,
            ``"bundled-lanes fallback classes"`` or ``"head classes"``).
        class_of_head_class: (head classes,) int64 evaluated class of each head class (-1:
            not evaluated).
        min_length_m: GT pieces shorter than this are dropped [m].
        simplify_m: tolerance of the GT's simplification [m] (None: not simplified).
    """

    protocol: str
    class_names: tuple[str, ...]
    classes_label: str
    class_of_head_class: NDArray[np.int64]
    min_length_m: float
    simplify_m: float | None

    def relabel(self, polylines: MapPolylines) -> MapPolylines:
        """``polylines`` labelled by head class -> labelled by evaluated class (pieces of a head
        class that is not evaluated are left out)."""
        labels = self.class_of_head_class[np.asarray(polylines.labels, dtype=np.int64)]
        keep = labels >= 0
        return MapPolylines(np.asarray(polylines.points)[keep], labels[keep],
                            np.asarray(polylines.scores)[keep])


def map_evaluation(head: MapHeadConfig) -> MapEvaluation:
    """The evaluation of ``head``'s map output under its ``evaluation_protocol`` (module
    docstring)."""
    identity = np.arange(len(head.classes), dtype=np.int64)
    if head.evaluation_protocol == "bundled":
        return MapEvaluation("bundled", tuple(head.classes), "head classes", identity,
                             BUNDLED_MIN_LENGTH_M, None)
    upstream = {kind: c for c, kinds in enumerate(UPSTREAM_MAP_CLASSES.values())
                for kind in kinds}
    covered = {upstream[name] for name in head.classes if name in upstream}
    if len(covered) == len(UPSTREAM_MAP_CLASSES):
        mapping = np.asarray([upstream.get(name, -1) for name in head.classes], dtype=np.int64)
        return MapEvaluation("upstream", tuple(UPSTREAM_MAP_CLASSES), UPSTREAM_CLASSES_LABEL,
                             mapping, 0.0, SIMPLIFY_TOLERANCE_M)
    return MapEvaluation("upstream", tuple(head.classes), BUNDLED_CLASSES_LABEL,
                         identity, 0.0, SIMPLIFY_TOLERANCE_M)


def simplify_pieces(pieces: Sequence[NDArray[np.floating]], tolerance_m: float
                    ) -> list[NDArray[np.float64]]:
    """Each (M_i, 2) polyline simplified as upstream's evaluation GT: shapely's Douglas-Peucker
    ``simplify(tolerance_m, preserve_topology=True)``; endpoints are kept."""
    return [np.asarray(shapely.LineString(piece).simplify(tolerance_m, preserve_topology=True)
                       .coords, dtype=np.float64) for piece in pieces]
