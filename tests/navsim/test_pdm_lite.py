"""pdm-lite (unofficial NAVSIM-like score): hand-built scenes with known answers, the tracker,
and the evaluation on the bundled data."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from stabledrive.navsim.pdm_lite.score import PDMLiteConfig, score_trajectory
from stabledrive.navsim.pdm_lite.aggregate import combine_scores
from stabledrive.navsim.pdm_lite.comfort import extended_comfort
from stabledrive.navsim.pdm_lite.map import LaneGeometry, LaneMap
from stabledrive.navsim.pdm_lite.scene import (agents_at_steps, ego_states_from_plan,
                                                progress_path)
from stabledrive.navsim.tracking import rear_axle_poses, states_from_poses, track_states

CFG = PDMLiteConfig()
T = 12
TIMES = 0.5 * np.arange(1, T + 1)
HISTORY_TIMES = -0.5 * np.arange(1, 5)


def _road(direction: float = 1.0, half_width_m: float = 2.0, centre_x_m: float = 0.0
          ) -> LaneGeometry:
    """A straight lane along y (travel towards +y if direction > 0) in the lidar frame."""
    polygon = np.array([[centre_x_m - half_width_m, -100.0], [centre_x_m + half_width_m, -100.0],
                        [centre_x_m + half_width_m, 200.0], [centre_x_m - half_width_m, 200.0]])
    y = np.linspace(-100.0, 200.0, 301)[:: int(np.sign(direction))]
    return LaneGeometry(LaneMap((polygon,), (np.stack([np.full_like(y, centre_x_m), y], -1),)))


def _straight(speed_mps: float, lateral_m: np.ndarray | float = 0.0) -> np.ndarray:
    return np.stack([np.broadcast_to(lateral_m, TIMES.shape), speed_mps * TIMES], -1)


def _braking(speed_mps: float, deceleration_mps2: float) -> np.ndarray:
    t_stop = speed_mps / deceleration_mps2
    t = np.minimum(TIMES, t_stop)
    return np.stack([np.zeros(T), speed_mps * t - 0.5 * deceleration_mps2 * t ** 2], -1)


def _agents(*specs: tuple[float, float, float, float, bool]):
    """Agents (x, y, vy [m/s], yaw, is_road_user) moving along y, 4.5 x 1.9 m."""
    xy = np.array([[x, y] for x, y, _, _, _ in specs]).reshape(-1, 2)
    future = xy[:, None] + np.array([[0.0, v] for _, _, v, _, _ in specs]).reshape(-1, 1, 2) \
        * TIMES[None, :, None]
    size = np.tile([4.5, 1.9, 1.6], (len(specs), 1))
    return agents_at_steps(xy, np.array([s[3] for s in specs]), size, future,
                           np.ones((len(specs), T), bool), np.array([s[4] for s in specs]),
                           TIMES, CFG.step_s, CFG.num_steps + 9)


NO_AGENTS = _agents()


def _states(plan: np.ndarray, history_speed_mps: float = 10.0, track: bool = False):
    history = np.stack([np.zeros(4), history_speed_mps * HISTORY_TIMES], -1)
    return ego_states_from_plan(plan, TIMES, history, HISTORY_TIMES, np.ones(4, bool),
                                CFG.horizon_s, CFG.step_s, CFG.rear_axle_to_lidar_m,
                                tracking=CFG.tracking if track else None)


def _score(plan, agents=NO_AGENTS, lanes="road", expert=None, extended=1.0, **kwargs):
    lanes = _road() if lanes == "road" else lanes
    expert = plan if expert is None else expert
    line = progress_path(expert, CFG.lidar_to_center_m)
    terms = [score_trajectory(*_states(p, **kwargs), agents, lanes, np.eye(4), line, CFG)
             for p in (plan, expert)]
    return terms[0], combine_scores(terms[0], terms[1], extended, CFG)


def test_free_straight_road_scores_one_everywhere():
    terms, scores = _score(_straight(10.0))
    assert all(value == 1.0 for value in scores["v1"].values()), scores["v1"]
    assert all(value == 1.0 for value in scores["v2"].values()), scores["v2"]
    assert terms.progress_m == pytest.approx(40.0, abs=0.5)


def test_stopped_car_ahead_on_the_path_is_an_at_fault_collision():
    car = _agents((0.0, 25.0, 0.0, math.pi / 2, True))
    terms, scores = _score(_straight(10.0), car, expert=_braking(10.0, 2.5))
    assert terms.no_at_fault_collision == 0.0
    assert terms.time_to_collision_v1 == 0.0
    assert scores["v1"]["score"] == 0.0 and scores["v2"]["score"] == 0.0


def test_stopped_static_object_costs_half():
    cone = _agents((0.0, 25.0, 0.0, math.pi / 2, False))
    terms, _ = _score(_straight(10.0), cone, expert=_braking(10.0, 2.5))
    assert terms.no_at_fault_collision == 0.5


def test_rear_ended_by_a_faster_car_is_not_at_fault():
    chaser = _agents((0.0, -9.0, 10.0, math.pi / 2, True))  # ego 5 m/s, the car behind 10 m/s
    terms, _ = _score(_straight(5.0), chaser, history_speed_mps=5.0)
    assert terms.no_at_fault_collision == 1.0
    # The same car parked ahead of the ego's end point is the ego's fault.
    parked = _agents((0.0, 21.0, 0.0, math.pi / 2, True))
    assert _score(_straight(5.0), parked, history_speed_mps=5.0,
                  expert=_braking(5.0, 2.0))[0].no_at_fault_collision == 0.0


def test_stopping_short_of_a_car_keeps_no_collision_but_fails_time_to_collision():
    car = _agents((0.0, 30.0, 0.0, math.pi / 2, True))
    plan = _braking(10.0, 100.0 / (2 * 24.5))  # stops after 24.5 m: the bumper 0.7 m short
    terms, _ = _score(plan, car)
    assert terms.no_at_fault_collision == 1.0
    assert terms.time_to_collision_v1 == 0.0


def test_a_corner_off_the_drivable_polygon_fails_drivable_area():
    drift = _straight(10.0, lateral_m=np.linspace(0.2, 2.4, T))
    terms, scores = _score(drift)
    assert terms.drivable_area_compliance == 0.0
    assert scores["v1"]["score"] == 0.0
    # The same motion in a lane wide enough for it is compliant.
    assert _score(drift, lanes=_road(half_width_m=4.0))[0].drivable_area_compliance == 1.0


def test_hard_brake_fails_comfort():
    terms, scores = _score(_braking(10.0, 8.0), expert=_straight(10.0))
    assert terms.comfort == 0.0 and terms.history_comfort == 0.0
    assert _score(_braking(10.0, 1.5))[0].comfort == 1.0


def test_identical_consecutive_plans_have_extended_comfort():
    states, past = _states(_straight(10.0))
    future = states.slice_steps(past)
    assert extended_comfort(future, future, 5)
    braking, past = _states(_braking(10.0, 4.0))
    assert not extended_comfort(future, braking.slice_steps(past), 5)


def test_driving_against_the_lane_direction_fails_driving_direction():
    terms, _ = _score(_straight(10.0), lanes=_road(direction=-1.0))
    assert terms.driving_direction_compliance == 0.0
    assert _score(_straight(1.0), lanes=_road(direction=-1.0),
                  history_speed_mps=1.0)[0].driving_direction_compliance == 1.0  # 4 m < 2 m/s


def test_lane_keeping_fails_after_two_seconds_off_the_centerline():
    terms, _ = _score(_straight(10.0), lanes=_road(centre_x_m=0.8, half_width_m=3.0))
    assert terms.lane_keeping == 0.0 and terms.drivable_area_compliance == 1.0


def test_progress_is_normalised_by_the_expert_with_a_five_metre_floor():
    _, scores = _score(_straight(5.0), expert=_straight(10.0), history_speed_mps=10.0)
    assert scores["v1"]["ego_progress"] == pytest.approx(0.5, abs=0.03)
    slow = _score(_straight(0.5), expert=_straight(1.0), history_speed_mps=1.0)[1]
    assert slow["v1"]["ego_progress"] == 1.0  # the expert moves < 5 m


def test_without_lane_polygons_the_map_terms_are_unavailable_not_one():
    terms, scores = _score(_straight(10.0), lanes=None)
    assert math.isnan(terms.drivable_area_compliance) and math.isnan(terms.lane_keeping)
    assert math.isnan(scores["v1"]["drivable_area_compliance"])
    assert math.isnan(scores["v1"]["score"]) and math.isnan(scores["v2"]["score"])
    assert terms.no_at_fault_collision == 1.0  # the other terms still come out
    with pytest.raises(ValueError, match="no lane polygons"):
        LaneGeometry(LaneMap(()))


def test_plans_shorter_than_the_horizon_are_an_error():
    with pytest.raises(ValueError, match="4.0 s"):
        ego_states_from_plan(_straight(10.0)[:6], TIMES[:6], np.zeros((4, 2)), HISTORY_TIMES,
                             np.zeros(4, bool), 4.0, 0.1, CFG.rear_axle_to_lidar_m)


def test_agents_are_interpolated_with_headings_from_their_path():
    agents = agents_at_steps(np.array([[0.0, 0.0], [5.0, 5.0]]), np.array([0.3, 1.0]),
                             np.array([[4.0, 2.0, 1.5]] * 2),
                             np.stack([np.stack([TIMES * 4.0, np.zeros(T)], -1),
                                       np.full((T, 2), 5.0)]),
                             np.array([[True] * T, [True] * 3 + [False] * 9]),
                             np.array([True, False]), TIMES, 0.1, 31)
    np.testing.assert_allclose(agents.xy[0, 5], [2.0, 0.0])
    np.testing.assert_allclose(agents.heading[0, 1:], 0.0)  # moving along +x
    np.testing.assert_allclose(agents.speed[0], 4.0)
    np.testing.assert_allclose(agents.heading[1], 1.0)  # standing: the annotated yaw
    assert agents.valid[1, :16].all() and not agents.valid[1, 16:].any()


def test_tracker_follows_straight_and_curved_references():
    dt, t = 0.1, 0.1 * np.arange(41)
    straight = states_from_poses(np.stack([np.zeros(41), 8.0 * t], -1), np.full(41, np.pi / 2),
                                 dt)
    np.testing.assert_allclose(track_states(straight).xy, straight.xy, atol=1e-9)
    radius, speed = 25.0, 8.0
    angle = speed * t / radius
    circle = np.stack([radius * np.cos(angle) - radius, radius * np.sin(angle)], -1)
    rear, heading = rear_axle_poses(circle, dt, 0.0, np.pi / 2)
    reference = states_from_poses(rear, heading, dt)
    tracked = track_states(reference)
    assert np.linalg.norm(tracked.xy - reference.xy, axis=-1).max() < 0.3
    np.testing.assert_allclose(tracked.acceleration[10:-3, 1], speed ** 2 / radius, atol=0.2)


def test_tracked_scoring_keeps_the_free_road_answers():
    terms, scores = _score(_straight(10.0), track=True)
    assert scores["v1"]["score"] == 1.0 and terms.comfort == 1.0


@pytest.mark.slow
def test_reference_planners_on_the_bundled_data(mini_cache, dataroot, tmp_path):
    from stabledrive.data.maps import LanesJsonMapSource
    from stabledrive.evaluation.evaluate import evaluated_indices, reference_plans
    from stabledrive.navsim.evaluate import evaluate_pdm_lite, write_pdm_lite_report

    indices = evaluated_indices(mini_cache, mini_cache.split_indices("mini_val"))
    source = LanesJsonMapSource(dataroot / "maps")
    per, summary = evaluate_pdm_lite(mini_cache, indices,
                                     reference_plans(mini_cache, indices, "gt"), source, CFG)
    assert summary["num_samples"] == 57 and summary["official"] is False
    raw = summary["plan_terms_lite"]
    assert raw["no_at_fault_collision"]["mean"] == 1.0
    assert raw["drivable_area_compliance"]["mean"] == 1.0
    assert summary["v1_lite"]["score"]["mean"] > 0.95
    stationary = evaluate_pdm_lite(mini_cache, indices,
                                   reference_plans(mini_cache, indices, "stationary"), source,
                                   CFG)[1]
    assert stationary["v1_lite"]["score"]["mean"] < summary["v1_lite"]["score"]["mean"] - 0.2
    write_pdm_lite_report(tmp_path, "gt", per, summary, {"planner": "gt"})
    record = json.loads((tmp_path / "pdm_lite_metrics.json").read_text())
    assert record["v1_lite"]["score"]["count"] == 57
    assert "PDMS" not in "".join(record["v1_lite"]) + "".join(record["v2_lite"])
    assert "unofficial" in (tmp_path / "pdm_lite_metrics.md").read_text()
    rows = (tmp_path / "pdm_lite_per_sample.csv").read_text().splitlines()
    assert len(rows) == 58 and rows[0].startswith("sample_token,scene_name,v1_lite.")
    assert (tmp_path / "pdm_lite_terms.png").stat().st_size > 0


def test_evaluation_rejects_short_plans_and_reports_missing_maps(mini_cache):
    from stabledrive.evaluation.evaluate import evaluated_indices, reference_plans
    from stabledrive.navsim.evaluate import evaluate_pdm_lite

    indices = evaluated_indices(mini_cache, mini_cache.split_indices("mini_val"))[:6]
    plans = reference_plans(mini_cache, indices, "gt")
    with pytest.raises(ValueError, match="8 steps"):
        evaluate_pdm_lite(mini_cache, indices, plans[:, :7], None, CFG)
    _, summary = evaluate_pdm_lite(mini_cache, indices, plans, None, CFG)
    assert summary["v1_lite"]["drivable_area_compliance"] == {"mean": None, "count": 0}
    assert summary["v1_lite"]["score"]["count"] == 0
    assert summary["v1_lite"]["no_at_fault_collision"]["count"] == 6
    assert summary["map_lite"]["scenes_without_lane_polygons"] == ["scene-0103"]


def test_samples_of_interleaved_scenes_keep_their_own_terms(mini_cache):
    # Samples are grouped by scene in one pass (issue #25): with two scenes' samples
    # interleaved, each sample must get the terms it gets when it is scored alone.
    from stabledrive.evaluation.evaluate import evaluated_indices, reference_plans
    from stabledrive.navsim.evaluate import evaluate_pdm_lite

    evaluated = evaluated_indices(mini_cache, mini_cache.split_indices("mini_val"))
    names = mini_cache.arrays["scene_name"][evaluated]
    first, second = evaluated[names == names[0]][:3], evaluated[names != names[0]][:3]
    mixed = np.stack([second, first], axis=1).reshape(-1)  # second[0], first[0], ...

    def terms(indices: np.ndarray) -> list[dict[str, float]]:
        per, _ = evaluate_pdm_lite(mini_cache, indices,
                                   reference_plans(mini_cache, indices, "constant-velocity"),
                                   None, CFG, show_progress=False)
        assert per.sample_tokens.tolist() == \
            mini_cache.arrays["sample_token"][indices].astype(str).tolist()
        return [{f"{g}.{n}": float(getattr(per, g)[n][k]) for g in ("plan_terms_lite",
                                                                   "expert_terms_lite")
                 for n in getattr(per, g)} for k in range(len(indices))]

    alone = [terms(np.asarray([i]))[0] for i in mixed]
    np.testing.assert_equal(terms(mixed), alone)
