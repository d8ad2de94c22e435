"""Write the ego instance's input maps of the golden upstream run, for the motion-head test.

The committed golden data (``tests/data/sparsedrive``, ``scripts/sparsedrive_golden.py``) holds no
feature maps: they derive from the nuScenes images (CC BY-NC-SA). The motion-planning head's
golden test (``tests/models/sparsedrive/test_motion_golden.py``) needs one: the front camera's
stride-32 FPN map (1, 32, 2, 6) that upstream's ``InstanceQueue`` encodes into the ego feature.
This reruns the golden generator's reduced run with a hook on that encoder's input and writes
``ego_feature_maps.npz`` (plus a full copy of the reduced outputs, to compare with the committed
ones) into ``--out``, outside the repository; point ``STABLEDRIVE_SPARSEDRIVE_EGO_MAPS`` at it.
Same environment and checkout as ``sparsedrive_golden.py``; from the repository root::

    PYTHONPATH=src:scripts OMP_NUM_THREADS=1 /work/venv-upstream/bin/python \
        scripts/sparsedrive_ego_maps.py --sparsedrive-repo /work/upstream/SparseDrive \
        --cache CACHE --out /tmp/sparsedrive-ego-maps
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


if __name__ == "__main__":
    main()
