"""``stabledrive eval --checkpoint`` on a camera planner, on the bundled real images (scene-0916):
the sequential run carries and resets the perception state exactly where the oracle planner's
memory resets, equals a naive one-row loop, and the report gets detection and map metrics;
checkpoints of the wrong kind, or samples without images, are refused in one line."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch
from helpers.camera_checkpoints import (CONFIG, camera_planner, oracle_planner,
                                        save_camera_checkpoint, save_oracle_checkpoint)

from stabledrive.cli import main
from stabledrive.data.cache import PlanningCache
from stabledrive.data.camera_dataset import CameraDataset, collate_camera_items
from stabledrive.evaluation.evaluate import evaluated_indices
from stabledrive.models.camera_planner import CameraCyclePlanner
from stabledrive.models.planner import OracleCyclePlanner
from stabledrive.models.runner import run_sequential

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def camera_ckpt(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return save_camera_checkpoint(tmp_path_factory.mktemp("camera") / "checkpoint.pt")


def _frames(cache: PlanningCache, scene: str) -> np.ndarray:
    return np.nonzero(cache.arrays["scene_name"] == scene)[0]


def test_camera_run_resets_where_the_oracle_memory_resets(mini_cache) -> None:
    """scene-0916 k0-k4, then k7-k9 (a 1.5 s gap: the continuity rule resets), then scene-0061
    k0 (a scene change and a new stream: the reset flag). Every cycle's detector, map head and
    planner memory validity equal the oracle planner's memory validity on the same samples."""
    scene = _frames(mini_cache, "scene-0916")
    order = np.concatenate([scene[0:5], scene[7:10], _frames(mini_cache, "scene-0061")[:1]])
    gaps = np.diff(mini_cache.arrays["timestamp_us"][scene[[4, 7]]]) / 1e6
    assert 1.0 < gaps[0] < 2.0
    for rows in (1, 2):
        camera = run_sequential(CameraCyclePlanner(camera_planner()), mini_cache, order,
                                batch_rows=rows, progress=False)
        oracle = run_sequential(OracleCyclePlanner(oracle_planner()), mini_cache, order,
                                batch_rows=rows, progress=False)
        expected = [False, True, True, True, True, False, True, True, False]
        assert oracle.history_valid.tolist() == expected and oracle.perception is None
        assert camera.history_valid.tolist() == expected
        assert camera.perception is not None
        assert camera.perception.detection_valid.tolist() == expected
        assert camera.perception.map_valid.tolist() == expected
        assert np.isfinite(camera.plans).all()


def test_camera_run_equals_a_naive_loop(mini_cache) -> None:
    """Two scenes' streams on two rows give the plans and boxes of one row played sample by
    sample with the states carried by hand (reset at the scene change)."""
    order = np.concatenate([_frames(mini_cache, "scene-0916")[:4],
                            _frames(mini_cache, "scene-0061")[:1]])
    planner = camera_planner()
    result = run_sequential(CameraCyclePlanner(planner), mini_cache, order, batch_rows=2,
                            progress=False, max_boxes=5)
    perceived = result.perception
    assert perceived is not None
    dataset = CameraDataset(mini_cache, CONFIG.perception.images)
    cfg = CONFIG.model
    with torch.no_grad():
        previous = None
        for k, index in enumerate(order.tolist()):
            scene = mini_cache.arrays["scene_id"][index]
            if scene != previous:
                state, memory = planner.initial_state(1), planner.initial_memory(1)
            batch, targets = mini_cache.batch([index], cfg.max_agents, cfg.max_polylines,
                                              reset=[scene != previous])
            previous = scene
            cameras, _ = collate_camera_items([dataset[index]])
            output, memory, state = planner(batch, cameras, state, memory, targets.command)
            np.testing.assert_allclose(result.plans[k], output.plan.selected[0].double(),
                                       rtol=1e-5, atol=1e-5)
            scores = output.detections.final.scores[0]
            np.testing.assert_allclose(perceived.box_score[k],
                                       scores.sort(descending=True).values[:5], rtol=1e-5)
            np.testing.assert_allclose(perceived.map_points[k], output.map.final.points[0],
                                       rtol=1e-5, atol=1e-5)


