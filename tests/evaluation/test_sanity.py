"""The frame and plausibility check on predictions: wrong frames refused, honest plans scored."""

from __future__ import annotations

import contextlib
import io
import json
from pathlib import Path

import numpy as np
import pytest

from stabledrive.cli import main
from stabledrive.evaluation.evaluate import evaluated_indices, reference_plans
from stabledrive.evaluation.sanity import FRAME_MISTAKES, ImplausiblePlansError, check_plans


def _cli(*args: str) -> tuple[int, str]:
    err = io.StringIO()
    with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(err):
        code = main(list(args))
    return code, err.getvalue()


@pytest.fixture(scope="module")
def val(mini_cache):
    """mini_val's evaluated samples at 6 s: indices, GT (N, 12, 2), mask, tokens."""
    idx = evaluated_indices(mini_cache, mini_cache.split_indices("mini_val"))
    a = mini_cache.arrays
    return (idx, a["ego_future_xy"][idx], a["ego_future_mask"][idx],
            a["sample_token"][idx].astype(str))


def _noisy(plans: np.ndarray, sigma_m: float = 0.5, seed: int = 0) -> np.ndarray:
    return plans + np.random.default_rng(seed).normal(0.0, sigma_m, plans.shape).cumsum(axis=1)


def test_honest_plans_pass(mini_cache, val):
    idx, gt, mask, tokens = val
    cv = reference_plans(mini_cache, idx, "constant-velocity")
    for name, plans in {"gt": gt, "gt+noise": _noisy(gt), "constant-velocity": cv,
                        "cv+noise": _noisy(cv, 2.0), "stationary": 0 * gt,
                        "random walk": _noisy(0 * gt, 5.0)}.items():
        check_plans(plans, gt, mask, tokens, name)  # no error


@pytest.mark.parametrize("mistake", list(FRAME_MISTAKES))
def test_every_frame_mistake_of_the_gt_is_refused(val, mistake):
    _, gt, mask, tokens = val
    plans = _noisy(gt @ FRAME_MISTAKES[mistake].T, 0.2)
    with pytest.raises(ImplausiblePlansError, match="--no-sanity") as error:
        check_plans(plans, gt, mask, tokens, "p.npz")
    assert str(error.value).startswith("p.npz: ") and "\n" not in str(error.value)


def test_swapped_constant_velocity_is_named_as_swapped(mini_cache, val):
    idx, gt, mask, tokens = val
    swapped = reference_plans(mini_cache, idx, "constant-velocity")[..., ::-1]
    with pytest.raises(ImplausiblePlansError, match="look like the GT x and y swapped"):
        check_plans(swapped, gt, mask, tokens, "p.npz")


def test_global_and_huge_values_are_refused_with_their_cause(val):
    _, gt, mask, tokens = val
    with pytest.raises(ImplausiblePlansError, match="global coordinates"):
        check_plans(gt + np.array([601.3, 1643.9]), gt, mask, tokens, "p.npz")
    huge = gt.copy()
    huge[4, 7] = 1e30
    with pytest.raises(ImplausiblePlansError, match=r"1 of 57 plans are implausible.*beyond "
                                                    r"200 m in 6 s \(up to 1e\+30 m\)"):
        check_plans(huge, gt, mask, tokens, "p.npz")
    # 3 s: the limit scales with the horizon (100 m).
    far = gt[:, :6] * 30.0  # steps of 50+ m: not a global offset
    with pytest.raises(ImplausiblePlansError, match="beyond 100 m in 3 s"):
        check_plans(far, gt[:, :6], mask[:, :6], tokens, "p.npz")


def test_cli_refuses_in_one_line_and_scores_with_no_sanity(mini_cache, mini_cache_dir, val,
                                                            tmp_path):
    idx, gt, _, tokens = val
    cases = {"swapped": (gt[..., ::-1], "x and y swapped"),
             "global": (gt + np.array([601.3, 1643.9]), "global coordinates"),
             "huge": (np.where(np.arange(len(gt))[:, None, None] == 0, 1e30, gt), "1e+30")}
    for name, (plans, cause) in cases.items():
        path = tmp_path / f"{name}.npz"
        np.savez(path, sample_tokens=tokens, plans=plans)
        out = tmp_path / name
        code, err = _cli("eval", "--cache", str(mini_cache_dir), "--predictions", str(path),
                         "--out", str(out))
        assert code == 2 and cause in err and "--no-sanity" in err, err
        assert len(err.strip().splitlines()) == 1 and not (out / "metrics.json").exists()
    path = tmp_path / "swapped.npz"
    code, err = _cli("eval", "--cache", str(mini_cache_dir), "--predictions", str(path),
                     "--no-sanity", "--out", str(tmp_path / "anyway"))
    assert code == 0, err
    metrics = json.loads((tmp_path / "anyway" / "metrics.json").read_text())
    assert metrics["sanity_check"] == "skipped (--no-sanity)"
    assert metrics["reporting"]["paper_per_horizon"]["l2_m"]["avg"] > 5.0  # the wrong answer
    good = tmp_path / "good.npz"
    np.savez(good, sample_tokens=tokens, plans=_noisy(gt))
    code, err = _cli("eval", "--cache", str(mini_cache_dir), "--predictions", str(good),
                     "--out", str(tmp_path / "good"))
    assert code == 0, err
    assert json.loads(Path(tmp_path / "good" / "metrics.json").read_text())[
        "sanity_check"] == "passed"


