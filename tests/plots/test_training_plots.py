"""The training-dynamics figure and its moving average."""

from __future__ import annotations

import numpy as np
import pytest

from stabledrive.plots.training import ema, plot_training_dynamics


def test_ema_is_bias_corrected() -> None:
    values = np.array([4.0, 2.0, 6.0, 1.0])
    decay = 1 - 2 / (3 + 1)
    expected = [sum(decay ** (t - i) * values[i] for i in range(t + 1))
                / sum(decay ** (t - i) for i in range(t + 1)) for t in range(4)]
    assert np.allclose(ema(values, span=3), expected)
    assert ema(values, span=3)[0] == 4.0
    assert np.allclose(ema(np.full(50, 2.5), span=10), 2.5)


def test_plot_writes_a_png_and_names_missing_columns(tmp_path) -> None:
    steps = np.arange(1, 41, dtype=float)
    smm = {"step": steps, "base": 1 / steps}
    msts = {"step": steps, "base": 1.1 / steps, "phase": np.full(40, 1.2), "far": 2 / steps,
            "long": 0.5 / steps}
    path = plot_training_dynamics(smm, msts, tmp_path / "fig" / "dynamics.png")
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    with pytest.raises(ValueError, match="'far'"):
        plot_training_dynamics(smm, {k: v for k, v in msts.items() if k != "far"},
                               tmp_path / "x.png")