def test_eval_checkpoint_on_a_camera_checkpoint(mini_cache_dir: Path, mini_cache,
                                                camera_ckpt: Path, tmp_path: Path,
                                                capsys: pytest.CaptureFixture[str],
                                                monkeypatch: pytest.MonkeyPatch) -> None:
    out = tmp_path / "eval"
    loads = []
    real_load = torch.load

    def counting_load(source, *args, **kwargs):
        loads.append(Path(str(source)) == camera_ckpt)
        return real_load(source, *args, **kwargs)

    monkeypatch.setattr(torch, "load", counting_load)
    code = main(["eval", "--cache", str(mini_cache_dir), "--split", "mini_val",
                 "--checkpoint", str(camera_ckpt), "--perception", "camera", "--out", str(out),
                 "--no-progress"])
    assert code == 0, capsys.readouterr().err
    assert sum(loads) == 1  # the checkpoint file is read once, its dict passed down
    metrics = json.loads((out / "metrics.json").read_text())
    # Planned on scene-0916 only (mini_val's other scene has no images), 6 s protocol.
    frames = _frames(mini_cache, "scene-0916")
    assert metrics["num_samples"] == len(evaluated_indices(mini_cache, frames)) == 29
    perception = metrics["perception"]
    assert perception["num_samples"] == len(frames) == 41
    assert metrics["camera_samples"].startswith("41 samples with all six images")
    detection = json.loads((out / "detection.json").read_text())
    assert detection["num_samples"] == 41
    assert perception["detection"]["mean_ap"] == detection["mean_ap"]
    assert 0.0 <= detection["mean_ap"] <= 1.0 and 0.0 <= detection["nd_score"] <= 1.0
    map_report = json.loads((out / "map.json").read_text())
    assert set(map_report["per_class"]) == set(CONFIG.perception.map.classes)
    assert sum(c["num_gt"] for c in map_report["per_class"].values()) > 0
    assert perception["map"]["mean_ap"] == map_report["mean_ap"]
    # 41 cycles of one scene: the first resets, the other 40 carry all three states.
    assert perception["temporal"] == {"detection_carried": 40, "map_carried": 40,
                                      "memory_valid": 40}
    text = (out / "metrics.md").read_text()
    assert "## Perception (camera planner)" in text and "| detection | NDS |" in text
    assert "| map | mAP |" in text and (out / "map.md").is_file()
    results = json.loads((out / "detection_results.json").read_text())["results"]
    assert len(results) == 41


def _refused(argv: list[str], capsys: pytest.CaptureFixture[str]) -> str:
    code = main(argv)
    err = capsys.readouterr().err.strip()
    assert code == 2 and "Traceback" not in err and len(err.splitlines()) == 1, err
    return err


def _cache_with_images_at(src: Path, dst: Path, keep: np.ndarray | None) -> Path:
    """A copy of cache ``src`` whose samples have their camera images where ``keep`` (N,) is
    True and none elsewhere; ``keep`` None: no camera fields at all."""
    shutil.copytree(src, dst)
    samples = next(p for p in dst.iterdir() if p.suffix == ".npz")
    with np.load(samples, allow_pickle=False) as data:
        arrays = {k: data[k] for k in data.files}
    if keep is None:
        arrays = {k: v for k, v in arrays.items() if not k.startswith("camera_")}
    else:
        arrays["camera_present"] = arrays["camera_present"] & keep[:, None]
    np.savez(samples, **arrays)
    return dst


def _cache_without_images(src: Path, dst: Path, drop_fields: bool) -> Path:
    none = np.zeros(len(PlanningCache.open(src).arrays["scene_name"]), dtype=bool)
    return _cache_with_images_at(src, dst, None if drop_fields else none)


def test_refusals_name_the_checkpoint_and_what_is_missing(
        mini_cache_dir: Path, camera_ckpt: Path, tmp_path: Path,
        capsys: pytest.CaptureFixture[str]) -> None:
    base = ["eval", "--split", "mini_val", "--out", str(tmp_path / "out"), "--no-progress"]
    # A camera checkpoint on a cache whose samples have no images, or no camera fields at all.
    no_images = _cache_without_images(mini_cache_dir, tmp_path / "no_images", False)
    err = _refused(base + ["--cache", str(no_images), "--checkpoint", str(camera_ckpt)], capsys)
    assert str(camera_ckpt) in err and "none of the 81 samples" in err and "images" in err
    no_fields = _cache_without_images(mini_cache_dir, tmp_path / "no_fields", True)
    err = _refused(base + ["--cache", str(no_fields), "--checkpoint", str(camera_ckpt)], capsys)
    assert str(camera_ckpt) in err and "no camera fields" in err
    # An oracle checkpoint asked to run the camera path, and the reverse.
    oracle = save_oracle_checkpoint(tmp_path / "oracle.pt")
    cache = ["--cache", str(mini_cache_dir)]
    err = _refused(base + cache + ["--checkpoint", str(oracle), "--perception", "camera"],
                   capsys)
    assert str(oracle) in err and "oracle planner" in err and "camera checkpoint" in err
    err = _refused(base + cache + ["--checkpoint", str(camera_ckpt), "--perception", "oracle"],
                   capsys)
    assert str(camera_ckpt) in err and "is a camera planner" in err
    # A camera checkpoint whose config says oracle (weights and config disagree), and the reverse.
    ckpt = torch.load(camera_ckpt, weights_only=True)
    ckpt["config"]["model"]["perception"] = "oracle"
    mislabelled = tmp_path / "mislabelled.pt"
    torch.save(ckpt, mislabelled)
    err = _refused(base + cache + ["--checkpoint", str(mislabelled)], capsys)
    assert str(mislabelled) in err and "model.perception=oracle" in err
    assert "camera planner's" in err
    ckpt = torch.load(oracle, weights_only=True)
    ckpt["config"]["model"]["perception"] = "camera"
    torch.save(ckpt, mislabelled)
    err = _refused(base + cache + ["--checkpoint", str(mislabelled)], capsys)
    assert "model.perception=camera" in err and "oracle planner's" in err


