"""``stabledrive reproduce`` for the camera planner (``model.perception=camera``).

The oracle protocol (``run.Reproduction``) with a camera front end:

    perception (detector + map head, ``reproduce.perception_steps``; skipped at 0)
      -> base (camera planner end to end, from the perception checkpoint)
      -> SMM-init -> SMM-only T0 | SMM+MSTS T1 -> T1-off = retire(T1); StableDrive = midpoint
      -> baselines from the same base: no-memory, MomAD-style momentum (MomAD†)
    -> sequential camera runs (perception state and memory carried), the 6 s protocol, the
       LT subset, alpha sweep, paired scene bootstrap; per variant detection mAP / NDS and map
       AP (``evaluation.perception``); per-part inference cost (``evaluation.camera_cost``).

What differs from the oracle run, and why:

* the fold trains and evaluates on the scenes whose every sample has all six camera images
  (``image_scenes``). On the bundled data that is scene-0916 alone, so **the training frames
  are the evaluation frames**: the run is a smoke test of the pipeline, its numbers are no
  result (``summary.md`` says so first);
* only the main pipeline (n = 1): the history study would triple the camera training;
* no cross-validation (one scene has images); ``reproduce.cv_folds`` must be 0;
* the decoded test-time images of the evaluation frames are kept in memory and shared by all
  variants' runs (at most ``MAX_KEPT_FRAMES`` frames; more are decoded per run);
* the inference cost runs in this process (not one process per variant), so its peak-memory
  column includes earlier variants' allocator caches.

Outputs beside the oracle run's: ``main/perception/<variant>/`` (``detection.*``, ``map.*``,
``perception.json``), ``tables/perception.md`` / ``.json``, ``tables/cost_parts.md`` /
``cost_camera.json`` and a camera section in ``summary.md``.
"""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any, Callable

import numpy as np
import torch

from stabledrive.config import Perception, StableDriveConfig, with_overrides
from stabledrive.data.cache import PlanningCache
from stabledrive.data.camera_dataset import CameraDataset, CameraItem
from stabledrive.evaluation.camera_cost import CameraCost, camera_checkpoint_cost, camera_cost_table
from stabledrive.evaluation.cost import InferenceCost
from stabledrive.models.runner import RunResult
from stabledrive.outputs import write_text
from stabledrive.reproduce.plan import COST_VARIANTS, LABELS, Budgets, Fold
from stabledrive.reproduce.run import Reproduction

__all__ = ["CameraReproduction", "KeptItems", "image_scenes"]

#: The most evaluation frames whose decoded images a run keeps for all variants.
MAX_KEPT_FRAMES = 400

SMOKE_NOTE = ("**A smoke test, not a result.** The camera planner trains and is evaluated on "
              "the same frames ({scenes}: the only scene whose every frame has all six camera "
              "images here), at smoke budgets. The numbers show that the pipeline runs end to "
              "end (images -> perception -> planner -> protocol) and how the variants behave on "
              "their own training frames; they say nothing about generalisation and are not "
              "comparable with the paper's or with the oracle planner's held-out numbers.")


def image_scenes(cache: PlanningCache) -> tuple[str, ...]:
    """Scenes (cache order) every sample of which has all six camera images.

    Raises:
        ValueError: there is none (no camera fields, or no complete scene).
    """
    if "camera_present" not in cache.arrays:
        raise ValueError(f"{cache.root}: no camera fields; the camera planner needs images "
                         "(rebuild the cache with `stabledrive data build`)")
    names = np.asarray(cache.arrays["scene_name"]).astype(str)
    complete = np.asarray(cache.arrays["camera_present"]).all(axis=1)
    scenes = tuple(s for s in dict.fromkeys(names.tolist()) if complete[names == s].all())
    if not scenes:
        raise ValueError(f"{cache.root}: no scene has all six camera images in every frame "
                         f"({int(complete.sum())} frames with images); the camera reproduce "
                         "run trains and evaluates on whole scenes")
    return scenes


class KeptItems:
    """A ``CameraDataset`` whose test-time items are decoded once and kept."""

    def __init__(self, dataset: CameraDataset) -> None:
        self.dataset = dataset
        self.items: dict[int, CameraItem] = {}

    def __getitem__(self, index: int) -> CameraItem:
        if index not in self.items:
            self.items[index] = self.dataset[index]
        return self.items[index]


