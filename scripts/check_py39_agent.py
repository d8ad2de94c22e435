"""The NAVSIM agent on NAVSIM's own environment (Python 3.9, torch 2.0.1), across versions.

Run by ``scripts/check_py39_agent.sh``, in two interpreters:

* ``write DIR`` (the main environment, Python >= 3.10 and its torch): a small planner's
  checkpoint written by :func:`stabledrive.checkpoint.save_checkpoint`, and the trajectory
  the NAVSIM agent computes from it on the tests' NAVSIM stand-in (v1.1 and v2.2 APIs);
* ``check DIR`` (the Python 3.9 / torch 2.0.1 environment): the agent is built from that
  checkpoint (read with ``torch.load(weights_only=True)``), computes the trajectory on the same
  stand-in scene, and must give the same poses.

The stand-in and the scene are the ones of ``tests/navsim/test_navsim.py``.
"""

from __future__ import annotations

import json
import sys
import types
from pathlib import Path

import numpy as np
import pytest
import torch

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "tests" / "navsim"))

import test_navsim as stand_in  # noqa: E402 - the tests' NAVSIM stand-in

from stabledrive.checkpoint import save_checkpoint  # noqa: E402
from stabledrive.config import MINI_CPU  # noqa: E402
from stabledrive.integrations import navsim as nv  # noqa: E402

VERSIONS = ("v1.1", "v2.2")


def _scene_and_input():
    """The tests' scene: four history frames, then ten future frames that must not be read."""
    ns = types.SimpleNamespace
    frames = stand_in._frames()
    lane = ns(baseline_path=ns(discrete_path=[ns(x=x, y=50.0) for x in range(50, 250)]))
    history = [ns(token=f.token, timestamp=f.timestamp_us,
                  ego_status=ns(ego_pose=f.global_ego_pose),
                  annotations=ns(boxes=f.boxes, track_tokens=list(f.track_tokens),
                                 names=list(f.names))) for f in frames]
    scene = ns(
        scene_metadata=ns(num_history_frames=4, num_future_frames=10, scene_token="scene"),
        map_api=ns(get_proximal_map_objects=lambda point, radius, layers: {"lane": [lane]}),
        frames=history + [stand_in._FutureFrame(4 + k) for k in range(10)])
    agent_input = ns(ego_statuses=[ns(driving_command=np.array([0, 1, 0, 0]))] * 4)
    return scene, agent_input


def trajectory(checkpoint: Path, version: str) -> np.ndarray:
    """(8, 3) poses the agent built from ``checkpoint`` computes under NAVSIM ``version``."""
    with pytest.MonkeyPatch.context() as monkeypatch:
        api = stand_in._fake_devkit(monkeypatch, version)
        nv._agent_class.cache_clear()
        agent = nv.StableDriveAgent(str(checkpoint))
        assert isinstance(agent, api["AbstractAgent"])
        agent.initialize()
        scene, agent_input = _scene_and_input()
        result = agent.compute_trajectory(agent_input, scene)
        assert isinstance(result, api["Trajectory"])
        nv._agent_class.cache_clear()
        return np.asarray(result.poses)


def versions() -> dict[str, str]:
    return {"python": sys.version.split()[0], "torch": torch.__version__,
            "numpy": np.__version__}


def main() -> int:
    mode, out = sys.argv[1], Path(sys.argv[2])
    checkpoint = out / "tiny_planner.pt"
    if mode == "write":
        planner = stand_in._tiny_planner()
        save_checkpoint(checkpoint, {"stage": "smm", "step": 0, "config": MINI_CPU.to_dict(),
                                     "planner": planner.state_dict()})
        poses = {v: trajectory(checkpoint, v).tolist() for v in VERSIONS}
        (out / "expected.json").write_text(json.dumps({"writer": versions(), "poses": poses}))
        print(f"wrote {checkpoint} with {versions()}")
        return 0
    expected = json.loads((out / "expected.json").read_text())
    for version in VERSIONS:
        poses = trajectory(checkpoint, version)
        assert poses.shape == (8, 3) and poses.dtype == np.float32, (poses.shape, poses.dtype)
        np.testing.assert_allclose(poses, expected["poses"][version], rtol=0, atol=1e-5)
    print(f"ok: a checkpoint written with {expected['writer']} loads (weights_only=True) and "
          f"gives the same NAVSIM {' and '.join(VERSIONS)} trajectories with {versions()}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
