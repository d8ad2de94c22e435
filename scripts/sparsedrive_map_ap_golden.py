"""Golden map AP from SparseDrive's own map evaluator (issue #24 item 4).

Runs ``VectorEvaluate.evaluate`` of swc-17/SparseDrive (``projects/mmdet3d_plugin/datasets/
evaluation/map/vector_eval.py``, imported at run time from ``--sparsedrive-repo``; no upstream
code is copied here) on:

- GT: stabledrive's ``upstream`` map protocol GT (``evaluation.perception.map_ground_truth`` with
  ``MapHeadConfig(evaluation_protocol="upstream")``: bundled lanes of scene-0916, no length
  filter, ``simplify(0.2)``, resampled to 200 points) of every 5th of its 41 image samples;
- predictions: seeded noisy copies of those GT polylines at the head's 20 points (some missed,
  some with another class, plus a few random false positives), scores uniform.

and writes ``map_ap_upstream.npz`` (the predictions only; the test rebuilds the GT from
``../shared``) and ``map_ap_upstream.json`` (upstream's per-class AP and ``mAP_normal`` at full
precision, its printed table's AP@threshold values (4 decimals), the GT counts the test checks it
rebuilt, and the command). The evaluator's constructor (which builds an mmdet dataset) is
bypassed: its four attributes are set directly and its cached ``gts`` given, one worker.

Environment: the venv of ``scripts/sparsedrive_golden.py`` plus ``prettytable``. Command (from
the stabledrive repository root)::

    PYTHONPATH=src OMP_NUM_THREADS=1 /work/venv-upstream/bin/python \\
        scripts/sparsedrive_map_ap_golden.py --sparsedrive-repo /work/upstream/SparseDrive \\
        --out tests/data/sparsedrive

This script is a tool, not part of the package: nothing in ``src/`` or ``tests/`` imports it.
"""

from __future__ import annotations

import argparse
import importlib
import json
import re
import sys
import tempfile
import types
from pathlib import Path
from typing import Any, Dict, List

import numpy as np

STANDINS = Path(__file__).resolve().parent / "sparsedrive_standins"
PLUGIN = "projects.mmdet3d_plugin"
SCENE = "scene-0916"
FRAME_STEP = 5
SEED = 2026


def import_vector_evaluate(sparsedrive_repo: Path) -> Any:
    """Upstream's ``VectorEvaluate`` (its package ``__init__`` files are skipped)."""
    sys.path.insert(0, str(STANDINS))
    sys.path.insert(0, str(sparsedrive_repo))
    importlib.import_module("mmcv_ops").install()
    for name, folder in [
        ("projects", "projects"),
        (PLUGIN, "projects/mmdet3d_plugin"),
        (f"{PLUGIN}.datasets", "projects/mmdet3d_plugin/datasets"),
        (f"{PLUGIN}.datasets.evaluation", "projects/mmdet3d_plugin/datasets/evaluation"),
        (f"{PLUGIN}.datasets.evaluation.map", "projects/mmdet3d_plugin/datasets/evaluation/map"),
    ]:
        package = types.ModuleType(name)
        package.__path__ = [str(sparsedrive_repo / folder)]
        sys.modules[name] = package
    return importlib.import_module(f"{PLUGIN}.datasets.evaluation.map.vector_eval").VectorEvaluate


def predictions_of(ground_truth: List[Any], num_points: int, num_classes: int,
                   seed: int) -> List[Dict[str, np.ndarray]]:
    """Seeded noisy predictions of each sample's GT (module docstring)."""
    from stabledrive.data.map_targets import resample_polyline

    rng = np.random.default_rng(seed)
    out = []
    for gt in ground_truth:
        points, labels = [], []
        for line, label in zip(gt.points, gt.labels):
            if rng.uniform() < 0.15:
                continue  # missed
            shift = rng.uniform(0.0, 2.0) * np.array([np.cos(a := rng.uniform(0, 2 * np.pi)),
                                                      np.sin(a)])
            coarse = resample_polyline(line, num_points) + shift
            coarse = coarse + rng.normal(0.0, 0.1, coarse.shape)
            if rng.uniform() < 0.1:
                label = (label + rng.integers(1, num_classes)) % num_classes
            points.append(coarse)
            labels.append(int(label))
        for _ in range(3):  # false positives anywhere in the ROI
            start, end = rng.uniform([-15, -30], [15, 30], (2, 2))
            points.append(np.linspace(start, end, num_points))
            labels.append(int(rng.integers(num_classes)))
        order = rng.permutation(len(labels))
        out.append({"points": np.asarray(points, np.float32)[order].reshape(-1, num_points, 2),
                    "labels": np.asarray(labels, np.int64)[order],
                    "scores": rng.uniform(0.0, 1.0, len(labels)).astype(np.float32)})
    return out


