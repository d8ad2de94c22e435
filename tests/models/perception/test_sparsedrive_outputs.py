"""SparseDrive's post-processing equals upstream's: on the reduced upstream model's recorded raw
head outputs (tests/data/sparsedrive, 3 scene-0916 frames, the last two with temporal
instances), `top_detections` / `top_map_instances` reproduce upstream's recorded
``post_process`` arrays (``frameN/result/*``)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from stabledrive.models.perception.sparsedrive_outputs import (decode_sparsedrive_boxes,
                                                               top_detections,
                                                               top_map_instances)

GOLDEN = Path(__file__).resolve().parents[2] / "data" / "sparsedrive" / "reduced_stage2_outputs.npz"
LAST_LAYER = 5
NUM_OUTPUT = 30  # the reduced model's det decoder num_output


@pytest.fixture(scope="module")
def recorded() -> dict[str, np.ndarray]:
    with np.load(GOLDEN) as arrays:
        return {name: arrays[name] for name in arrays.files}


def tensor(recorded: dict[str, np.ndarray], name: str) -> torch.Tensor:
    return torch.from_numpy(recorded[name])


@pytest.mark.parametrize("frame", [0, 1, 2])
def test_detections_equal_upstream_post_process(recorded, frame: int) -> None:
    raw = f"frame{frame}/det/"
    top = top_detections(tensor(recorded, f"{raw}classification/{LAST_LAYER}"),
                         tensor(recorded, f"{raw}quality/{LAST_LAYER}"),
                         tensor(recorded, f"{raw}prediction/{LAST_LAYER}"), NUM_OUTPUT)
    want = f"frame{frame}/result/"
    np.testing.assert_array_equal(top.labels[0].numpy(), recorded[want + "labels_3d"])
    ids = recorded[f"{raw}instance_id"][0, top.indices[0].numpy()]
    np.testing.assert_array_equal(ids, recorded[want + "instance_ids"])
    for ours, name in ((top.scores, "scores_3d"), (top.boxes, "boxes_3d")):
        np.testing.assert_allclose(ours[0].numpy(), recorded[want + name], rtol=0, atol=1e-6)
    # Upstream's cls_scores is not permuted by the re-sort: its k-th entry is the k-th best
    # class score, not box k's. Ours is box k's; sorted, the two are the same numbers.
    by_class = top.class_scores[0].sort(descending=True).values.numpy()
    np.testing.assert_allclose(by_class, recorded[want + "cls_scores"], rtol=0, atol=1e-6)
    assert not np.allclose(top.class_scores[0].numpy(), recorded[want + "cls_scores"])


@pytest.mark.parametrize("frame", [0, 1, 2])
def test_map_instances_equal_upstream_post_process(recorded, frame: int) -> None:
    top = top_map_instances(tensor(recorded, f"frame{frame}/map/classification/{LAST_LAYER}"),
                            tensor(recorded, f"frame{frame}/map/prediction/{LAST_LAYER}"))
    want = f"frame{frame}/result/"
    np.testing.assert_array_equal(top.labels[0].numpy(), recorded[want + "labels"])
    np.testing.assert_allclose(top.scores[0].numpy(), recorded[want + "scores"], rtol=0,
                               atol=1e-6)
    np.testing.assert_allclose(top.points[0].numpy(), recorded[want + "vectors"], rtol=0,
                               atol=1e-6)


def test_detection_score_is_class_times_centerness_resorted() -> None:
    # Instance 0 has the best class score but a poor centerness: it drops behind instance 1.
    logits = torch.tensor([[[2.0, -1.0], [0.0, 1.0], [-3.0, -3.0]]])
    quality = torch.tensor([[[-4.0, 9.0], [4.0, -9.0], [0.0, 0.0]]])
    boxes = torch.zeros(1, 3, 11)
    boxes[..., 7] = 1.0
    top = top_detections(logits, quality, boxes, num_output=2)
    assert top.indices.tolist() == [[1, 0]]
    assert top.labels.tolist() == [[1, 0]]
    want = torch.sigmoid(torch.tensor([1.0, 2.0])) * torch.sigmoid(torch.tensor([4.0, -4.0]))
    torch.testing.assert_close(top.scores[0], want)
    torch.testing.assert_close(top.class_scores[0], torch.sigmoid(torch.tensor([1.0, 2.0])))


def test_box_decoding_and_bad_shapes() -> None:
    box = torch.tensor([1.0, 2.0, 3.0, 0.0, float(np.log(2.0)), float(np.log(3.0)), 1.0, 0.0,
                        4.0, 5.0, 6.0])
    want = torch.tensor([1.0, 2.0, 3.0, 1.0, 2.0, 3.0, float(np.pi / 2), 4.0, 5.0, 6.0])
    torch.testing.assert_close(decode_sparsedrive_boxes(box), want)
    with pytest.raises(ValueError, match=r"boxes must be \(..., 11\)"):
        decode_sparsedrive_boxes(torch.zeros(3, 10))
    with pytest.raises(ValueError, match=r"quality_logits must be \(1, 4, 2\)"):
        top_detections(torch.zeros(1, 4, 10), torch.zeros(1, 4, 3), torch.zeros(1, 4, 11))
    with pytest.raises(ValueError, match="top_map_instances: points"):
        top_map_instances(torch.zeros(1, 4, 3), torch.zeros(1, 5, 40))
