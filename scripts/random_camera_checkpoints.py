"""Random-weight camera planner checkpoints of a preset, for `stabledrive cost` (FLOPs and
latency do not depend on the weights).

    python scripts/random_camera_checkpoints.py camera-smoke nuscenes-full-camera --out ckpt/

writes ckpt/<preset>_t0.pt (stage smm) and ckpt/<preset>_t1.pt (stage msts, with a scaffold:
measure it with ``:on`` for T1-on). The instance-bank anchors are k-means of random boxes, the map
anchors the deterministic default grid, the plan anchors straight lines.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import torch

from stabledrive.checkpoint import Stage, save_checkpoint
from stabledrive.config import get_preset, with_overrides
from stabledrive.models.camera_planner import CameraPlanner
from stabledrive.models.perception.instance_bank import kmeans_anchors
from stabledrive.models.perception.map_head import default_map_anchors
from stabledrive.training.scaffold import MotionStageScaffold


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("presets", nargs="+", help="config presets, e.g. camera-smoke")
    parser.add_argument("--out", type=Path, required=True, help="output directory")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    for preset in args.presets:
        cfg = with_overrides(get_preset(preset), ["model.perception=camera",
                                                  "perception.backbone_weights=none"])
        torch.manual_seed(args.seed)
        p, m = cfg.perception, cfg.model
        n = p.detector.num_anchors
        boxes = torch.cat([torch.randn(4 * n, 3) * 10, torch.zeros(4 * n, 3),
                           torch.zeros(4 * n, 1), torch.ones(4 * n, 1), torch.zeros(4 * n, 2)],
                          dim=1)
        steps = torch.arange(1, m.horizon_steps + 1).float()[:, None] * torch.tensor([0.0, 2.0])
        planner = CameraPlanner(
            m, p, steps.expand(m.num_commands, m.num_modes, -1, -1).clone(),
            kmeans_anchors(boxes, n, args.seed),
            default_map_anchors(p.map.num_instances, p.map.num_points, p.map.roi_m),
            max_gap_s=cfg.data.max_continuity_gap_s, load_backbone_weights=False)
        common = {"config": cfg.to_dict(), "step": 0, "planner": planner.state_dict()}
        save_checkpoint(args.out / f"{preset}_t0.pt", {**common, "stage": Stage.SMM})
        scaffold = MotionStageScaffold(cfg.scaffold, m.horizon_steps).state_dict()
        save_checkpoint(args.out / f"{preset}_t1.pt",
                        {**common, "stage": Stage.MSTS, "scaffold": scaffold})
        print(f"{preset}: {sum(v.numel() for v in planner.parameters()):,} parameters -> "
              f"{args.out}/{preset}_t0.pt, {preset}_t1.pt")


if __name__ == "__main__":
    main()
