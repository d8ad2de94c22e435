"""The vectorised pdm-lite scorer against its frozen predecessor
(tests/helpers/pdm_lite_reference.py).

Box pairs go through a bounding-circle filter and the separating-axis test instead of shapely,
the Savitzky-Golay filters are cached matrices instead of scipy calls, TTC v1 and v2 share one
pass, and the drivable area is queried part by part instead of through boolean unions: every
term of every sample must come out the same on the bundled data.
"""

from __future__ import annotations

import numpy as np
import pytest

from helpers.pdm_lite_reference import _even_odd_region, _savgol, evaluate_pdm_lite_reference
from stabledrive.data.maps import LanesJsonMapSource, chunk_polyline
from stabledrive.evaluation import evaluated_indices, reference_plans
from stabledrive.navsim.evaluate import evaluate_pdm_lite
from stabledrive.navsim.pdm_lite import comfort
from stabledrive.navsim.pdm_lite.map import _even_odd_parts
from stabledrive.navsim.pdm_lite.score import PDMLiteConfig


def _assert_same(new: dict[str, np.ndarray], old: dict[str, np.ndarray], what: str) -> None:
    assert new.keys() == old.keys()
    for name in new:
        np.testing.assert_allclose(new[name], old[name], rtol=0, atol=1e-9, equal_nan=True,
                                   err_msg=f"{what}.{name}")


@pytest.mark.slow
@pytest.mark.parametrize(("planner", "track"), [
    ("constant-velocity", False),  # the most collisions and TTC failures
    ("gt", True),
])
def test_vectorised_terms_equal_the_reference_on_the_bundled_data(mini_cache, dataroot, planner,
                                                                  track):
    indices = evaluated_indices(mini_cache, mini_cache.split_indices("mini_val"))
    plans = reference_plans(mini_cache, indices, planner)
    source = LanesJsonMapSource(dataroot / "maps")
    cfg = PDMLiteConfig(track=track)
    new, summary = evaluate_pdm_lite(mini_cache, indices, plans, source, cfg, show_progress=False)
    old, _ = evaluate_pdm_lite_reference(mini_cache, indices, plans, source, cfg)
    for group in ("plan_terms_lite", "expert_terms_lite", "v1_lite", "v2_lite"):
        _assert_same(getattr(new, group), getattr(old, group), group)
    terms = new.plan_terms_lite
    if planner == "constant-velocity":  # the comparison exercised the collision branches
        assert (terms["no_at_fault_collision"] < 1).sum() > 10
        assert (terms["time_to_collision_v1"] == 0).sum() > 10
        # v2 checks a prefix of v1's samples: never below v1, above it somewhere.
        assert (terms["time_to_collision_v2"] >= terms["time_to_collision_v1"]).all()
    assert summary["map_lite"]["scenes_without_lane_polygons"] == []


def test_savgol_matrices_equal_scipy_on_random_signals():
    rng = np.random.default_rng(0)
    for n, window, polynomial, derivative in [(41, None, 2, 0), (41, 8, 2, 0), (60, 15, 2, 1),
                                              (33, 5, 3, 2), (6, 8, 2, 0)]:
        values = rng.normal(size=(3, n))
        np.testing.assert_allclose(comfort._savgol(values, window, polynomial, derivative, 0.1),
                                   _savgol(values, window, polynomial, derivative, 0.1),
                                   rtol=0, atol=1e-9)


def test_even_odd_parts_equal_the_symmetric_difference_of_nested_rings():
    import shapely

    def square(half: float, x: float = 0.0) -> np.ndarray:
        return np.array([[x - half, -half], [x + half, -half], [x + half, half],
                         [x - half, half], [x - half, -half]])

    # Three nested squares (a road with a hole holding an island) and a disjoint one, cut into
    # pieces as the chunked road boundaries are.
    rings = [square(30), square(20), square(10), square(5, x=100)]
    pieces = tuple(chunk for ring in rings for chunk in chunk_polyline(ring, 7.0, 11))
    new = shapely.union_all(_even_odd_parts(pieces))
    old = _even_odd_region(pieces)
    assert old.area == pytest.approx(60**2 - 40**2 + 20**2 + 10**2, rel=1e-4)
    assert shapely.symmetric_difference(new, old).area < 1e-6
