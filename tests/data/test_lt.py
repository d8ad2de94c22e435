"""LT-nuScenes curation: hand-built kinematic profiles, exclusions, the scene rule, manifests."""

from __future__ import annotations

import dataclasses
import json
import subprocess
import sys

import numpy as np
import pytest

from stabledrive.cli import main as cli_main
from stabledrive.config import LTConfig
from stabledrive.data.cache import PlanningCache
from stabledrive.data.lt import (MANIFEST_SCHEMA, Event, EventType, MotionState, SceneReason,
                                 TargetReason, TargetResult, check_lt_config, curate,
                                 detect_events, exclusion_rule, heading_change_deg,
                                 load_lt_manifest, scene_coverage, target_kinematics,
                                 write_manifest)

DT = 0.5
CFG = LTConfig()
S, A, C, D = (MotionState.STATIONARY, MotionState.ACCELERATING, MotionState.CRUISING,
              MotionState.DECELERATING)


def profile(velocities: list[float], previous_velocity: float | None = None,
            past_poses: int = 2) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Straight-line target from forward velocities v_0 ... v_12 [m/s] (v_0: now, past).

    Returns future_xy (12, 2), history_xy (4, 2), history_mask (4,). ``previous_velocity`` is
    v_-1 (default v_0); ``past_poses`` how many past poses exist (0: first frame of a scene).
    """
    v = np.asarray(velocities, dtype=np.float64)
    assert v.shape == (13,)
    future_y = np.cumsum(v[1:] * DT)
    history_xy = np.zeros((4, 2))
    mask = np.zeros(4, dtype=bool)
    history_xy[0, 1] = -v[0] * DT
    history_xy[1, 1] = history_xy[0, 1] - (v[0] if previous_velocity is None
                                           else previous_velocity) * DT
    mask[:past_poses] = True
    history_xy[~mask] = 0.0
    future = np.stack([np.zeros(12), future_y], axis=-1)
    return future, history_xy, mask


def events_of(velocities: list[float], cfg: LTConfig = CFG, **kwargs) -> list[tuple[str, float]]:
    kin = target_kinematics(*profile(velocities, **kwargs), cfg)
    return [(e.type.value, e.onset_s) for e in detect_events(kin, cfg)]


def ramp(start: float, accelerations: list[float]) -> list[float]:
    """v_0 = start, then v_h = v_{h-1} + a_h * DT for the 12 given a_h [m/s^2]."""
    assert len(accelerations) == 12
    return list(start + np.concatenate([[0.0], np.cumsum(np.asarray(accelerations) * DT)]))


# -- kinematics and motion states ------------------------------------------------------------


def test_constant_speed_is_cruising_with_exact_velocity():
    kin = target_kinematics(*profile([8.0] * 13), CFG)
    np.testing.assert_allclose(kin.velocity_mps, 8.0)
    np.testing.assert_allclose(kin.acceleration_mps2, 0.0)
    np.testing.assert_allclose(kin.times_s, np.arange(13) * DT)
    assert kin.state_string() == "C" * 13
    assert detect_events(kin, CFG) == ()


def test_first_frame_of_a_scene_masks_what_needs_past_poses():
    kin = target_kinematics(*profile([8.0] * 13, past_poses=0), CFG)
    assert not kin.velocity_mask[0] and kin.velocity_mask[1:].all()
    assert not kin.acceleration_mask[:2].any() and kin.acceleration_mask[2:].all()
    assert kin.state_string() == "??" + "C" * 11
    one_pose = target_kinematics(*profile([8.0] * 13, past_poses=1), CFG)
    assert one_pose.velocity_mask.all() and not one_pose.acceleration_mask[0]
    assert one_pose.state_string() == "?" + "C" * 12


def test_stationary_boundary_is_strict_at_exactly_half_a_metre_per_second():
    velocities = [0.5, 0.5, 0.25, -0.25, -0.5, 0.0] + [0.0] * 7
    kin = target_kinematics(*profile(velocities, previous_velocity=0.5), CFG)
    np.testing.assert_array_equal(kin.velocity_mps, velocities)  # exact: no rounding
    # |v| = 0.5 is moving (also reversing at -0.5, where a = -0.5 exactly: cruising).
    assert kin.state_string()[:6] == "CCSSCS"


def test_acceleration_boundary_is_strict_at_exactly_half_a_metre_per_second_squared():
    # a = +0.5 and -0.5 exactly are cruising; +0.75 / -0.75 are accelerating / decelerating.
    kin = target_kinematics(*profile(ramp(5.0, [0.5, -0.5, 0.75, -0.75] + [0.0] * 8)), CFG)
    np.testing.assert_array_equal(kin.acceleration_mps2[1:5], [0.5, -0.5, 0.75, -0.75])
    assert kin.state_string()[:5] == "CCCAD"


def test_stationary_takes_precedence_over_acceleration():
    kin = target_kinematics(*profile([0.0, 0.4, 0.0] + [0.0] * 10), CFG)  # a = +0.8 at step 1
    assert kin.acceleration_mps2[1] == pytest.approx(0.8)
    assert kin.states[1] == S


# -- events -----------------------------------------------------------------------------------


def test_sustained_acceleration_needs_exactly_two_steps():
    two = ramp(5.0, [0, 0, 1.0, 1.0] + [0] * 8)  # A at steps 3, 4: 1.0 s
    assert events_of(two) == [("sustained_acceleration", 1.5)]
    one = ramp(5.0, [0, 0, 1.0] + [0] * 9)  # A at step 3 only: 0.5 s
    assert events_of(one) == []
    assert events_of(two, dataclasses.replace(CFG, sustained_s=1.5)) == []
    # The last two steps still count: onset 5.5 s, end 6.0 s.
    kin = target_kinematics(*profile(ramp(5.0, [0] * 10 + [1.0, 1.0])), CFG)
    assert detect_events(kin, CFG) == (Event(EventType.SUSTAINED_ACCELERATION, 5.5, 6.0),)


def test_sustained_deceleration_and_its_threshold_boundary():
    assert events_of(ramp(8.0, [0] * 5 + [-1.0, -1.0, -1.0] + [0] * 4)) == [
        ("sustained_deceleration", 3.0)]
    assert events_of(ramp(8.0, [0] * 5 + [-0.5, -0.5, -0.5] + [0] * 4)) == []  # a = -0.5: C


def test_deceleration_underway_at_the_present_has_onset_zero():
    kin = target_kinematics(*profile(ramp(8.0, [-1.0] * 3 + [0] * 9), previous_velocity=8.5), CFG)
    assert kin.state_string()[:4] == "DDDD"
    assert detect_events(kin, CFG) == (Event(EventType.SUSTAINED_DECELERATION, 0.0, 1.5),)
    # Only one future step of it (steps 0 and 1) is not sustained in the future.
    assert events_of(ramp(8.0, [-1.0] + [0] * 11), previous_velocity=8.5) == []


def test_stop_onset_and_boundary():
    # 2.0 -> 1.0 -> 0.5 (moving, |v| = 0.5 exactly) -> 0.25 (stationary) at step 4.
    assert ("stop", 2.0) in events_of([3.0, 2.0, 1.0, 0.5, 0.25] + [0.0] * 8)
    assert [e for e in events_of([3.0, 2.0, 1.0, 0.5, 0.5] + [0.5] * 8) if e[0] == "stop"] == []


def test_restart_onset():
    assert events_of([0.0] * 6 + [1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0]) == [
        ("restart", 3.0), ("sustained_acceleration", 3.0)]


def test_transition_at_half_a_second_uses_the_present_state():
    stopping = [1.0, 0.0] + [0.0] * 11  # moving now, stationary at step 1
    assert ("stop", 0.5) in events_of(stopping)
    assert [e for e in events_of(stopping, past_poses=0) if e[0] == "stop"] == []


def test_stop_restart_persistence_option():
    creep = [0.0] * 5 + [0.75] + [0.0] * 7  # one step of creeping (moving) at 2.5 s
    assert events_of(creep) == [("restart", 2.5), ("stop", 3.0)]
    assert events_of(creep, dataclasses.replace(CFG, stop_restart_min_s=1.0)) == [("stop", 3.0)]


def test_reversal_adjacent_with_gap_and_without():
    adjacent = ramp(5.0, [0, 1, 1, -1, -1] + [0] * 7)  # A 2-3, D 4-5
    assert events_of(adjacent) == [("sustained_acceleration", 1.0),
                                   ("sustained_deceleration", 2.0), ("reversal", 2.0)]
    one_gap = ramp(5.0, [0, -1, -1, 0, 1, 1] + [0] * 6)  # D 2-3, C 4, A 5-6
    assert ("reversal", 2.5) in events_of(one_gap)
    two_gap = ramp(5.0, [0, -1, -1, 0, 0, 1, 1] + [0] * 5)  # two cruising steps: no reversal
    assert "reversal" not in [t for t, _ in events_of(two_gap)]
    wider = dataclasses.replace(CFG, reversal_max_gap_s=1.0)
    assert ("reversal", 3.0) in events_of(two_gap, wider)
    short_first = ramp(5.0, [0, 1, -1, -1] + [0] * 8)  # A lasts one step only
    assert "reversal" not in [t for t, _ in events_of(short_first)]


def test_reversal_from_the_present_run():
    # Decelerating at steps 0 and 1 (the present counts), accelerating from step 2.
    kin = target_kinematics(*profile(ramp(8.0, [-1, 1, 1] + [0] * 9), previous_velocity=8.5), CFG)
    assert kin.state_string()[:4] == "DDAA"
    assert [(e.type.value, e.onset_s) for e in detect_events(kin, CFG)] == [
        ("sustained_acceleration", 1.0), ("reversal", 1.0)]


def test_bad_profile_shapes_are_errors():
    with pytest.raises(ValueError, match="future_xy"):
        target_kinematics(np.zeros((12, 3)), np.zeros((4, 2)), np.zeros(4, bool))
    with pytest.raises(ValueError, match="history"):
        target_kinematics(np.zeros((12, 2)), np.zeros((4, 2)), np.zeros(3, bool))


# -- exclusions -------------------------------------------------------------------------------


@pytest.mark.parametrize("end_xy, heading, expected", [
    ((0.0, 2.0), 15.0, TargetReason.TURNING),  # both boundaries exactly
    ((0.0, 2.0), -15.0, TargetReason.TURNING),
    ((0.0, 2.0), 14.99, None),
    ((0.0, 1.99), 40.0, None),  # turning in place: displacement below 2 m
    ((1.5, 5.0), 0.0, TargetReason.LANE_CHANGE),  # both boundaries exactly
    ((-1.5, 5.0), 0.0, TargetReason.LANE_CHANGE),
    ((1.49, 30.0), 0.0, None),
    ((3.0, 4.99), 0.0, None),
    ((-3.0, 30.0), 20.0, TargetReason.TURNING),  # both match: turning is checked first
])
def test_exclusion_rules(end_xy, heading, expected):
    assert exclusion_rule(np.asarray(end_xy), heading, CFG) is expected


def test_heading_change_from_lidar_poses():
    def pose(yaw_deg: float, x: float, y: float) -> np.ndarray:
        c, s = np.cos(np.radians(yaw_deg)), np.sin(np.radians(yaw_deg))
        m = np.eye(4)
        m[:2, :2] = [[c, -s], [s, c]]
        m[:2, 3] = [x, y]
        return m

    now = pose(30.0, 100.0, -50.0)
    assert heading_change_deg(now, pose(50.0, 120.0, -40.0)) == pytest.approx(20.0)
    assert heading_change_deg(now, pose(-170.0, 0.0, 0.0)) == pytest.approx(160.0)
    assert heading_change_deg(now, pose(30.0, 0.0, 0.0)) == pytest.approx(0.0, abs=1e-9)


# -- the scene rule ---------------------------------------------------------------------------


def _event(kind: EventType, onset: float) -> Event:
    return Event(kind, onset, onset)


def test_scene_rule_passes_with_joint_coverage_across_targets():
    targets = [[_event(EventType.STOP, 2.0)], [_event(EventType.RESTART, 2.5)],
               [_event(EventType.SUSTAINED_ACCELERATION, 4.0)],
               [_event(EventType.SUSTAINED_DECELERATION, 0.0)]]
    coverage = scene_coverage(targets, CFG)
    assert coverage.passes and coverage.windows == ("early", "middle", "far")


def test_scene_rule_missing_types_and_windows():
    targets = [[_event(EventType.STOP, 1.0), _event(EventType.REVERSAL, 3.5)],
               [_event(EventType.SUSTAINED_ACCELERATION, 0.0)]]
    coverage = scene_coverage(targets, CFG)
    assert not coverage.passes
    assert coverage.missing_event_types == (EventType.RESTART, EventType.SUSTAINED_DECELERATION)
    assert coverage.missing_windows == ("far",)  # a reversal onset counts for a window
    assert "restart" in coverage.describe() and "far" in coverage.describe()


@pytest.mark.parametrize("onset, window", [(0.5, "early"), (2.0, "early"), (2.5, "middle"),
                                           (3.5, "middle"), (4.0, "far"), (6.0, "far")])
def test_onset_window_boundaries_are_closed(onset, window):
    assert scene_coverage([[_event(EventType.STOP, onset)]], CFG).windows == (window,)


def test_onset_zero_and_gaps_are_in_no_window():
    for onset in (0.0, 2.25, 3.75, 6.5):
        assert scene_coverage([[_event(EventType.STOP, onset)]], CFG).windows == ()


def test_config_checks_name_the_field():
    with pytest.raises(ValueError, match="sustained_s"):
        check_lt_config(LTConfig(sustained_s=0.0))
    with pytest.raises(ValueError, match="middle_onset_s"):
        check_lt_config(LTConfig(middle_onset_s=(3.5, 2.5)))
    check_lt_config(LTConfig())


# -- the bundled data -------------------------------------------------------------------------


def _reference_states(cache: PlanningCache, i: int) -> str:
    """An independent vectorised state string of steps 0 ... T (all past poses available)."""
    a = cache.arrays
    y = np.concatenate([a["ego_history_xy"][i, 1::-1, 1], [0.0], a["ego_future_xy"][i, :, 1]])
    v = np.diff(y) / 0.5
    acc = np.diff(v) / 0.5
    v = v[1:]
    letters = np.where(np.abs(v) < 0.5, "S", np.where(acc > 0.5, "A",
                                                      np.where(acc < -0.5, "D", "C")))
    return "".join(letters)


@pytest.fixture(scope="module")
def all_rule_off(mini_cache):
    return curate(mini_cache, "all", scene_rule=False)


def test_curation_accounts_for_every_sample(mini_cache, all_rule_off):
    cur = all_rule_off
    assert len(cur.targets) == mini_cache.num_samples
    complete = mini_cache.complete_future(np.arange(mini_cache.num_samples))
    for t in cur.targets:
        assert (t.reason is TargetReason.INCOMPLETE_FUTURE) == (not complete[t.index])
        if t.kinematics is None:
            continue
        if mini_cache.arrays["ego_history_mask"][t.index, :2].all():
            assert t.kinematics.state_string() == _reference_states(mini_cache, t.index)
        geometric = exclusion_rule(t.end_xy, t.heading_change_deg, CFG)
        if geometric is not None:
            assert t.reason is geometric
        elif not t.events:
            assert t.reason is TargetReason.NO_LONGITUDINAL_EVENT
        else:
            assert t.reason is None  # scene rule off: every eligible target is scored
    manifest = cur.manifest()
    counts = manifest["counts"]
    assert counts["scored_targets"] + sum(counts["excluded_targets_by_reason"].values()) \
        == mini_cache.num_samples
    assert counts["scored_targets"] == len(manifest["targets"]) > 0
    kept = set(manifest["kept_scenes"])
    assert kept == {t.scene for t in cur.scored}
    assert {s["scene"] for s in manifest["excluded_scenes"]}.isdisjoint(kept)


def test_scene_rule_on_excludes_eligible_targets_with_the_scene_reason(mini_cache, all_rule_off):
    on = curate(mini_cache, "all", scene_rule=True)
    by_token = {t.sample_token: t for t in on.targets}
    for scene in on.scenes:
        assert scene.kept == scene.coverage.passes and scene.kept == (scene.reason is None)
        if scene.num_eligible and not scene.kept:
            assert scene.reason is SceneReason.SCENE_RULE
    for t in all_rule_off.scored:
        now = by_token[t.sample_token]
        expected = None if now.scene in on.manifest()["kept_scenes"] \
            else TargetReason.SCENE_EXCLUDED
        assert now.reason is expected and now.events == t.events


def test_manifest_round_trip_and_cache_checks(mini_cache, tmp_path):
    cur = curate(mini_cache, "mini_val", scene_rule=False)
    path = write_manifest(cur.manifest(), tmp_path / "lt" / "manifest.json")
    assert not list(path.parent.glob(".*tmp"))  # the temporary file was renamed away
    subset = load_lt_manifest(path, mini_cache)
    assert subset.scene_names == tuple(mini_cache.manifest["splits"]["mini_val"])
    np.testing.assert_array_equal(subset.frame_indices, mini_cache.split_indices("mini_val"))
    assert np.isin(subset.target_indices, subset.frame_indices).all()
    assert len(subset.target_indices) == len(cur.scored)
    np.testing.assert_array_equal(subset.target_has_preceding_cycle,
                                  mini_cache.arrays["continuous"][subset.target_indices])
    manifest = json.loads(path.read_text())
    assert manifest["schema"] == MANIFEST_SCHEMA and manifest["scene_rule"] == "off"

    other = dict(manifest, cache_key="0123456789abcdef")
    (tmp_path / "other.json").write_text(json.dumps(other))
    with pytest.raises(ValueError, match="curated from the cache with key 0123456789abcdef"):
        load_lt_manifest(tmp_path / "other.json", mini_cache)
    partial = dict(manifest, frames=manifest["frames"][1:])
    (tmp_path / "partial.json").write_text(json.dumps(partial))
    with pytest.raises(ValueError, match="not all frames of the kept scenes"):
        load_lt_manifest(tmp_path / "partial.json", mini_cache)
    (tmp_path / "wrong.json").write_text(json.dumps({"schema": "something-else"}))
    with pytest.raises(ValueError, match="not an LT-nuScenes manifest"):
        load_lt_manifest(tmp_path / "wrong.json", mini_cache)
    with pytest.raises(FileNotFoundError):
        load_lt_manifest(tmp_path / "missing.json", mini_cache)
    empty = write_manifest(curate(mini_cache, "mini_val").manifest(), tmp_path / "on.json")
    if not json.loads(empty.read_text())["kept_scenes"]:
        with pytest.raises(ValueError, match="keeps no scene"):
            load_lt_manifest(empty, mini_cache)


def test_split_without_complete_future_targets_is_an_error(mini_cache):
    arrays = dict(mini_cache.arrays, ego_future_mask=np.zeros_like(
        mini_cache.arrays["ego_future_mask"]))
    crippled = PlanningCache(mini_cache.root, mini_cache.manifest, arrays)
    with pytest.raises(ValueError, match="no sample with a complete 12-step future"):
        curate(crippled, "mini_val")
    with pytest.raises(ValueError, match="lt.step_s"):
        curate(mini_cache, "mini_val", LTConfig(step_s=0.25))


def test_profile_plot_writes_a_png(tmp_path):
    from stabledrive.plots.lt import plot_target_profile

    future, history, mask = profile([3.0, 2.0, 1.0, 0.25] + [0.0] * 9)
    kin = target_kinematics(future, history, mask, CFG)
    target = TargetResult(index=0, sample_token="f" * 32, scene="scene-test", index_in_scene=3,
                          kinematics=kin, events=detect_events(kin, CFG),
                          heading_change_deg=0.0, end_xy=future[-1], reason=None)
    path = plot_target_profile(target, tmp_path / "plots" / "one.png", CFG)
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    with pytest.raises(ValueError, match="no complete future"):
        plot_target_profile(dataclasses.replace(target, kinematics=None), tmp_path / "x.png")


# -- the command line -------------------------------------------------------------------------


def test_cli_lt_curate_end_to_end(mini_cache_dir, tmp_path):
    out = tmp_path / "val.json"
    done = subprocess.run(
        [sys.executable, "-m", "stabledrive", "data", "lt-curate", "--cache", str(mini_cache_dir),
         "--split", "mini_val", "--out", str(out), "--scene-rule", "off",
         "--set", "lt.sustained_s=1.0"], capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    assert "scored" in done.stdout and out.is_file()
    manifest = json.loads(out.read_text())
    assert manifest["config"]["sustained_s"] == 1.0 and manifest["split"] == "mini_val"


def test_cli_errors_are_one_line(mini_cache_dir, tmp_path, capsys):
    base = ["data", "lt-curate", "--cache", str(mini_cache_dir), "--out",
            str(tmp_path / "m.json")]
    assert cli_main(base + ["--split", "mini_val", "--set", "model.d_model=8"]) == 2
    assert "only lt.FIELD=VALUE" in capsys.readouterr().err
    assert cli_main(base + ["--split", "mini_val", "--set", "lt.no_such_field=1"]) == 2
    assert "no_such_field" in capsys.readouterr().err
    assert cli_main(base + ["--split", "nope"]) == 2
    assert "unknown split" in capsys.readouterr().err
    assert not (tmp_path / "m.json").exists()


def test_every_scene_result_counts_the_samples_of_its_own_scene(mini_cache):
    # Scenes are grouped in one pass over the targets (issue #25): each scene result must still
    # hold exactly its own samples, counted here straight from the cache arrays.
    for split in ("mini_train", "all"):
        indices = mini_cache.split_indices(split)
        names = mini_cache.arrays["scene_name"][indices]
        complete = mini_cache.complete_future(indices)
        curation = curate(mini_cache, split, scene_rule=False)
        assert [s.scene for s in curation.scenes] == list(dict.fromkeys(names.tolist()))
        for scene in curation.scenes:
            own = names == scene.scene
            assert scene.num_frames == int(own.sum())
            assert scene.num_targets == int(complete[own].sum())
            assert scene.num_eligible == sum(t.eligible for t in curation.targets
                                             if t.scene == scene.scene)
