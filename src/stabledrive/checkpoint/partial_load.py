"""Load what fits: every tensor whose name and shape match, the rest listed (issue #24 item 2).

A 3 s SparseDrive Stage-2 state loaded into the 6 s model (12 plan steps) fits everywhere but
the plan regression's last layer (12 -> 24 outputs); MomAD starts its 6 s model from that same
checkpoint the same way (mmcv's non-strict load skips mis-shaped tensors). Tensors that are not
loaded keep the values the model was built with, so pass a freshly initialised model.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

import torch
from torch import Tensor, nn

__all__ = ["LoadReport", "load_matching"]


@dataclass(frozen=True)
class LoadReport:
    """What ``load_matching`` did, names sorted.

    Attributes:
        loaded: names copied from the state.
        reinitialised: (name, shape in the state, shape in the model) of each tensor present in
            both with different shapes; the model keeps its own initial values.
        missing: model tensors the state lacks (also kept as initialised).
        unexpected: state tensors the model does not have (ignored).
    """

    loaded: tuple[str, ...]
    reinitialised: tuple[tuple[str, tuple[int, ...], tuple[int, ...]], ...]
    missing: tuple[str, ...]
    unexpected: tuple[str, ...]

    def summary(self) -> str:
        """One line: the counts, and each re-initialised tensor with both shapes."""
        changed = ", ".join(f"{name} {list(old)} -> {list(new)}"
                            for name, old, new in self.reinitialised)
        return (f"loaded {len(self.loaded)}, re-initialised {len(self.reinitialised)}"
                f"{' (' + changed + ')' if changed else ''}, missing {len(self.missing)}, "
                f"unexpected {len(self.unexpected)}")


def load_matching(model: nn.Module, state: Mapping[str, Tensor]) -> LoadReport:
    """Copy into ``model`` every tensor of ``state`` whose name and shape match (in place).

    Args:
        model: the target, freshly initialised; its parameters and buffers by state-dict name.
        state: name -> tensor, names as ``model.state_dict()`` spells them (strip any prefix
            such as ``head.motion_plan_head.`` first).
    """
    own = model.state_dict()
    fitting: dict[str, Tensor] = {}
    reinitialised = []
    for name, value in state.items():
        if name not in own:
            continue
        if tuple(value.shape) == tuple(own[name].shape):
            fitting[name] = value
        else:
            reinitialised.append((name, tuple(value.shape), tuple(own[name].shape)))
    with torch.no_grad():
        model.load_state_dict(fitting, strict=False)
    return LoadReport(
        loaded=tuple(sorted(fitting)), reinitialised=tuple(sorted(reinitialised)),
        missing=tuple(sorted(set(own) - set(state))),
        unexpected=tuple(sorted(set(state) - set(own))))
