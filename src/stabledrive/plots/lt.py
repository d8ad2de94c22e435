"""A target's GT velocity/acceleration profile with its detected LT events, to check by eye.

matplotlib is imported inside the function, and through its object API with the Agg canvas, so
importing this module costs nothing and never switches a caller's pyplot backend.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from stabledrive.config import LTConfig
from stabledrive.data.lt import MotionState, TargetResult
from stabledrive.outputs import write_figure

#: Background colour per motion state.
STATE_COLOURS = {MotionState.STATIONARY: "#bdbdbd", MotionState.ACCELERATING: "#a1d99b",
                 MotionState.CRUISING: "#deebf7", MotionState.DECELERATING: "#fcae91"}


def plot_target_profile(target: TargetResult, path: str | Path,
                        cfg: LTConfig = LTConfig()) -> Path:
    """Save a two-panel PNG: forward velocity and acceleration over steps 0 ... T.

    Each step is shaded by its motion state (white: unknown), the thresholds are dashed lines,
    and every event onset is a vertical line labelled with its type. The title names the
    sample, scene and outcome (scored or the exclusion reason).

    Args:
        target: a complete-future target from ``curate``.
        path: PNG file to write (parent folders are created).
        cfg: the thresholds used for the curation.

    Returns:
        the written path.
    """
    if target.kinematics is None:
        raise ValueError(f"sample {target.sample_token}: no complete future, nothing to plot")
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure
    from matplotlib.patches import Patch

    kin = target.kinematics
    dt = cfg.step_s
    t = kin.times_s
    figure = Figure(figsize=(8, 5.5), constrained_layout=True)
    FigureCanvasAgg(figure)
    velocity_axes, acceleration_axes = figure.subplots(2, 1, sharex=True)
    for axes in (velocity_axes, acceleration_axes):
        for h, (state, known) in enumerate(zip(kin.states.tolist(), kin.state_mask.tolist())):
            if known:
                axes.axvspan(t[h] - dt / 2, t[h] + dt / 2, color=STATE_COLOURS[MotionState(state)],
                             alpha=0.6, linewidth=0)
        for event in target.events:
            axes.axvline(event.onset_s, color="black", linewidth=1.0, linestyle=":")
        axes.axvline(0.0, color="tab:gray", linewidth=1.5)  # the present
        axes.grid(alpha=0.3)

    v_known, a_known = kin.velocity_mask, kin.acceleration_mask
    velocity_axes.plot(t[v_known], kin.velocity_mps[v_known], "o-", color="tab:blue")
    for sign in (1, -1):
        velocity_axes.axhline(sign * cfg.stationary_speed_mps, color="tab:blue",
                              linestyle="--", linewidth=0.8)
        acceleration_axes.axhline(sign * cfg.accel_threshold_mps2, color="tab:red",
                                  linestyle="--", linewidth=0.8)
    acceleration_axes.plot(t[a_known], kin.acceleration_mps2[a_known], "o-", color="tab:red")
    velocity_axes.set_ylabel("forward velocity [m/s]")
    acceleration_axes.set_ylabel("forward acceleration [m/s²]")
    acceleration_axes.set_xlabel("time from the present [s] (step h x 0.5 s)")
    acceleration_axes.set_xticks(t)
    acceleration_axes.set_xlim(t[0] - dt / 2, t[-1] + dt / 2)

    top = velocity_axes.get_ylim()[1]
    for rank, event in enumerate(target.events):
        velocity_axes.annotate(event.type.value.replace("sustained_", "sust. "),
                               (event.onset_s, top), xytext=(2, -10 - 9 * (rank % 4)),
                               textcoords="offset points", fontsize=7, rotation=0)
    velocity_axes.legend(handles=[Patch(color=c, alpha=0.6, label=s.name.lower())
                                  for s, c in STATE_COLOURS.items()],
                         loc="lower right", fontsize=7, ncol=4)
    outcome = "scored" if target.reason is None else target.reason.value
    end_x, end_y = (float(v) for v in np.asarray(target.end_xy))
    figure.suptitle(f"{target.scene} #{target.index_in_scene} ({target.sample_token[:8]}): "
                    f"{outcome}\nheading change {target.heading_change_deg:+.1f} deg, end "
                    f"x {end_x:+.2f} m, y {end_y:.1f} m, states {kin.state_string()}",
                    fontsize=9)
    path = Path(path)
    write_figure(figure, path, dpi=110)
    return path
