"""Train-only code cannot leak into inference: ``stabledrive.models`` never imports training."""

from __future__ import annotations

import subprocess
import sys
import textwrap


def test_models_do_not_import_training() -> None:
    script = textwrap.dedent("""
        import sys
        import torch
        import stabledrive.models as models
        from stabledrive.config import MemoryKind, ModelConfig
        cfg = ModelConfig(d_model=16, num_heads=2, num_blocks=1, memory=MemoryKind.SMM)
        anchors = torch.zeros(3, 6, 12, 2) + torch.arange(6.0)[None, :, None, None]
        planner = models.Planner(cfg, anchors)
        planner.initial_memory(2)
        leaked = sorted(m for m in sys.modules if m.startswith("stabledrive.training"))
        assert "stabledrive.models.planner" in sys.modules
        print(",".join(leaked) or "clean")
    """)
    result = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True,
                            timeout=120, check=False)
    assert result.returncode == 0, result.stderr
    assert result.stdout.strip() == "clean", result.stdout


def test_perception_does_not_import_the_planner() -> None:
    """``stabledrive.models`` resolves its names lazily: the camera front end alone loads no
    planner, runner or memory module."""
    script = textwrap.dedent("""
        import sys
        import stabledrive.models.perception.detector
        import stabledrive.models.perception.map_head
        loaded = sorted(m for m in sys.modules if m in (
            "stabledrive.models.planner", "stabledrive.models.runner",
            "stabledrive.models.memory", "stabledrive.models.ssm"))
        print(",".join(loaded) or "clean")
        from stabledrive.models import Planner, run_sequential
        assert Planner.__module__ == "stabledrive.models.planner"
        assert run_sequential.__module__ == "stabledrive.models.runner"
    """)
    result = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True,
                            timeout=120, check=False)
    assert result.returncode == 0, result.stderr
    assert result.stdout.strip() == "clean", result.stdout
