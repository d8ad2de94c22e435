"""Write the motion head's golden inputs that cannot be committed (image / annotation derivatives).

The committed golden data (``tests/data/sparsedrive``, ``scripts/sparsedrive_golden.py``) holds no
feature maps: they derive from the nuScenes images (CC BY-NC-SA). The motion-planning head's
golden test (``tests/models/sparsedrive/test_motion_golden.py``) needs one: the front camera's
stride-32 FPN map (1, 32, 2, 6) that upstream's ``InstanceQueue`` encodes into the ego feature.
This reruns the golden generator's reduced run with a hook on that encoder's input and writes
``ego_feature_maps.npz`` (plus a full copy of the reduced outputs, to compare with the committed
ones) into ``--out``, outside the repository. The test no longer reads it: our backbone + FPN
equal upstream's, so it takes the map from our model on the rebuilt images (equal to this file
to the bit, checked 2026-12-24); the file stays a cross-check.
It also reruns the golden one-step training run and writes ``motion_train_inputs.npz``: the
motion head's train-mode inputs and raw outputs, the detection matcher's last assignment and the
ground truth the losses read (annotation derivatives, hence also local only); point
``STABLEDRIVE_SPARSEDRIVE_MOTION_TRAIN`` at it.
Same environment and checkout as ``sparsedrive_golden.py``; from the repository root::

    PYTHONPATH=src:scripts OMP_NUM_THREADS=1 /work/venv-upstream/bin/python \
        scripts/sparsedrive_motion_inputs.py --sparsedrive-repo /work/upstream/SparseDrive \
        --cache CACHE --out /tmp/sparsedrive-motion-inputs
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any, List

import numpy as np
import sparsedrive_golden as golden
import torch


def main(argv: List[str] | None = None) -> None:
    """Parse the command line, rerun the reduced upstream model, write the maps."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--sparsedrive-repo", type=Path, required=True)
    parser.add_argument("--cache", type=Path, required=True,
                        help="the v1.0-mini planning cache the golden data was made from")
    parser.add_argument("--dataroot", type=Path, default=Path("../shared/data/nuscenes-mini-kf"))
    parser.add_argument("--out", type=Path, required=True)
    arguments = parser.parse_args(argv)
    arguments.out.mkdir(parents=True, exist_ok=True)
    maps: List[torch.Tensor] = []
    build_model = golden.build_model

    def build_with_hook(*args: Any, **kwargs: Any) -> Any:
        model = build_model(*args, **kwargs)
        encoder = model.head.motion_plan_head.instance_queue.ego_feature_encoder
        encoder.register_forward_hook(lambda module, inputs, output:
                                      maps.append(inputs[0].detach().clone()))
        return model

    golden.build_model = build_with_hook
    modules = golden.install_upstream_imports(arguments.sparsedrive_repo.resolve())
    golden.patch_sine_embedding_width(modules["motion_head"], golden.REDUCED_EMBED_DIMS)
    golden.run_reduced(arguments.sparsedrive_repo, arguments.out, arguments.out, arguments.cache,
                       arguments.dataroot)
    np.savez(arguments.out / "ego_feature_maps.npz",
             **{f"frame{index}/input/ego_feature_map": value.numpy()
                for index, value in enumerate(maps)})
    print(f"ego maps: {[tuple(value.shape) for value in maps]} -> {arguments.out}")
    train_inputs(arguments)


def train_inputs(arguments: argparse.Namespace) -> None:
    """Rerun the golden training step; keep what the motion head saw, returned and was scored
    against."""
    arrays: dict[str, np.ndarray] = {}
    build_model = golden.build_model
    models: List[Any] = []

    def build_and_record(*args: Any, **kwargs: Any) -> Any:
        model = build_model(*args, **kwargs)
        head = model.head.motion_plan_head
        head.register_forward_pre_hook(lambda module, inputs: record_inputs(inputs, arrays))
        head.register_forward_hook(lambda module, inputs, output: record_outputs(output, arrays))
        head.instance_queue.ego_feature_encoder.register_forward_hook(
            lambda module, inputs, output: arrays.__setitem__(
                "input/ego_feature_map", inputs[0].detach().numpy().copy()))
        models.append(model)
        return model

    golden.build_model = build_and_record
    targets = golden.train_targets
    golden.train_targets = lambda *args: record_targets(targets(*args), arrays)
    out = arguments.out / "train_rerun"
    out.mkdir(exist_ok=True)
    (out / "reduced_stage2.pth").write_bytes((arguments.out / "reduced_stage2.pth").read_bytes())
    golden.run_train_step(arguments.sparsedrive_repo, out, out, arguments.cache,
                          arguments.dataroot)
    for row, (prediction, target) in enumerate(models[-1].head.det_head.sampler.indices):
        arrays[f"matches/{row}/detection"] = np.asarray(prediction, dtype=np.int64)
        arrays[f"matches/{row}/truth"] = np.asarray(target, dtype=np.int64)
    with np.load(out / "reduced_stage2_train.npz") as losses:
        arrays.update({name: losses[name] for name in losses.files if name.startswith("loss/")})
    np.savez(arguments.out / "motion_train_inputs.npz", **arrays)
    print(f"train inputs: {len(arrays)} arrays -> {arguments.out}")


def _numpy(value: torch.Tensor) -> np.ndarray:
    return value.detach().cpu().numpy().copy()


def record_inputs(inputs: Any, arrays: dict[str, np.ndarray]) -> None:
    """The head's positional inputs: det and map outputs (last layer), the continuity mask."""
    det_output, map_output = inputs[0], inputs[1]
    for name, output in (("det", det_output), ("map", map_output)):
        arrays[f"{name}/instance_feature"] = _numpy(output["instance_feature"])
        arrays[f"{name}/anchor_embed"] = _numpy(output["anchor_embed"])
        arrays[f"{name}/classification"] = _numpy(output["classification"][-1])
        arrays[f"{name}/prediction"] = _numpy(output["prediction"][-1])
    arrays["det/instance_id"] = _numpy(det_output["instance_id"])


def record_outputs(output: Any, arrays: dict[str, np.ndarray]) -> None:
    motion, planning = output
    arrays["motion/classification"] = _numpy(motion["classification"][-1])
    arrays["motion/prediction"] = _numpy(motion["prediction"][-1])
    arrays["planning/classification"] = _numpy(planning["classification"][-1])
    arrays["planning/prediction"] = _numpy(planning["prediction"][-1])
    arrays["planning/status"] = _numpy(planning["status"][-1])


def record_targets(targets: dict[str, Any], arrays: dict[str, np.ndarray]) -> dict[str, Any]:
    for name in ("gt_ego_fut_trajs", "gt_ego_fut_masks", "gt_ego_fut_cmd", "ego_status"):
        arrays[f"target/{name}"] = _numpy(targets[name])
    arrays["target/gt_agent_fut_trajs"] = _numpy(targets["gt_agent_fut_trajs"][0])
    arrays["target/gt_agent_fut_masks"] = _numpy(targets["gt_agent_fut_masks"][0])
    return targets


if __name__ == "__main__":
    main()
