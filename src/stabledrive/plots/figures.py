"""Figures of the reproduce job: cross-cycle drift, SMM history weights, the alpha sweep.

Every function writes one PNG (Agg backend, imported lazily) and returns its path.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Sequence

import numpy as np
from numpy.typing import NDArray

from stabledrive.geometry import relative_transform, transform_points
from stabledrive.outputs import write_figure

STAGE_NAMES = ("stationary", "accelerating", "cruising", "decelerating")
COMMAND_NAMES = ("right", "left", "straight")


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def plot_cross_cycle_drift(runs: dict[str, NDArray[np.float64]], lidar2global: NDArray,
                           gt_xy: NDArray[np.float64], center: int, path: Path,
                           title: str = "") -> Path:
    """Plans of cycles t-1, t, t+1 moved into frame t, one panel per variant.

    Args:
        runs: variant -> plans (N, T, 2) of consecutive samples of one scene [m].
        lidar2global: (N, 4, 4) poses of those samples.
        gt_xy: (N, T, 2) GT futures of those samples.
        center: the index t (1 <= t <= N-2).
    """
    plt = _pyplot()
    fig, axes = plt.subplots(1, len(runs), figsize=(5 * len(runs), 6), squeeze=False)
    colors = {-1: "tab:blue", 0: "tab:red", 1: "tab:green"}
    for ax, (name, plans) in zip(axes[0], runs.items()):
        gt = gt_xy[center]
        ax.plot(gt[:, 0], gt[:, 1], "k--", lw=2.0, label="GT (t)", zorder=5)
        for offset in (-1, 0, 1):
            i = center + offset
            moved = transform_points(relative_transform(lidar2global[center], lidar2global[i]),
                                     plans[i])
            ax.plot(moved[:, 0], moved[:, 1], "-o", ms=3, color=colors[offset],
                    label=f"plan of t{offset:+d}" if offset else "plan of t")
        ax.set_title(name)
        ax.set_xlabel("x right (m), frame of t")
        ax.set_aspect("equal", adjustable="datalim")
        ax.grid(alpha=0.3)
    axes[0][0].set_ylabel("y forward (m)")
    axes[0][0].legend(fontsize=8)
    fig.suptitle(title or "Cross-cycle drift: consecutive plans in one frame")
    fig.tight_layout()
    write_figure(fig, path, dpi=110)
    plt.close(fig)
    return path


def plot_history_weights(weights: NDArray[np.float32], commands: NDArray[np.int64],
                         stages: Sequence[str], labels: Sequence[str], path: Path) -> Path:
    """SMM history weights sigma(s^) of the six cached modes of the command branch.

    Args:
        weights: (S, Hm, C, K) history weights of S samples (most recent cycle last).
        commands: (S,) command index of each sample.
        stages: (S,) the sample's GT motion stage at its first future step (for the title).
        labels: (S,) sample tokens or short names.
    """
    plt = _pyplot()
    S = len(weights)
    fig, axes = plt.subplots(1, S, figsize=(3.4 * S, 3.2), squeeze=False, sharey=True)
    for ax, w, c, stage, label in zip(axes[0], weights, commands, stages, labels):
        values = w[-1, c]  # (K,) the most recent cycle's modes of this command branch
        ax.bar(np.arange(1, len(values) + 1), values, color="tab:purple")
        ax.set_ylim(0, 1)
        ax.set_xlabel("cached mode k")
        ax.set_title(f"{stage}\n{COMMAND_NAMES[c]} | {label[:8]}", fontsize=9)
        ax.grid(axis="y", alpha=0.3)
    axes[0][0].set_ylabel("sigma(s^) of cycle t-1")
    fig.suptitle("SMM history weights per cached mode")
    fig.tight_layout()
    write_figure(fig, path, dpi=110)
    plt.close(fig)
    return path


def plot_alpha_sweep(alphas: Sequence[float], summaries: Sequence[dict[str, Any]],
                     deployed_alpha: float, path: Path) -> Path:
    """Paper-style six-horizon averages of L2, collision and TPC against the merge alpha."""
    plt = _pyplot()
    metrics = (("l2_m", "L2 avg (m)", 1.0), ("collision_rate", "Col. avg (%)", 100.0),
               ("tpc_momad_m", "TPC avg (m)", 1.0), ("tpc_aligned_m", "TPC aligned avg (m)", 1.0))
    fig, axes = plt.subplots(1, len(metrics), figsize=(4.2 * len(metrics), 3.4))
    for ax, (key, label, scale) in zip(axes, metrics):
        values = [scale * s["reporting"]["paper_per_horizon"][key]["avg"] for s in summaries]
        ax.plot(alphas, values, "-o")
        ax.axvline(deployed_alpha, color="gray", ls=":", label=f"deployed alpha={deployed_alpha}")
        ax.set_xlabel("alpha (0 = T0 SMM-only, 1 = T1-off)")
        ax.set_title(label)
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=8)
    fig.suptitle("Alpha sweep (analysis only; the deployed alpha is fixed before evaluation)")
    fig.tight_layout()
    write_figure(fig, path, dpi=110)
    plt.close(fig)
    return path
