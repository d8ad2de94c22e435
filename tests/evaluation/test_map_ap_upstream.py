"""Our map AP on the ``upstream`` protocol's GT equals SparseDrive's own evaluator
(``VectorEvaluate.evaluate``, run by scripts/sparsedrive_map_ap_golden.py; its numbers are in
tests/data/sparsedrive/map_ap_upstream.json) on the same inputs: the GT rebuilt here from
../shared (every 5th scene-0916 image sample, bundled lanes, no length filter, simplify(0.2)),
the committed noisy predictions."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from stabledrive.config import MapHeadConfig
from stabledrive.data.maps import LanesJsonMapSource
from stabledrive.evaluation.map_ap import MapPolylines, map_average_precision
from stabledrive.evaluation.perception import map_ground_truth

GOLDEN = Path(__file__).resolve().parents[1] / "data" / "sparsedrive"


@pytest.fixture(scope="module")
def golden() -> dict:
    return json.loads((GOLDEN / "map_ap_upstream.json").read_text())


@pytest.fixture(scope="module")
def ground_truth(mini_cache, dataroot, golden):  # noqa: ANN001, ANN201
    rows = mini_cache.indices_of_tokens(golden["sample_tokens"])
    head = MapHeadConfig(evaluation_protocol="upstream")
    return map_ground_truth(mini_cache, rows, LanesJsonMapSource(dataroot / "maps"), head)


def test_the_gt_is_rebuilt_as_upstream_was_given_it(ground_truth, golden) -> None:
    classes = golden["classes"]
    assert golden["classes_label"] == "bundled-lanes fallback classes"
    counts = [[int((gt.labels == c).sum()) for c in range(len(classes))] for gt in ground_truth]
    assert counts == golden["num_gt"]
    sums = [float(np.asarray(gt.points, np.float64).sum()) for gt in ground_truth]
    np.testing.assert_allclose(sums, golden["gt_coordinate_sum"], rtol=1e-9)


def test_map_ap_equals_upstream_evaluator(ground_truth, golden) -> None:
    with np.load(GOLDEN / "map_ap_upstream.npz") as arrays:
        predictions = [MapPolylines(arrays[f"sample{k}/points"], arrays[f"sample{k}/labels"],
                                    arrays[f"sample{k}/scores"])
                       for k in range(len(ground_truth))]
    classes = golden["classes"]
    ours = map_average_precision(predictions, ground_truth, classes)
    upstream_class_ap = np.array([golden["class_ap"][name] for name in classes])
    np.testing.assert_allclose(ours.class_ap, upstream_class_ap, rtol=0, atol=1e-12)
    for c, name in enumerate(classes):
        table = golden["table"][name]
        assert (ours.num_predictions[c], ours.num_gt[c]) == (table["num_preds"], table["num_gts"])
        for t, tau in enumerate(ours.thresholds_m):  # the printed table has 4 decimals
            assert ours.ap[c, t] == pytest.approx(table[f"AP@{tau:g}"], abs=5e-5), (name, tau)
    assert 0.2 < ours.mean_ap < 0.8  # neither trivial nor perfect
    assert ours.mean_ap == pytest.approx(upstream_class_ap.mean(), abs=1e-12)
    # Upstream's mAP_normal divides the sum of every class's AP@threshold by 9 (3 classes x 3
    # thresholds) whatever the number of classes: with these 5 classes it is 15 / 9 x our mAP.
    assert golden["mAP_normal"] == pytest.approx(ours.mean_ap * 15 / 9, abs=1e-12)
