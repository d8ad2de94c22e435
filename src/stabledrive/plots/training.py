"""Training dynamics of the two endpoint branches (the paper's Fig. 6), from their step logs.

Panel (a): the shared base objective L_base of the SMM-only branch (T0) and of the MSTS branch
(T1, where it is evaluated on the refined plan). Panel (b): the unweighted MSTS auxiliary losses
L_phase, L_far and L_long. Faint lines are the logged (rank-averaged) per-step values, bold lines
a bias-corrected exponential moving average, so early steps are not pulled towards zero.
"""

from __future__ import annotations

from pathlib import Path
from typing import Mapping

import numpy as np
from numpy.typing import NDArray

from stabledrive.outputs import write_figure
from stabledrive.training.step_log import read_log

__all__ = ["AUXILIARY_TERMS", "ema", "plot_training_dynamics"]

#: The MSTS auxiliary columns of ``train_log.csv`` drawn in panel (b), with their labels.
AUXILIARY_TERMS = {"phase": "L_phase", "far": "L_far", "long": "L_long"}

Log = Mapping[str, NDArray[np.float64]]


def ema(values: NDArray[np.float64], span: float) -> NDArray[np.float64]:
    """Bias-corrected exponential moving average with decay 1 - 2 / (span + 1).

    Args:
        values: (S,) per-step values.
        span: the usual EMA span in steps (>= 1).

    Returns:
        (S,) float64; entry t is the weighted mean of values[: t + 1] with weights decay^age.
    """
    if span < 1:
        raise ValueError(f"ema: span must be >= 1, got {span}")
    decay = 1.0 - 2.0 / (span + 1.0)
    out = np.empty(len(values), dtype=np.float64)
    total = weight = 0.0
    for i, value in enumerate(np.asarray(values, dtype=np.float64)):
        total = decay * total + value
        weight = decay * weight + 1.0
        out[i] = total / weight
    return out


def _as_log(log: Path | str | Log, name: str, columns: tuple[str, ...]) -> Log:
    values = read_log(log) if isinstance(log, (str, Path)) else log
    missing = [c for c in ("step", *columns) if c not in values]
    if missing:
        raise ValueError(f"{name}: the training log has no columns {missing} "
                         f"(found {sorted(values)})")
    return values


def plot_training_dynamics(smm_log: Path | str | Log, msts_log: Path | str | Log, path: Path,
                           span: float | None = None, title: str = "") -> Path:
    """Write the two-panel training-dynamics figure as a PNG.

    Args:
        smm_log: ``train_log.csv`` of the SMM-only branch (or its `read_log` columns).
        msts_log: ``train_log.csv`` of the MSTS branch.
        path: the PNG to write.
        span: EMA span in steps; by default 1/20 of the longer run (at least 5).
        title: figure title.

    Returns:
        ``path``.
    """
    smm = _as_log(smm_log, "smm_log", ("base",))
    msts = _as_log(msts_log, "msts_log", ("base", *AUXILIARY_TERMS))
    if span is None:
        span = max(5.0, max(len(smm["step"]), len(msts["step"])) / 20)

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (left, right) = plt.subplots(1, 2, figsize=(11, 4))
    for log, label, color in ((smm, "SMM-only (T0)", "tab:blue"),
                              (msts, "SMM + MSTS (T1)", "tab:red")):
        left.plot(log["step"], log["base"], color=color, alpha=0.25, lw=0.8)
        left.plot(log["step"], ema(log["base"], span), color=color, lw=2, label=label)
    left.set_title("(a) base objective L_base")
    colors = {"phase": "tab:purple", "far": "tab:orange", "long": "tab:green"}
    for column, label in AUXILIARY_TERMS.items():
        right.plot(msts["step"], msts[column], color=colors[column], alpha=0.25, lw=0.8)
        right.plot(msts["step"], ema(msts[column], span), color=colors[column], lw=2,
                   label=label)
    right.set_title("(b) MSTS auxiliary losses (unweighted)")
    for ax in (left, right):
        ax.set_xlabel("optimiser step")
        ax.set_ylabel("loss")
        ax.grid(alpha=0.3)
        ax.legend()
    fig.suptitle(title or "Training dynamics under a matched optimisation budget")
    fig.tight_layout()
    path = Path(path)
    write_figure(fig, path, dpi=110)
    plt.close(fig)
    return path