def test_map_ground_truth_is_the_training_targets_at_full_resolution(mini_cache) -> None:
    """The map AP's GT: per sample the same polylines (count, class, shape) as the map head's
    training targets, but resampled straight to the AP's 200 points."""
    from stabledrive.data.map_expansion import map_source_for_cache
    from stabledrive.data.map_targets import MapTargetBuilder, resample_polyline
    from stabledrive.evaluation.map_ap import INTERP_POINTS
    from stabledrive.evaluation.perception import map_ground_truth

    head = CONFIG.perception.map
    frames = _frames(mini_cache, "scene-0916")[::10]
    source = map_source_for_cache(mini_cache)
    ours = map_ground_truth(mini_cache, frames, source, head)
    builder = MapTargetBuilder(mini_cache, source, head.classes, head.roi_m, head.num_points)
    for gt, index in zip(ours, frames.tolist()):
        targets = builder.sample(index)
        assert len(targets.labels) > 0
        assert gt.points.shape == (len(targets.labels), INTERP_POINTS, 2)
        assert gt.labels.tolist() == targets.labels.tolist()
        # 20 points through the 200-point version cut the polylines' corners a little.
        coarse = np.stack([resample_polyline(line, head.num_points) for line in gt.points])
        np.testing.assert_allclose(coarse, targets.points, atol=0.25)
        np.testing.assert_allclose(gt.points[:, [0, -1]], targets.points[:, [0, -1]], atol=1e-4)


def test_tensors_of_another_version_are_refused_in_one_line(
        mini_cache_dir: Path, camera_ckpt: Path, tmp_path: Path,
        capsys: pytest.CaptureFixture[str]) -> None:
    """A camera checkpoint whose map head predates the shared aggregation weights (a weight head
    with one output block per camera, no camera encoder): eval and the perception-weight loader
    (`train --init`) name the file or stage and what does not fit, in one line."""
    from stabledrive.checkpoint import CheckpointError
    from stabledrive.models.loading import load_perception_weights

    ckpt = torch.load(camera_ckpt, weights_only=True)
    layer = "map_head.layers.0.aggregation."
    weight = ckpt["planner"][layer + "weight_head.weight"]
    ckpt["planner"][layer + "weight_head.weight"] = weight.repeat(6, 1)
    del ckpt["planner"][layer + "camera_encoder.0.weight"]
    old = tmp_path / "old.pt"
    torch.save(ckpt, old)
    err = _refused(["eval", "--split", "mini_val", "--out", str(tmp_path / "out"),
                    "--no-progress", "--cache", str(mini_cache_dir), "--checkpoint", str(old)],
                   capsys)
    assert str(old) in err and "1 missing" in err and "camera_encoder.0.weight" in err
    assert f"1 of another shape ['{layer}weight_head.weight {tuple(weight.repeat(6, 1).shape)}" \
        in err
    with pytest.raises(CheckpointError, match=r"map_head of the checkpoint of stage 'base'.*"
                                              r"1 missing.*1 of another shape"):
        load_perception_weights(camera_planner(), ckpt)
    assert not (tmp_path / "out").exists()