class CameraReproduction(Reproduction):
    """The reproduce run of the camera planner (module docstring)."""

    history_frames = (1,)

    def __init__(self, cfg: StableDriveConfig, run_dir: Path, dataroot: Path, version: str,
                 progress: bool = True, log: Callable[[str], None] = print,
                 device: torch.device = torch.device("cpu")) -> None:
        if cfg.model.perception != Perception.CAMERA:
            raise ValueError("CameraReproduction: needs model.perception=camera")
        if cfg.reproduce.cv_folds:
            raise ValueError(f"reproduce.cv_folds={cfg.reproduce.cv_folds}: the camera "
                             "reproduce run has no cross-validation (it needs scenes with "
                             "images; the bundled data has one); set reproduce.cv_folds=0")
        super().__init__(cfg, run_dir, dataroot, version, progress, log, device)
        self._items: KeptItems | None = None
        self._nusc: Any = None  # the devkit's NuScenes, loaded once for every variant

    # -- stages --------------------------------------------------------------------------------

    def train_base(self, cache: PlanningCache, fold: Fold, budgets: Budgets) -> Path:
        """Perception stage, then the camera base from its checkpoint."""
        return self.train_stage(cache, fold, "base", "base", budgets.base,
                                self.train_perception(cache, fold))

    def train_perception(self, cache: PlanningCache, fold: Fold) -> Path | None:
        from stabledrive.training.perception.loop import train_perception

        steps = self.cfg.reproduce.perception_steps
        if steps == 0:
            return None
        out = self.run_dir / fold.name / "train" / "perception"
        cfg = with_overrides(self.cfg, [f"train.steps={steps}"])
        self._timed(f"{fold.name}/train/perception", lambda: train_perception(
            cfg, cache, out, split=list(fold.train), device=self.device,
            show_progress=self.progress))
        return out / "checkpoint.pt"

    def items(self, cache: PlanningCache, frames: np.ndarray) -> Any:
        """The camera items of the evaluation frames (kept when they are few)."""
        dataset = CameraDataset(cache, self.cfg.perception.images)
        if len(frames) > MAX_KEPT_FRAMES:
            return dataset
        if self._items is None:
            self._items = KeptItems(dataset)
        return self._items

    def infer(self, cache: PlanningCache, fold: Fold, name: str, frames: np.ndarray,
              checkpoint: Path, scaffold_on: bool) -> RunResult:
        """The camera run of one variant, and its detection and map metrics."""
        from stabledrive.data.nuscenes import load_nuscenes
        from stabledrive.evaluation.inference import run_camera_checkpoint
        from stabledrive.evaluation.perception import evaluate_camera_perception

        camera_run = run_camera_checkpoint(cache, frames, checkpoint, scaffold_on,
                                           device=str(self.device), progress=self.progress,
                                           dataset=self.items(cache, frames))
        out = self.run_dir / fold.name / "perception" / name
        if self._nusc is None:
            self._nusc = load_nuscenes(cache.manifest["dataroot"], cache.manifest["version"])
        block = evaluate_camera_perception(cache, camera_run, self.cfg.perception.map, out,
                                           LABELS.get(name, name), nusc=self._nusc)
        write_text(out / "perception.json", json.dumps(block, indent=2))
        return camera_run.run

    def inference_cost(self, cache: PlanningCache, fold: Fold,
                       variants: dict[str, tuple[Path, bool]]) -> list[InferenceCost]:
        """Per-part cost of every cost variant (tables/cost_parts.md); returns the cycles."""
        out = self.run_dir / "tables" / "cost_camera.json"
        if out.is_file():
            costs = [CameraCost.from_dict(c) for c in json.loads(out.read_text())]
        else:
            frames = cache.split_indices(fold.eval)
            repeats = self.cfg.reproduce.cost_repeats
            costs = []
            for name in COST_VARIANTS:
                checkpoint, scaffold_on = variants[name]

                def measure(name: str = name, checkpoint: Path = checkpoint,
                            scaffold_on: bool = scaffold_on) -> CameraCost:
                    return camera_checkpoint_cost(
                        LABELS[name], cache, checkpoint, frames, scaffold_on,
                        device=str(self.device), warmup=1 if repeats > 1 else 0, repeats=repeats,
                        dataset=self.items(cache, frames))
                costs.append(self._timed(f"cost/{name}", measure))
            out.parent.mkdir(parents=True, exist_ok=True)
            write_text(out, json.dumps([c.to_dict() for c in costs], indent=2))
        write_text(out.with_name("cost_parts.md"), self._cost_markdown(costs))
        return [c.cycle for c in costs]

    def _cost_markdown(self, costs: list[CameraCost]) -> str:
        share = {c.cycle.name: c.memory_share() for c in costs}
        lines = ["# Inference cost of the camera cycle, per part", "",
                 f"Batch 1 on this machine ({costs[0].cycle.device}), a continuing frame "
                 f"(perception state and memory valid), {costs[0].cycle.repeats} timed cycles "
                 "(median). FLOPs counted by torch.utils.flop_counter: grid_sample and "
                 "elementwise ops are not counted (the heads' bilinear reads, the scan). The "
                 "planner row includes the memory; the first four rows add up to the cycle.",
                 "", camera_cost_table(costs), "", "Memory share of the whole cycle:", "",
                 "| variant | params | FLOPs | latency |", "|---|---|---|---|"]
        lines += [f"| {n} | {s['parameters']:.3%} | {s['flops']:.3%} | {s['latency']:.3%} |"
                  for n, s in share.items()]
        return "\n".join(lines) + "\n"

    # -- the whole job -------------------------------------------------------------------------

    def run(self) -> Path:
        from stabledrive.reproduce.report import write_outputs

        started = time.strftime("%Y-%m-%d %H:%M:%S %Z")
        rc = self.cfg.reproduce
        if self.cfg.train.num_threads:
            torch.set_num_threads(self.cfg.train.num_threads)
        write_text(self.run_dir / "config.json", self.cfg.to_json() + "\n")
        cache = self.open_cache()
        scenes = image_scenes(cache)
        main = Fold("main", scenes, scenes)
        variants = self.train_fold(cache, main, Budgets(rc.base_steps, rc.smm_init_steps,
                                                        rc.branch_steps))
        subset, lt_note = self.lt_subset(cache, main)
        evaluation = self.evaluate_fold(cache, main, variants, subset)
        costs = self.inference_cost(cache, main, variants)
        summary = write_outputs(self, cache, main, variants, evaluation, lt_note, costs, None,
                                started)
        tables = self.run_dir / "tables"
        perception = self._perception_table(main, [n for n in variants if n in LABELS])
        text = summary.read_text()
        title, _, rest = text.partition("\n")
        camera = [title, "", SMOKE_NOTE.format(scenes=", ".join(scenes)), "",
                  "## Camera planner", "",
                  f"- perception stage: {rc.perception_steps} steps; camera base from it",
                  "- only the main pipeline (n = 1) is trained; no cross-validation",
                  f"- [perception]({(tables / 'perception.md').relative_to(self.run_dir)}): "
                  "detection mAP / NDS and map AP of every variant",
                  f"- [cost_parts]({(tables / 'cost_parts.md').relative_to(self.run_dir)}): "
                  "per-part inference cost and the memory's share of the cycle", "",
                  "#" + perception, ""]  # its title one level down
        write_text(summary, "\n".join(camera) + rest)
        return summary

    def _perception_table(self, fold: Fold, names: list[str]) -> str:
        """tables/perception.md and .json from every variant's perception.json."""
        rows, payload = [], {}
        for name in names:
            path = self.run_dir / fold.name / "perception" / name / "perception.json"
            if not path.is_file():
                continue
            block = json.loads(path.read_text())
            payload[name] = block
            rows.append(f"| {LABELS[name]} | {block['detection']['mean_ap']:.4f} | "
                        f"{block['detection']['nd_score']:.4f} | {block['map']['mean_ap']:.4f} "
                        f"| {block['num_samples']} |")
        text = "\n".join(
            ["# Perception of the camera variants", "",
             "Detection: nuScenes devkit DetectionEval (detection_cvpr_2019); map: Chamfer AP "
             "at 0.5 / 1.0 / 1.5 m; both on the evaluation frames with images, from the "
             "variant's own sequential run.", "",
             "| variant | detection mAP | NDS | map mAP | samples |", "|---|---|---|---|---|",
             *rows]) + "\n"
        tables = self.run_dir / "tables"
        write_text(tables / "perception.md", text)
        write_text(tables / "perception.json", json.dumps(payload, indent=2))
        return text