def _heading_cv(gt: np.ndarray) -> np.ndarray:
    """Constant velocity along the GT's first step (a plan with the right initial heading,
    straight on): (N, T, 2). The reference ``constant-velocity`` planner's lateral offset is a
    few centimetres (the past step's), so its x-mirror is the same plan; this one leaves the
    ego as the GT does."""
    return gt[:, :1] * np.arange(1, gt.shape[1] + 1)[None, :, None]


@pytest.mark.parametrize("horizon", [12, 6])
def test_mirrored_straight_plans_are_refused(mini_cache, horizon):
    idx = evaluated_indices(mini_cache, mini_cache.split_indices("all"), horizon)
    a = mini_cache.arrays
    gt, mask = a["ego_future_xy"][idx, :horizon], a["ego_future_mask"][idx, :horizon]
    tokens = a["sample_token"][idx].astype(str)
    straight = _heading_cv(gt)
    check_plans(straight, gt, mask, tokens, "straight")  # no error: the right side
    for mirror, cause in (([-1.0, 1.0], "x mirrored"), ([1.0, -1.0], "y mirrored")):
        with pytest.raises(ImplausiblePlansError, match=cause) as error:
            check_plans(straight * mirror, gt, mask, tokens, "p.npz")
        assert "--no-sanity" in str(error.value) and "\n" not in str(error.value)
    # The sign test alone (the distance test cannot tell a straight plan's mirror): nearly all
    # samples that turn by more than 0.2 m in 1 s go the other way.
    from stabledrive.evaluation.sanity import mirrored_sign

    found = mirrored_sign(straight * [-1.0, 1.0], gt, mask)
    assert found is not None
    name, opposite, able = found
    assert name.startswith("x mirrored") and opposite >= 0.9 * able and able >= 10
    assert mirrored_sign(straight, gt, mask) is None
    # A lateral bias is no mirror: it disagrees with the GT's turns to one side only.
    drift = np.arange(1, horizon + 1)[None, :, None] * np.array([1.0, 0.0])
    for bias_m in (0.5, -0.5):
        assert mirrored_sign(straight + bias_m * drift, gt, mask) is None


def test_a_split_that_turns_one_way_cannot_tell_a_mirror_from_a_bias(mini_cache, val):
    """mini_val's GT goes right in the first second wherever it goes clearly sideways: a
    mirrored straight plan there is a planner biased to the left as far as signs tell."""
    from stabledrive.evaluation.sanity import mirrored_sign

    _, gt, mask, _ = val
    assert (gt[mask[:, 1], 1, 0] > -0.2).all()
    assert mirrored_sign(_heading_cv(gt) * [-1.0, 1.0], gt, mask) is None


@pytest.mark.parametrize("seed", range(5))
def test_noisy_honest_plans_pass_the_sign_test(mini_cache, seed):
    """GT + noise, constant velocity + noise and random walks (signs at chance) all pass."""
    for split in ("mini_val", "mini_train"):
        idx = evaluated_indices(mini_cache, mini_cache.split_indices(split))
        a = mini_cache.arrays
        gt, mask = a["ego_future_xy"][idx], a["ego_future_mask"][idx]
        tokens = a["sample_token"][idx].astype(str)
        cv = reference_plans(mini_cache, idx, "constant-velocity")
        for name, plans in {"gt+noise": _noisy(gt, 0.5, seed), "cv+noise": _noisy(cv, 2.0, seed),
                            "random walk": _noisy(0 * gt, 5.0, seed),
                            "straight+noise": _noisy(_heading_cv(gt), 0.3, seed)}.items():
            check_plans(plans, gt, mask, tokens, name)  # no error


def test_a_checkpoints_implausible_plans_are_a_warning(mini_cache_dir, tmp_path, monkeypatch):
    """Plans a checkpoint's own run produced are scored (the runner writes the lidar frame);
    implausible ones only earn a warning line naming the checkpoint."""
    pytest.importorskip("torchvision")  # the checkpoint helpers build camera planners too
    from helpers.camera_checkpoints import save_oracle_checkpoint
    from stabledrive.evaluation import inference

    path = save_oracle_checkpoint(tmp_path / "base.pt")
    real = inference.plans_of_run
    monkeypatch.setattr(inference, "plans_of_run", lambda run, idx: real(run, idx) + 1e4)
    code, err = _cli("eval", "--cache", str(mini_cache_dir), "--checkpoint", str(path),
                     "--out", str(tmp_path / "eval"), "--no-progress")
    assert code == 0, err
    assert err.startswith(f"eval: warning: plans of {path}: ") and "implausible" in err
    assert "scored anyway" in err and (tmp_path / "eval" / "metrics.json").is_file()