@pytest.fixture(scope="module")
def lt_manifest(mini_cache_dir: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """LT-nuScenes of mini_val with the scene rule off: 24 targets, 22 in scene-0103 (no
    images) and 2 in scene-0916 (its frames 22 and 23)."""
    path = tmp_path_factory.mktemp("lt") / "manifest.json"
    assert main(["data", "lt-curate", "--cache", str(mini_cache_dir), "--split", "mini_val",
                 "--out", str(path), "--scene-rule", "off"]) == 0
    return path


def _targets_by_scene(manifest: Path) -> dict[str, list[str]]:
    found: dict[str, list[str]] = {}
    for target in json.loads(manifest.read_text())["targets"]:
        found.setdefault(target["scene"], []).append(target["sample_token"])
    return found


def test_subset_and_pdms_lite_score_the_samples_that_have_images(
        mini_cache_dir: Path, mini_cache, nusc, camera_ckpt: Path, lt_manifest: Path,
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
        capsys: pytest.CaptureFixture[str]) -> None:
    """eval --subset with a camera checkpoint: it runs on the subset's frames with images (here
    scene-0916 k21-k23 only, to keep the run short), scores the LT targets among them and
    no other sample, and says how many of the subset's targets that is. pdms-lite plans on the
    same frames."""
    targets = _targets_by_scene(lt_manifest)
    assert {scene: len(tokens) for scene, tokens in targets.items()} == {
        "scene-0103": 22, "scene-0916": 2}
    scene = _frames(mini_cache, "scene-0916")
    window = np.zeros(len(mini_cache.arrays["scene_name"]), dtype=bool)
    window[scene[21:24]] = True
    cache = _cache_with_images_at(mini_cache_dir, tmp_path / "cache", window)
    monkeypatch.setattr("stabledrive.data.nuscenes.load_nuscenes", lambda *_: nusc)
    out = tmp_path / "eval"
    code = main(["eval", "--cache", str(cache), "--checkpoint", str(camera_ckpt),
                 "--subset", str(lt_manifest), "--out", str(out), "--no-progress"])
    assert code == 0, capsys.readouterr().err
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["subset_targets"] == ("2 of the subset's 24 targets (the other 22 are "
                                         "samples without all six camera images)")
    assert metrics["perception"]["num_samples"] == 3  # the run: the window's three frames
    rows = (out / "per_sample.csv").read_text().splitlines()
    header = rows[0].split(",")
    table = [dict(zip(header, row.split(","))) for row in rows[1:]]
    assert [r["sample_token"] for r in table] == list(
        mini_cache.arrays["sample_token"][scene[21:24]])
    scored = [r for r in table if r["scored"] == "1"]
    assert sorted(r["sample_token"] for r in scored) == sorted(targets["scene-0916"])
    assert metrics["num_samples"] == 2
    for step in (1, 12):  # the summary averages the scored rows only
        mean = np.mean([float(r[f"l2_m_{step}"]) for r in scored])
        assert metrics["per_step"]["l2_m"][step - 1] == pytest.approx(mean, abs=1e-5)
    # pdms-lite (unofficial) runs on the same frames with images and says that it scores no
    # perception.
    pdm = tmp_path / "pdm"
    code = main(["eval", "--cache", str(cache), "--checkpoint", str(camera_ckpt),
                 "--protocol", "pdms-lite", "--out", str(pdm), "--no-progress"])
    assert code == 0, capsys.readouterr().err
    report = json.loads((pdm / "pdm_lite_metrics.json").read_text())
    assert report["num_samples"] == 3
    assert report["meta"]["camera_samples"] == (
        "3 samples with all six images (planned on these only; detection and map are scored "
        "by the momad-6s protocol's run)")
    assert not (pdm / "detection.json").exists()


def test_subset_and_pdms_lite_refusals_come_before_the_run(
        mini_cache_dir: Path, mini_cache, camera_ckpt: Path, lt_manifest: Path,
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
        capsys: pytest.CaptureFixture[str]) -> None:
    """A subset none of whose targets has images, and pdms-lite with --subset or --horizon-s,
    are refused in one line before the camera planner runs (it would take minutes)."""
    def no_run(*_: object, **__: object) -> None:
        raise AssertionError("the camera planner ran before the refusal")

    monkeypatch.setattr("stabledrive.evaluation.inference.run_checkpoint", no_run)
    scene = _frames(mini_cache, "scene-0916")
    keep = np.ones(len(mini_cache.arrays["scene_name"]), dtype=bool)
    keep[scene[22:24]] = False  # the two targets of scene-0916
    cache = _cache_with_images_at(mini_cache_dir, tmp_path / "cache", keep)
    base = ["eval", "--checkpoint", str(camera_ckpt), "--out", str(tmp_path / "out"),
            "--no-progress"]
    err = _refused(base + ["--cache", str(cache), "--subset", str(lt_manifest)], capsys)
    assert str(lt_manifest) in err and "none of its 24 scored targets" in err
    assert str(camera_ckpt) in err
    cache_arg = ["--cache", str(mini_cache_dir)]
    err = _refused(base + cache_arg + ["--protocol", "pdms-lite", "--subset", str(lt_manifest)],
                   capsys)
    assert "pdms-lite does not support --subset" in err
    err = _refused(base + cache_arg + ["--protocol", "pdms-lite", "--horizon-s", "3"], capsys)
    assert "--horizon-s applies to the momad-6s protocol" in err
    assert not (tmp_path / "out").exists()
