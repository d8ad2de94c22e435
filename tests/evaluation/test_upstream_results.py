"""Scoring SparseDrive/MomAD result pickles: structure, tokens, frames, equality with our npz.

The files are built here in exactly the upstream structure, from the real mini data:

* infos (``build_upstream_infos``): SparseDrive ``tools/data_converter/nuscenes_converter.py``
  (swc-17/SparseDrive ec0225d; MomAD's ``nuscenes_converter_6s.py`` differs only in
  ``ego_fut_ts=12`` and file names): the per-sample dict of L234-246 (+ ``map_annos`` L272,
  ``cams`` L283-289, ``sweeps`` L302) and the annotation keys of L396-410, with the ego future
  of L364-394 computed here from the devkit tables the converter's way (LIDAR_TOP poses of the
  next keyframes moved into the current LIDAR_TOP frame through ego_pose and calibrated_sensor
  quaternions, per-step differences, the last pose repeated after the scene ends); the list in
  ``nusc.sample`` order inside ``dict(infos=..., metadata=dict(version=...))`` (L145-152),
  written with pickle protocol 2 as ``mmcv.dump`` does.
* results (``build_upstream_results``): a list over the infos sorted by timestamp
  (``nuscenes_3d_dataset.py`` L280-287) of ``{"img_bbox": {...}}`` (``sparsedrive.py``
  L114-120) merging the detection (``detection3d/decoder.py`` L93-106), map
  (``map/decoder.py`` L46-53), motion (``motion/decoder.py`` L88-105) and planning
  (``motion/decoder.py`` L140-149) outputs as ``sparsedrive_head.py`` L114-122 does, tensors on
  the CPU, written with pickle protocol 2 (``tools/test.py`` L283-285).

Values the importer does not read (detections, map vectors, agent futures) have the upstream
types and shapes but placeholder values.
"""

from __future__ import annotations

import contextlib
import io
import json
import os
import pickle
import subprocess
from pathlib import Path

import numpy as np
import pytest
import torch
from pyquaternion import Quaternion

from stabledrive.cli import main
from stabledrive.evaluation.evaluate import reference_plans
from stabledrive.evaluation.safe_pickle import UnsafePickleError, load_restricted
from stabledrive.evaluation.upstream import load_upstream_plans, read_infos

CAMERAS = ("CAM_FRONT", "CAM_FRONT_RIGHT", "CAM_FRONT_LEFT", "CAM_BACK", "CAM_BACK_LEFT",
           "CAM_BACK_RIGHT")
MINI_VAL = ("scene-0103", "scene-0916")


def _cli(*args: str) -> subprocess.CompletedProcess:
    """``stabledrive ARGS`` in this process (a subprocess per call costs seconds of imports)."""
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        code = main(list(args))
    return subprocess.CompletedProcess(args, code, out.getvalue(), err.getvalue())


def _sensor_pose(nusc, sample) -> np.ndarray:
    """Global pose of a sample's LIDAR_TOP (converter ``get_global_sensor_pose``, L441-451)."""
    sd = nusc.get("sample_data", sample["data"]["LIDAR_TOP"])
    pose = nusc.get("ego_pose", sd["ego_pose_token"])
    cs = nusc.get("calibrated_sensor", sd["calibrated_sensor_token"])
    ego2global = np.eye(4)
    ego2global[:3, :3] = Quaternion(pose["rotation"]).rotation_matrix
    ego2global[:3, 3] = pose["translation"]
    sensor2ego = np.eye(4)
    sensor2ego[:3, :3] = Quaternion(cs["rotation"]).rotation_matrix
    sensor2ego[:3, 3] = cs["translation"]
    return ego2global @ sensor2ego


