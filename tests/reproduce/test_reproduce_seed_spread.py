"""The seed-spread table: spreads over seeds, and a difference counts only where the seed range
and the bootstrap interval both exclude 0."""

from __future__ import annotations

import pytest

from stabledrive.reproduce.plan import LABELS
from stabledrive.reproduce.seed_spread import SEED_VARIANTS, seed_spread, seed_spread_markdown


def summary(l2: float, collision: float, tpc: float) -> dict:
    return {"reporting": {"paper_per_horizon": {"l2_m": {"avg": l2},
                                                "collision_rate": {"avg": collision},
                                                "tpc_momad_m": {"avg": tpc}}}}


def seeds_of(offsets: dict[str, tuple[float, float, float]]) -> dict[int, dict[str, dict]]:
    """Three seeds; variant v at seed s has L2 2 + offset + 0.1 s (and likewise the others)."""
    return {seed: {name: summary(2.0 + l2 + 0.1 * seed, 0.01 + col, 1.0 + tpc + 0.1 * seed)
                   for name, (l2, col, tpc) in offsets.items()} for seed in (0, 1, 2)}


def interval(variant: str, reference: str, excludes: bool) -> dict:
    block = {"estimate": 0.0, "low": 0.0, "high": 0.0, "excludes_zero": excludes}
    return {"variant": variant, "reference": reference,
            **{m: block for m in ("l2_m", "collision_rate", "tpc_momad_m")}}


def test_spread_per_variant_and_differences_count_only_where_both_exclude_zero() -> None:
    offsets = {name: (0.0, 0.0, 0.0) for name in SEED_VARIANTS}
    offsets["stabledrive"] = (-0.5, 0.0, 0.0)  # better than MomAD† at every seed
    summaries = seeds_of(offsets)
    summaries[2]["t1_off"] = summary(2.0 + 0.3 + 0.2, 0.01, 1.2)  # +0.3 at one seed only
    bootstrap = [interval("stabledrive", "momad", True), interval("t1_off", "momad", True),
                 interval("no_memory", "momad", False)]
    spread = seed_spread(summaries, bootstrap)
    assert spread["seeds"] == [0, 1, 2]
    l2 = spread["variants"]["momad"]["l2_m"]
    assert (l2["mean"], l2["min"], l2["max"]) == pytest.approx((2.1, 2.0, 2.2))
    assert l2["std"] == pytest.approx(0.1)
    assert spread["variants"]["momad"]["collision_rate"]["mean"] == pytest.approx(1.0)  # in %
    rows = {(r["variant"], r["reference"]): r for r in spread["differences"]}
    assert ("momad", "momad") not in rows and ("t0", "t0") not in rows
    better = rows[("stabledrive", "momad")]["l2_m"]
    assert better["mean"] == pytest.approx(-0.5)
    assert better["seeds_exclude_zero"] and better["bootstrap_excludes_zero"] and better["counts"]
    once = rows[("t1_off", "momad")]["l2_m"]  # the bootstrap excludes 0, the seeds do not
    assert (once["min"], once["max"]) == pytest.approx((0.0, 0.3))
    assert once["bootstrap_excludes_zero"] and not once["seeds_exclude_zero"]
    assert not once["counts"]
    assert not rows[("no_memory", "momad")]["l2_m"]["counts"]
    text = seed_spread_markdown(spread, LABELS, "mini_val")
    assert "3 training seeds (0, 1, 2" in text
    assert "-0.500 ± 0.000 [-0.500, -0.500] *" in text
    assert "0.100 ± 0.173 [0.000, 0.300] b" in text
