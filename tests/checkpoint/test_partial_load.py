"""Loading a 3 s SparseDrive head into the 6 s head: what fits is loaded, the rest listed."""

from __future__ import annotations

from dataclasses import replace

import torch

from stabledrive.checkpoint.partial_load import load_matching
from stabledrive.config.sparsedrive_motion import REDUCED_MOTION
from stabledrive.models.sparsedrive.motion_planning_head import MotionPlanningHead

PLAN_LAST = "layers.21.plan_reg_branch.4"


def test_a_3s_state_fills_the_6s_head_except_the_plan_regression() -> None:
    torch.manual_seed(0)
    three = MotionPlanningHead(REDUCED_MOTION).state_dict()
    three = {k: v + 1.0 if v.is_floating_point() else v for k, v in three.items()}  # not init
    three["not.in.the.model"] = torch.zeros(1)
    six = MotionPlanningHead(replace(REDUCED_MOTION, ego_steps=12))
    fresh = {k: v.clone() for k, v in six.state_dict().items()}
    report = load_matching(six, three)
    assert report.reinitialised == ((f"{PLAN_LAST}.bias", (12,), (24,)),
                                    (f"{PLAN_LAST}.weight", (12, 32), (24, 32)))
    assert report.missing == () and report.unexpected == ("not.in.the.model",)
    assert len(report.loaded) == len(fresh) - 2
    after = six.state_dict()
    for name in fresh:
        expected = fresh[name] if name.startswith(PLAN_LAST) else three[name]
        assert torch.equal(after[name], expected), name
    assert "re-initialised 2 (layers.21.plan_reg_branch.4.bias [12] -> [24]" in report.summary()
    # Back the other way: the 6 s state into a 3 s head, and a missing tensor is listed.
    back = MotionPlanningHead(REDUCED_MOTION)
    partial = {k: v for k, v in after.items() if k != "fc_after.weight"}
    report = load_matching(back, partial)
    assert [name for name, _, _ in report.reinitialised] == [f"{PLAN_LAST}.bias",
                                                             f"{PLAN_LAST}.weight"]
    assert report.missing == ("fc_after.weight",)