def _ego_future(nusc, sample, steps: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``gt_ego_fut_trajs``, ``_masks``, ``_cmd`` the converter's way (L364-394, L407-409)."""
    sd = nusc.get("sample_data", sample["data"]["LIDAR_TOP"])
    pose = nusc.get("ego_pose", sd["ego_pose_token"])
    cs = nusc.get("calibrated_sensor", sd["calibrated_sensor_token"])
    points = np.zeros((steps + 1, 3))
    masks = np.zeros(steps + 1)
    current = sample
    for i in range(steps + 1):
        points[i] = _sensor_pose(nusc, current)[:3, 3]
        masks[i] = 1
        if current["next"] == "":
            points[i + 1:] = points[i]
            break
        current = nusc.get("sample", current["next"])
    points = (Quaternion(pose["rotation"]).inverse.rotation_matrix
              @ (points - np.array(pose["translation"])).T).T
    points = (Quaternion(cs["rotation"]).inverse.rotation_matrix
              @ (points - np.array(cs["translation"])).T).T
    x_end = points[-1][0]
    command = np.array([1, 0, 0]) if x_end >= 2 else (
        np.array([0, 1, 0]) if x_end <= -2 else np.array([0, 0, 1]))
    increments = points[1:] - points[:-1]
    return (increments[:, :2].astype(np.float32), masks[1:].astype(np.float32),
            command.astype(np.float32))


def build_upstream_infos(nusc, scenes, steps: int) -> dict:
    """The converter's infos of ``scenes`` (val), in ``nusc.sample`` order (module docstring)."""
    scene_tokens = {s["token"] for s in nusc.scene if s["name"] in scenes}
    infos = []
    for sample in nusc.sample:
        if sample["scene_token"] not in scene_tokens:
            continue
        sd = nusc.get("sample_data", sample["data"]["LIDAR_TOP"])
        cs = nusc.get("calibrated_sensor", sd["calibrated_sensor_token"])
        pose = nusc.get("ego_pose", sd["ego_pose_token"])
        location = nusc.get("log", nusc.get("scene", sample["scene_token"])["log_token"])[
            "location"]
        annotations = [nusc.get("sample_annotation", t) for t in sample["anns"]]
        n = len(annotations)
        trajs, masks, command = _ego_future(nusc, sample, steps)
        info = {
            "lidar_path": f"./data/nuscenes/{sd['filename']}",
            "token": sample["token"],
            "sweeps": [] if sd["prev"] == "" else [{
                "data_path": "./data/nuscenes/sweeps/LIDAR_TOP/x.pcd.bin", "type": "lidar",
                "sample_data_token": sd["prev"], "sensor2ego_translation": cs["translation"],
                "sensor2ego_rotation": cs["rotation"],
                "ego2global_translation": pose["translation"],
                "ego2global_rotation": pose["rotation"], "timestamp": sd["timestamp"] - 50000,
                "sensor2lidar_rotation": np.eye(3), "sensor2lidar_translation": np.zeros(3)}],
            "cams": {cam: {
                "data_path": f"./data/nuscenes/samples/{cam}/x.jpg", "type": cam,
                "sample_data_token": sample["data"].get(cam, ""),
                "sensor2ego_translation": [1.0, 0.0, 1.5],
                "sensor2ego_rotation": [0.5, -0.5, 0.5, -0.5],
                "ego2global_translation": pose["translation"],
                "ego2global_rotation": pose["rotation"], "timestamp": sample["timestamp"],
                "sensor2lidar_rotation": np.eye(3), "sensor2lidar_translation": np.zeros(3),
                "cam_intrinsic": np.array([[1266.4, 0.0, 816.3], [0.0, 1266.4, 491.5],
                                           [0.0, 0.0, 1.0]])} for cam in CAMERAS},
            "scene_token": sample["scene_token"],
            "lidar2ego_translation": cs["translation"],
            "lidar2ego_rotation": cs["rotation"],
            "ego2global_translation": pose["translation"],
            "ego2global_rotation": pose["rotation"],
            "timestamp": sample["timestamp"],
            "map_location": location,
            "map_annos": {0: [np.zeros((5, 2))], 1: [], 2: [np.ones((20, 2))]},
            "gt_boxes": np.zeros((n, 7)),
            "gt_names": np.array(["car"] * n),
            "gt_velocity": np.zeros((n, 2)),
            "num_lidar_pts": np.array([a["num_lidar_pts"] for a in annotations]),
            "num_radar_pts": np.array([a["num_radar_pts"] for a in annotations]),
            "valid_flag": np.ones(n, dtype=bool),
            "instance_inds": [nusc.getind("instance", a["instance_token"]) for a in annotations],
            "gt_agent_fut_trajs": np.zeros((n, 12, 2), dtype=np.float32),
            "gt_agent_fut_masks": np.zeros((n, 12), dtype=np.float32),
            "gt_ego_fut_trajs": trajs,
            "gt_ego_fut_masks": masks,
            "gt_ego_fut_cmd": command,
            "ego_status": np.zeros(10, dtype=np.float32),
        }
        infos.append(info)
    return {"infos": infos, "metadata": {"version": "v1.0-mini"}}


def build_upstream_results(plans: np.ndarray) -> list:
    """One ``{"img_bbox": ...}`` per sample with ``final_planning`` = plans[i] (T, 2)."""
    T = plans.shape[1]
    results = []
    for plan in plans:
        k = 3
        results.append({"img_bbox": {
            "boxes_3d": torch.zeros(k, 10), "scores_3d": torch.rand(k),
            "labels_3d": torch.zeros(k, dtype=torch.int64), "cls_scores": torch.rand(k),
            "instance_ids": torch.arange(k),
            "vectors": [np.zeros((20, 2), dtype=np.float32)] * 2,
            "scores": np.ones(2, dtype=np.float32), "labels": np.zeros(2, dtype=np.int64),
            "trajs_3d": torch.zeros(k, 6, 12, 2), "trajs_score": torch.rand(k, 6),
            "anchor_queue": torch.zeros(k, 4, 11), "period": torch.ones(k),
            "planning_score": torch.rand(3, 6), "planning": torch.zeros(3, 6, T, 2),
            "final_planning": torch.from_numpy(plan.astype(np.float32)),
            "ego_period": torch.ones(1), "ego_anchor_queue": torch.zeros(1, 4, 11),
        }})
    return results


def _dump(obj, path: Path) -> Path:
    with open(path, "wb") as f:
        pickle.dump(obj, f, protocol=2)  # mmcv.dump's protocol
    return path


def _sorted_tokens(nusc, scenes) -> list[str]:
    scene_tokens = {s["token"] for s in nusc.scene if s["name"] in scenes}
    samples = [s for s in nusc.sample if s["scene_token"] in scene_tokens]
    return [s["token"] for s in sorted(samples, key=lambda s: s["timestamp"])]


@pytest.fixture(scope="module")
def infos_12(nusc, tmp_path_factory) -> Path:
    return _dump(build_upstream_infos(nusc, MINI_VAL, 12),
                 tmp_path_factory.mktemp("up") / "nuscenes_infos_val_6s.pkl")


@pytest.fixture(scope="module")
def infos_6(nusc, tmp_path_factory) -> Path:
    return _dump(build_upstream_infos(nusc, MINI_VAL, 6),
                 tmp_path_factory.mktemp("up") / "nuscenes_infos_val.pkl")


def _shuffled(infos: dict, seed: int = 0) -> dict:
    """The same infos in another file order: the dataset sorts them, so order must not matter."""
    order = np.random.default_rng(seed).permutation(len(infos["infos"]))
    return {"infos": [infos["infos"][i] for i in order], "metadata": infos["metadata"]}


def _plans_for(cache, tokens: list[str], steps: int, seed: int = 1) -> np.ndarray:
    """Constant-velocity plans plus noise for ``tokens``, float32-exact (as a model's tensor)."""
    idx = cache.indices_of_tokens(tokens)
    plans = reference_plans(cache, idx, "constant-velocity")[:, :steps]
    plans = plans + np.random.default_rng(seed).normal(0.0, 0.5, plans.shape).cumsum(axis=1)
    return plans.astype(np.float32).astype(np.float64)


def _metrics(run_dir: Path) -> dict:
    return json.loads((run_dir / "metrics.json").read_text())


def test_tokens_follow_timestamp_order_whatever_the_file_order(nusc, mini_cache, tmp_path):
    infos = build_upstream_infos(nusc, MINI_VAL, 12)
    path = _dump(_shuffled(infos), tmp_path / "infos.pkl")
    expected = _sorted_tokens(nusc, MINI_VAL)
    assert [i["token"] for i in pickle.load(open(path, "rb"))["infos"]] != expected
    read = read_infos(path)
    assert read.sample_tokens.tolist() == expected
    assert (np.diff(read.timestamps_us) > 0).all()
    # Entry i of the results belongs to the i-th sample in time: mark each with its index.
    marks = np.zeros((len(expected), 12, 2))
    marks[:, :, 0] = np.arange(len(expected))[:, None]
    _dump(build_upstream_results(marks), tmp_path / "results.pkl")
    up = load_upstream_plans(tmp_path / "results.pkl", path, "sparsedrive")
    assert up.sample_tokens.tolist() == expected
    np.testing.assert_array_equal(up.plans[:, 0, 0], np.arange(len(expected)))


@pytest.mark.slow
def test_frames_gt_as_final_planning_scores_zero(nusc, mini_cache_dir, infos_12, tmp_path):
    """final_planning is in the un-flipped LIDAR_TOP frame: the converter's own GT scores 0."""
    infos = read_infos(infos_12)
    gt = infos.gt_xy.astype(np.float32).astype(np.float64)
    for name, plans in (("gt", gt), ("mirrored", gt * np.array([-1.0, 1.0]))):
        _dump(build_upstream_results(plans), tmp_path / f"{name}.pkl")
        source = ["eval", "--cache", str(mini_cache_dir), "--predictions",
                  str(tmp_path / f"{name}.pkl"), "--format", "momad", "--infos", str(infos_12),
                  "--out", str(tmp_path / name)]
        if name == "mirrored":  # the frame check refuses it; scored only when asked to
            refused = _cli(*source)
            assert refused.returncode == 2 and "x mirrored" in refused.stderr, refused.stderr
            source.append("--no-sanity")
        run = _cli(*source)
        assert run.returncode == 0, run.stderr
    exact, mirrored = _metrics(tmp_path / "gt"), _metrics(tmp_path / "mirrored")
    assert exact["num_samples"] == 57 and exact["predictions_format"] == "momad"
    assert max(exact["per_step"]["l2_m"]) < 1e-4
    assert max(exact["per_step"]["collision_rate"]) == 0.0
    # Mirroring (what an x-flip would do) is visible: mini_val's turns move x by metres.
    assert mirrored["reporting"]["momad_cumulative"]["l2_m"]["6s"] > 0.5


@pytest.mark.slow
def test_pickle_scores_like_the_same_plans_as_npz(nusc, mini_cache, mini_cache_dir, infos_12,
                                                  tmp_path):
    tokens = read_infos(infos_12).sample_tokens.tolist()
    plans = _plans_for(mini_cache, tokens, 12)
    _dump(build_upstream_results(plans), tmp_path / "results.pkl")
    np.savez(tmp_path / "ours.npz", sample_tokens=np.asarray(tokens), plans=plans)
    converted = _cli("convert-results", str(tmp_path / "results.pkl"), "--format", "momad",
                     "--infos", str(infos_12), "--cache", str(mini_cache_dir), "--out",
                     str(tmp_path / "converted.npz"))
    assert converted.returncode == 0, converted.stderr
    with np.load(tmp_path / "converted.npz", allow_pickle=False) as data:
        assert data["sample_tokens"].tolist() == tokens
        np.testing.assert_array_equal(data["plans"], plans)
    runs = {
        "pickle": ["--predictions", str(tmp_path / "results.pkl"), "--format", "momad",
                   "--infos", str(infos_12)],
        "npz": ["--predictions", str(tmp_path / "ours.npz")],
        "converted": ["--predictions", str(tmp_path / "converted.npz")],
    }
    for name, source in runs.items():
        run = _cli("eval", "--cache", str(mini_cache_dir), *source, "--out", str(tmp_path / name))
        assert run.returncode == 0, run.stderr
    reference = _metrics(tmp_path / "npz")
    assert reference["per_step"]["l2_m"][-1] > 1.0  # not a trivial plan
    for name in ("pickle", "converted"):
        got = _metrics(tmp_path / name)
        assert got["per_step"] == reference["per_step"]
        assert got["reporting"] == reference["reporting"]


@pytest.mark.slow
def test_3s_results_need_the_3s_protocol(nusc, mini_cache, mini_cache_dir, infos_6, tmp_path):
    """A SparseDrive 3 s model (ego_fut_ts 6) with its 3 s infos: scored at 3 s, refused at 6."""
    tokens = read_infos(infos_6).sample_tokens.tolist()
    plans = _plans_for(mini_cache, tokens, 6)
    _dump(build_upstream_results(plans), tmp_path / "results.pkl")
    source = ["--cache", str(mini_cache_dir), "--predictions", str(tmp_path / "results.pkl"),
              "--format", "sparsedrive", "--infos", str(infos_6)]
    refused = _cli("eval", *source, "--out", str(tmp_path / "six"))
    assert refused.returncode == 2
    assert "plans have 6 steps, the 6 s protocol needs 12" in refused.stderr
    assert "--horizon-s 3" in refused.stderr
    run = _cli("eval", *source, "--horizon-s", "3", "--out", str(tmp_path / "three"))
    assert run.returncode == 0, run.stderr
    np.savez(tmp_path / "ours.npz", sample_tokens=np.asarray(tokens), plans=plans)
    ours = _cli("eval", "--cache", str(mini_cache_dir), "--predictions",
                str(tmp_path / "ours.npz"), "--horizon-s", "3", "--out", str(tmp_path / "ours"))
    assert ours.returncode == 0, ours.stderr
    got, reference = _metrics(tmp_path / "three"), _metrics(tmp_path / "ours")
    assert got["num_samples"] == 69 and got["horizon_s"] == 3.0
    assert got["reporting"] == reference["reporting"]


class _RunsCommand:
    """Pickles as a call of os.system: what a malicious results file would hold."""

    def __init__(self, marker: Path) -> None:
        self.marker = marker

    def __reduce__(self):
        return (os.system, (f"touch {self.marker}",))


class _CommandInStorage:
    """Pickles as a tensor storage whose embedded bytes call os.system."""

    def __init__(self, marker: Path) -> None:
        self.marker = marker

    def __reduce__(self):
        return (torch.storage._load_from_bytes,
                (pickle.dumps(_RunsCommand(self.marker), protocol=2),))


@pytest.mark.parametrize("payload", [_RunsCommand, _CommandInStorage])
def test_malicious_pickles_are_refused_without_running(mini_cache_dir, infos_12, tmp_path,
                                                       payload):
    marker = tmp_path / "ran"
    results = [{"img_bbox": {"final_planning": payload(marker)}}]
    path = _dump(results, tmp_path / "results.pkl")
    with pytest.raises(UnsafePickleError, match=r"global (posix|nt)\.system"):
        load_restricted(path)
    run = _cli("eval", "--cache", str(mini_cache_dir), "--predictions", str(path), "--format",
               "momad", "--infos", str(infos_12), "--out", str(tmp_path / "out"))
    assert run.returncode == 2
    assert len(run.stderr.strip().splitlines()) == 1 and "system" in run.stderr
    assert not marker.exists()
    assert not (tmp_path / "out" / "metrics.json").exists()


@pytest.mark.slow
def test_refusals_name_the_problem(nusc, mini_cache, mini_cache_dir, infos_12, tmp_path):
    tokens = read_infos(infos_12).sample_tokens.tolist()
    plans = _plans_for(mini_cache, tokens, 12)
    good = _dump(build_upstream_results(plans), tmp_path / "good.pkl")

    def refused(source: list[str]) -> str:
        run = _cli("eval", "--cache", str(mini_cache_dir), *source, "--out",
                   str(tmp_path / "out"))
        assert run.returncode == 2, run.stdout
        assert len(run.stderr.strip().splitlines()) == 1, run.stderr
        return run.stderr

    short = _dump(build_upstream_results(plans[:-1]), tmp_path / "short.pkl")
    assert "80 result entries but the infos name 81 samples" in refused(
        ["--predictions", str(short), "--format", "momad", "--infos", str(infos_12)])
    no_plan = build_upstream_results(plans)
    del no_plan[5]["img_bbox"]["final_planning"]
    _dump(no_plan, tmp_path / "no_plan.pkl")
    assert "entry 5 has no ['img_bbox']['final_planning']" in refused(
        ["--predictions", str(tmp_path / "no_plan.pkl"), "--format", "momad", "--infos",
         str(infos_12)])
    assert "needs --infos" in refused(["--predictions", str(good), "--format", "momad"])
    assert "--format sparsedrive|momad" in refused(["--predictions", str(good)])
    assert "not an infos pickle" in refused(
        ["--predictions", str(good), "--format", "momad", "--infos", str(good)])
    # Infos in the ego frame (x forward) instead of LIDAR_TOP (x right): the frames check bites.
    ego_frame = pickle.load(open(infos_12, "rb"))
    for info in ego_frame["infos"]:
        info["gt_ego_fut_trajs"] = info["gt_ego_fut_trajs"][:, ::-1].copy()
    _dump(ego_frame, tmp_path / "ego_frame.pkl")
    assert "GT futures disagree with the cache's" in refused(
        ["--predictions", str(good), "--format", "momad", "--infos",
         str(tmp_path / "ego_frame.pkl")])


def _with_empty_annotations(infos: dict, every: int = 3) -> dict:
    """Every ``every``-th sample without annotations, as the converter writes such a sample:
    (0, ...) arrays, which pickle protocol 2 stores through ``__builtin__.bytes``."""
    for info in infos["infos"][::every]:
        for key in ("gt_boxes", "gt_velocity", "gt_agent_fut_trajs", "gt_agent_fut_masks"):
            info[key] = info[key][:0]
        for key in ("gt_names", "num_lidar_pts", "num_radar_pts", "valid_flag"):
            info[key] = np.asarray(info[key])[:0]
        info["instance_inds"] = []
        info["map_annos"] = {0: [], 1: [], 2: []}
    return infos


def test_protocol_2_pair_with_empty_arrays_scores_like_npz(nusc, mini_cache, mini_cache_dir,
                                                           tmp_path):
    infos = _dump(_with_empty_annotations(build_upstream_infos(nusc, MINI_VAL, 12)),
                  tmp_path / "nuscenes_infos_val_6s.pkl")
    assert b"__builtin__\nbytes" in infos.read_bytes()  # what the old unpickler refused
    tokens = read_infos(infos).sample_tokens.tolist()
    plans = _plans_for(mini_cache, tokens, 12)
    results = build_upstream_results(plans)
    for entry in results[::4]:  # samples with no detections: empty arrays in the results too
        entry["img_bbox"]["vectors"] = []
        entry["img_bbox"]["scores"] = np.zeros(0, dtype=np.float32)
        entry["img_bbox"]["labels"] = np.zeros(0, dtype=np.int64)
    _dump(results, tmp_path / "results.pkl")
    np.savez(tmp_path / "ours.npz", sample_tokens=np.asarray(tokens), plans=plans)
    runs = {"pickle": ["--predictions", str(tmp_path / "results.pkl"), "--format",
                       "sparsedrive", "--infos", str(infos)],
            "npz": ["--predictions", str(tmp_path / "ours.npz")]}
    for name, source in runs.items():
        run = _cli("eval", "--cache", str(mini_cache_dir), *source, "--out", str(tmp_path / name))
        assert run.returncode == 0, run.stderr
    got, reference = _metrics(tmp_path / "pickle"), _metrics(tmp_path / "npz")
    assert got["num_samples"] == reference["num_samples"] == 57
    assert got["per_step"] == reference["per_step"]
    assert got["reporting"] == reference["reporting"]


@pytest.mark.slow
def test_convert_results_refuses_plans_in_another_frame(nusc, mini_cache, mini_cache_dir,
                                                         infos_12, tmp_path):
    """The convert route runs eval's frame check against the infos' GT: swapped or mirrored
    plans are refused in one line and nothing is written; --no-sanity converts them, and eval
    then scores the converted file only with --no-sanity."""
    infos = read_infos(infos_12)
    gt = infos.gt_xy.astype(np.float32).astype(np.float64)
    cases = {"swapped": (gt[..., ::-1], "x and y swapped"),
             "mirrored": (gt * np.array([-1.0, 1.0]), "x mirrored"),
             "huge": (np.where(np.arange(len(gt))[:, None, None] == 3, 1e30, gt), "1e+30")}
    for name, (plans, cause) in cases.items():
        _dump(build_upstream_results(plans), tmp_path / f"{name}.pkl")
        convert = ["convert-results", str(tmp_path / f"{name}.pkl"), "--format", "sparsedrive",
                   "--infos", str(infos_12), "--out", str(tmp_path / f"{name}.npz")]
        refused = _cli(*convert)
        assert refused.returncode == 2 and cause in refused.stderr, refused.stderr
        assert "--no-sanity" in refused.stderr and len(refused.stderr.strip().splitlines()) == 1
        assert str(tmp_path / f"{name}.pkl") in refused.stderr
        assert not (tmp_path / f"{name}.npz").exists()
    honest = _plans_for(mini_cache, infos.sample_tokens.tolist(), 12)
    _dump(build_upstream_results(honest), tmp_path / "honest.pkl")
    run = _cli("convert-results", str(tmp_path / "honest.pkl"), "--format", "sparsedrive",
               "--infos", str(infos_12), "--out", str(tmp_path / "honest.npz"))
    assert run.returncode == 0 and "frame check passed against the infos' GT" in run.stdout
    run = _cli("convert-results", str(tmp_path / "swapped.pkl"), "--format", "sparsedrive",
               "--infos", str(infos_12), "--out", str(tmp_path / "swapped.npz"), "--no-sanity")
    assert run.returncode == 0 and "frame check skipped (--no-sanity)" in run.stdout
    scored = ["eval", "--cache", str(mini_cache_dir), "--predictions",
              str(tmp_path / "swapped.npz"), "--out", str(tmp_path / "eval")]
    assert _cli(*scored).returncode == 2
    assert _cli(*scored, "--no-sanity").returncode == 0
    assert _metrics(tmp_path / "eval")["sanity_check"] == "skipped (--no-sanity)"