def main(argv: List[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--sparsedrive-repo", type=Path, required=True)
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--dataroot", type=Path,
                        default=Path("../shared/data/nuscenes-mini-kf").resolve())
    parser.add_argument("--cache", type=Path, default=None,
                        help="a stabledrive cache of v1.0-mini (default: built in a temp dir)")
    args = parser.parse_args(argv)

    from stabledrive.config import MapHeadConfig
    from stabledrive.data.cache import PlanningCache, build_cache
    from stabledrive.data.maps import LanesJsonMapSource
    from stabledrive.evaluation.map_protocol import map_evaluation
    from stabledrive.evaluation.perception import map_ground_truth

    work = Path(tempfile.mkdtemp())
    cache_dir = args.cache or build_cache(args.dataroot, "v1.0-mini", work / "cache",
                                          show_progress=False)
    cache = PlanningCache.open(cache_dir)
    rows = np.nonzero(cache.arrays["scene_name"] == SCENE)[0]
    rows = rows[cache.arrays["camera_present"][rows].all(axis=1)][::FRAME_STEP]
    head = MapHeadConfig(evaluation_protocol="upstream")
    classes = map_evaluation(head).class_names
    ground_truth = map_ground_truth(cache, rows, LanesJsonMapSource(args.dataroot / "maps"), head)
    predictions = predictions_of(ground_truth, head.num_points, len(classes), SEED)
    tokens = [str(t) for t in cache.arrays["sample_token"][rows]]

    VectorEvaluate = import_vector_evaluate(args.sparsedrive_repo)
    evaluator = VectorEvaluate.__new__(VectorEvaluate)
    evaluator.cat2id = {name: c for c, name in enumerate(classes)}
    evaluator.id2cat = {c: name for name, c in evaluator.cat2id.items()}
    evaluator.n_workers = 0
    evaluator.thresholds = [0.5, 1.0, 1.5]
    evaluator.__dict__["gts"] = {
        token: {c: [line for line, label in zip(gt.points, gt.labels) if label == c]
                for c in range(len(classes))}
        for token, gt in zip(tokens, ground_truth)}
    submission = {"results": {token: {"vectors": p["points"].tolist(),
                                      "scores": p["scores"].tolist(),
                                      "labels": p["labels"].tolist()}
                              for token, p in zip(tokens, predictions)}}
    result_path = work / "submission_vector.json"
    result_path.write_text(json.dumps(submission))
    tables: List[str] = []
    import mmcv.utils

    mmcv.utils.print_log = lambda message, logger=None: tables.append(str(message))
    result = evaluator.evaluate(str(result_path))
    table_ap: Dict[str, Dict[str, float]] = {}
    for line in tables[0].splitlines():
        cells = [c.strip() for c in line.strip("|").split("|")]
        if len(cells) == 7 and cells[0] in classes:
            table_ap[cells[0]] = {"num_preds": int(cells[1]), "num_gts": int(cells[2]),
                                  **{f"AP@{t:g}": float(v) for t, v in
                                     zip(evaluator.thresholds, cells[3:6])}}
    assert set(table_ap) == set(classes), tables[0]

    args.out.mkdir(parents=True, exist_ok=True)
    arrays = {}
    for k, p in enumerate(predictions):
        for key, value in p.items():
            arrays[f"sample{k}/{key}"] = value
    np.savez_compressed(args.out / "map_ap_upstream.npz", **arrays)
    payload = {
        "upstream": "swc-17/SparseDrive ec0225d, projects/mmdet3d_plugin/datasets/evaluation/map/"
                    "vector_eval.py VectorEvaluate.evaluate (chamfer, thresholds 0.5/1.0/1.5 m)",
        "classes": list(classes),
        "classes_label": map_evaluation(head).classes_label,
        "scene": SCENE, "frame_step": FRAME_STEP, "seed": SEED,
        "sample_tokens": tokens,
        "num_gt": [[int((gt.labels == c).sum()) for c in range(len(classes))]
                   for gt in ground_truth],
        "gt_coordinate_sum": [float(np.asarray(gt.points, np.float64).sum())
                              for gt in ground_truth],
        "class_ap": {name: float(result[name]) for name in classes},
        "mAP_normal": float(result["mAP_normal"]),
        "table": table_ap,
        "command": "PYTHONPATH=src OMP_NUM_THREADS=1 /work/venv-upstream/bin/python "
                   "scripts/sparsedrive_map_ap_golden.py --sparsedrive-repo "
                   "/work/upstream/SparseDrive --out tests/data/sparsedrive",
    }
    (args.out / "map_ap_upstream.json").write_text(json.dumps(payload, indent=1) + "\n")
    print(json.dumps({k: payload[k] for k in ("class_ap", "mAP_normal")}, indent=1))
    print(re.sub(r"\n+", "\n", tables[0]))


if __name__ == "__main__":
    main()
