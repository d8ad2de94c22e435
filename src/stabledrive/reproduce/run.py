"""``stabledrive reproduce``: the full StableDrive protocol end to end, with tables and figures.

Per fold (the main one trains on ``reproduce.train_split`` and evaluates on ``eval_split``; the
cross-validation folds hold out two scenes each):

    base (no memory, from scratch)
      -> for each history length n in 1, 2, 4 (the full pipeline, paper Table VIII):
         smm-init theta_init (trained from the base) -> SMM-only T0 | SMM+MSTS T1 (same step
         budget) -> T1-off = retire(T1); StableDrive = merge(T0, T1-off, alpha = 0.5)
      -> baselines from the same base with the same budget: no-memory, MomAD-style momentum
    -> sequential evaluation of every variant (on the LT subset too in the main fold),
       inference cost, alpha sweep (n = 1), paired scene-bootstrap differences.

With camera perception (``model.perception=camera``, the perception kind is data of the config)
the same path runs these steps besides:

* a perception stage first (detector + map head, ``reproduce.perception_steps``; skipped at 0)
  whose checkpoint starts the camera base;
* the fold trains and evaluates on the scenes whose every sample has all six camera images
  (``plan.image_scenes``). On the bundled data that is scene-0916 alone, so **the training
  frames are the evaluation frames**: the run is a smoke test, ``summary.md`` says so first;
* only the main pipeline (n = 1): the history study would triple the camera training; no
  cross-validation (``reproduce.cv_folds`` must be 0);
* every variant's sequential run is scored for detection mAP / NDS and map AP too
  (``evaluation.perception``: ``main/perception/<variant>/``, ``tables/perception.md``);
* the decoded test-time images of the evaluation frames are kept in memory and shared by all
  variants' runs and costs (at most ``MAX_KEPT_FRAMES`` frames; more are decoded per run);
* the inference cost runs in this process, per part (``tables/cost_parts.md``,
  ``cost_camera.json``), so its peak-memory column includes earlier variants' allocator caches.

Every stage writes into its own folder under RUN_DIR and is skipped when its output exists, so an
interrupted job continues where it stopped (training itself resumes from its last checkpoint).

Under ``torchrun`` (`training.distributed.init_distributed`) every rank trains every stage as one
job (`Reproduction.train_all`): rank 0 builds the cache and writes every file, the others wait
at barriers for what they read, the preset's batch is the global batch
(`global_batch_config`). Evaluation, cost and reports (`Reproduction.report`) are cheap
beside training and run on rank 0 alone after the process group is closed (docs/reproduce.md).
"""

from __future__ import annotations

import functools
import json
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

import numpy as np
import torch

from stabledrive.checkpoint import load_checkpoint, merge_checkpoints, retire, save_checkpoint
from stabledrive.config import Perception, StableDriveConfig, with_overrides
from stabledrive.data.cache import PlanningCache, build_cache
from stabledrive.evaluation.cost import (CycleCost, InferenceCost, checkpoint_cost,
                                         checkpoint_cost_isolated)
from stabledrive.evaluation.evaluate import (PerSample, evaluate, evaluated_indices,
                                             reference_plans)
from stabledrive.evaluation.inference import run_checkpoint
from stabledrive.evaluation.reports import write_eval_report
from stabledrive.models.runner import PLAN_ARRAYS, RunResult, plan_arrays
from stabledrive.outputs import file_sha256, open_output, write_text
from stabledrive.reproduce.plan import (COST_VARIANTS, CV_VARIANTS, LABELS, REFERENCES,
                                        Budgets, Fold, cross_validation_folds,
                                        history_suffix, image_scenes)
from stabledrive.reproduce.differences import paired_differences
from stabledrive.reproduce.report import (FoldEvaluation, ReportInputs, camera_summary,
                                          cost_parts_markdown, perception_table, write_outputs)
from stabledrive.reproduce.seed_spread import SEED_VARIANTS, write_seed_spread
from stabledrive.training.distributed import (DistributedContext, barrier,
                                              shutdown_distributed)

__all__ = ["KeptItems", "MAX_KEPT_FRAMES", "Reproduction", "TrainedFolds", "global_batch_config"]

#: The most evaluation frames whose decoded images a camera run keeps for all variants.
MAX_KEPT_FRAMES = 400


def global_batch_config(cfg: StableDriveConfig, world_size: int) -> StableDriveConfig:
    """The config of a ``world_size``-rank reproduce run with the preset's global batch.

    A preset's per-rank ``train.batch_size`` B is its batch in one process, so on several ranks
    it becomes ``train.global_batch_size`` B (each rank B / world size rows); one process keeps
    the config as it is.

    Raises:
        ValueError: the global batch does not divide over the ranks (`TrainConfig.rows_per_rank`).
    """
    if world_size > 1 and cfg.train.batch_size:
        batch = cfg.train.batch_size
        if batch % world_size:
            raise ValueError(f"reproduce on {world_size} ranks: the batch train.batch_size="
                             f"{batch} is the global batch, which does not divide over "
                             f"{world_size} ranks; use a number of ranks that divides it, or "
                             f"--set train.batch_size=N with N a multiple of {world_size}")
        cfg = with_overrides(cfg, [f"train.global_batch_size={batch}", "train.batch_size=0"])
    cfg.train.rows_per_rank(world_size)
    return cfg


@dataclass(frozen=True)
class TrainedFolds:
    """What `Reproduction.train_all` trained: the cache, the main fold and every fold's
    variants (name -> (checkpoint, scaffold at inference)).

    Attributes:
        cache: the open planning cache.
        main: the main fold; main_variants its variants.
        cross_validation: fold name -> (fold, its CV variants); empty without CV.
        seeds: extra training seed -> (its fold, its seed-study variants); empty without the
            seed study (``reproduce.seeds``).
    """

    cache: PlanningCache
    main: Fold
    main_variants: dict[str, tuple[Path, bool]]
    cross_validation: dict[str, tuple[Fold, dict[str, tuple[Path, bool]]]]
    seeds: dict[int, tuple[Fold, dict[str, tuple[Path, bool]]]]


class KeptItems:
    """Camera items (``dataset[index]`` -> ``CameraItem``) decoded once and kept."""

    def __init__(self, dataset: Any) -> None:
        self.dataset = dataset
        self.items: dict[int, Any] = {}

    def __getitem__(self, index: int) -> Any:
        if index not in self.items:
            self.items[index] = self.dataset[index]
        return self.items[index]


class Reproduction:
    """One reproduce run: owns RUN_DIR, the cache and the stage bookkeeping; the config's
    ``model.perception`` picks the camera steps (module docstring)."""

    def __init__(self, cfg: StableDriveConfig, run_dir: Path, dataroot: Path, version: str,
                 progress: bool = True, log: Callable[[str], None] = print,
                 context: DistributedContext | None = None) -> None:
        """``context``: this process's rank and device (`init_distributed`; None: one process
        on the CPU). Every stage trains on its device, rank 0 runs and costs there; only rank 0
        writes files and calls ``log``.

        Raises:
            ValueError: camera perception with ``reproduce.cv_folds`` > 0; a global batch that
                does not divide over the ranks.
        """
        self.context = context or DistributedContext()
        cfg = global_batch_config(cfg, self.context.world_size)
        self.camera = cfg.model.perception == Perception.CAMERA
        if cfg.train.seed in cfg.reproduce.seeds or (self.camera and cfg.reproduce.seeds):
            raise ValueError(f"reproduce.seeds={list(cfg.reproduce.seeds)}: the seed study's "
                             f"extra seeds must differ from train.seed={cfg.train.seed} (the "
                             "main run's), and the camera reproduce run has none")
        if self.camera and cfg.reproduce.cv_folds:
            raise ValueError(f"reproduce.cv_folds={cfg.reproduce.cv_folds}: the camera "
                             "reproduce run has no cross-validation (it needs scenes with "
                             "images; the bundled data has one); set reproduce.cv_folds=0")
        #: History lengths whose full pipeline each fold trains (the first: the main one).
        self.history_frames: tuple[int, ...] = ((1,) if self.camera
                                                else tuple(cfg.reproduce.history_frames))
        self.cfg = cfg
        self.device = self.context.device
        self.run_dir = Path(run_dir)
        self.dataroot = Path(dataroot)
        self.version = version
        self.progress = progress and self.context.is_main
        self.log = log if self.context.is_main else (lambda _: None)
        self.timings: dict[str, float] = {}
        self._items: KeptItems | None = None
        self._nusc: Any = None  # the devkit's NuScenes, loaded once for every camera variant
        if self.context.is_main:
            self.run_dir.mkdir(parents=True, exist_ok=True)
            timings = self.run_dir / "timings.json"
            if timings.is_file():
                self.timings = json.loads(timings.read_text())

    # -- bookkeeping ---------------------------------------------------------------------------

    def _timed(self, key: str, work: Callable[[], Any]) -> Any:
        """``work()``, its seconds added to ``timings.json`` by rank 0."""
        if not self.context.is_main:
            return work()
        start = time.perf_counter()
        self.log(f"[reproduce] {key} ...")
        result = work()
        seconds = time.perf_counter() - start
        self.timings[key] = round(self.timings.get(key, 0.0) + seconds, 2)
        write_text(self.run_dir / "timings.json", json.dumps(self.timings, indent=2))
        self.log(f"[reproduce] {key}: {seconds:.1f} s")
        return result

    # -- data ----------------------------------------------------------------------------------

    def open_cache(self) -> PlanningCache:
        """RUN_DIR/cache: rank 0 builds it (kept when it exists), then every rank opens it."""
        root = self.run_dir / "cache"
        if self.context.is_main:
            self._timed("data build", lambda: build_cache(self.dataroot, self.version, root,
                                                          self.cfg.data,
                                                          show_progress=self.progress))
        barrier(self.context)
        return PlanningCache.open(root, expected=self.cfg.data)

    # -- training ------------------------------------------------------------------------------

    def train_stage(self, cache: PlanningCache, fold: Fold, name: str, stage: str, steps: int,
                    init: Path | None, overrides: tuple[str, ...] = ()) -> Path:
        """One training stage into FOLD/train/NAME, on every rank: it resumes from that
        folder's checkpoint (a finished stage takes no step; rank 0 decides,
        `run_state.read_resume`); returns when rank 0 has written the last checkpoint."""
        from stabledrive.training.run import config_for_stage, train

        out = self.run_dir / fold.name / "train" / name
        cfg = config_for_stage(with_overrides(self.cfg, [f"train.steps={steps}"]), stage,
                               list(overrides))
        self._timed(f"{fold.name}/train/{name}",
                    lambda: train(cfg, stage, cache, out, init=init, split=fold.train,
                                  context=self.context, show_progress=self.progress))
        barrier(self.context)
        return out / "checkpoint.pt"

    def construct(self, fold: Fold, t0: Path, t1: Path, suffix: str = "",
                  sweep: bool = True) -> dict[str, Path]:
        """T1-off = retire(T1) and StableDrive = merge(T0, T1-off, alpha), plus (``sweep``) the
        alpha sweep; ``suffix`` names an n-frame pipeline's files. Rank 0 writes them (no
        later stage reads them); every rank gets their paths."""
        ckpt_dir = self.run_dir / fold.name / "checkpoints"
        main = self.context.is_main
        if main:
            ckpt_dir.mkdir(parents=True, exist_ok=True)
        t1_off = ckpt_dir / f"t1_off{suffix}.pt"
        if main and not t1_off.is_file():
            save_checkpoint(t1_off, retire(load_checkpoint(t1)))
        out = {"t1_off": t1_off}
        rc = self.cfg.reproduce
        alphas = sorted(set(rc.alphas) | {rc.midpoint_alpha}) if sweep else [rc.midpoint_alpha]
        for alpha in alphas:
            path = ckpt_dir / f"merge{suffix}_alpha_{alpha:.2f}.pt"
            note = path.with_suffix(".md")
            # The note last: a job killed between the two redoes the merge.
            if main and not (path.is_file() and note.is_file()):
                report = merge_checkpoints(t0, t1_off, alpha, path)
                write_text(note, report.to_markdown())
            out[f"alpha_{alpha:.2f}"] = path
        out["stabledrive"] = out[f"alpha_{rc.midpoint_alpha:.2f}"]
        return out

    def smm_pipeline(self, cache: PlanningCache, fold: Fold, base: Path, budgets: Budgets,
                     frames: int) -> dict[str, Path]:
        """SMM-init -> T0 | T1 -> retire -> midpoint at ``frames``-frame history."""
        suffix = history_suffix(frames)
        over = (f"model.history_frames={frames}",)
        smm_init = self.train_stage(cache, fold, f"smm_init{suffix}", "smm-init",
                                    budgets.smm_init, base, over)
        t0 = self.train_stage(cache, fold, f"t0_smm{suffix}", "smm", budgets.branch, smm_init,
                              over)
        t1 = self.train_stage(cache, fold, f"t1_msts{suffix}", "msts", budgets.branch,
                              smm_init, over)
        return {"t0": t0, "t1": t1, **self.construct(fold, t0, t1, suffix, sweep=frames == 1)}

    def train_base(self, cache: PlanningCache, fold: Fold, budgets: Budgets) -> Path:
        """The base planner (no memory): from scratch, or with camera perception from the
        perception stage's checkpoint (the SparseDrive planner: from ``reproduce.init_from``,
        an imported upstream checkpoint, when given)."""
        if self.cfg.uses_sparsedrive:
            start = self.cfg.reproduce.init_from
            init = Path(start) if start else None
        else:
            init = self.train_perception(cache, fold) if self.camera else None
        return self.train_stage(cache, fold, "base", "base", budgets.base, init)

    def base_origin(self) -> str:
        """Where the camera base started, for the summary."""
        start = self.cfg.reproduce.init_from
        if self.cfg.uses_sparsedrive:
            return (f"SparseDrive-S base from {start}" if start else
                    "SparseDrive-S base from random weights, anchors fitted on the fold's "
                    "training scenes")
        steps = self.cfg.reproduce.perception_steps
        return (f"perception stage: {steps} steps; camera base from it" if steps else
                "camera base from random weights (no perception stage)")

    def train_perception(self, cache: PlanningCache, fold: Fold) -> Path | None:
        """The camera perception stage (None when ``reproduce.perception_steps`` is 0), on
        every rank like `train_stage`."""
        from stabledrive.training.run import train

        steps = self.cfg.reproduce.perception_steps
        if steps == 0:
            return None
        out = self.run_dir / fold.name / "train" / "perception"
        cfg = with_overrides(self.cfg, [f"train.steps={steps}"])
        self._timed(f"{fold.name}/train/perception", lambda: train(
            cfg, "perception", cache, out, split=list(fold.train), context=self.context,
            show_progress=self.progress))
        barrier(self.context)
        return out / "checkpoint.pt"

    def train_fold(self, cache: PlanningCache, fold: Fold, budgets: Budgets
                   ) -> dict[str, tuple[Path, bool]]:
        """Every stage of one fold; returns variant -> (checkpoint, scaffold at inference)."""
        base = self.train_base(cache, fold, budgets)
        main = self.smm_pipeline(cache, fold, base, budgets, 1)
        variants = {
            "no_memory": (self.train_stage(cache, fold, "no_memory", "base", budgets.branch,
                                           base), False),
            "momad": (self.train_stage(cache, fold, "momad", "momentum", budgets.branch, base),
                      False),
            "t0": (main["t0"], False), "t1_on": (main["t1"], True),
            "t1_off": (main["t1_off"], False), "stabledrive": (main["stabledrive"], False),
        }
        for key, path in main.items():
            if key.startswith("alpha_"):
                variants[key] = (path, False)
        for frames in self.history_frames[1:]:
            built = self.smm_pipeline(cache, fold, base, budgets, frames)
            variants[f"smm_{frames}f"] = (built["t0"], False)
            variants[f"stabledrive_{frames}f"] = (built["stabledrive"], False)
        return variants

    # -- evaluation ----------------------------------------------------------------------------

    def run_variant(self, cache: PlanningCache, fold: Fold, name: str, checkpoint: Path,
                    scaffold_on: bool) -> RunResult:
        """Sequential inference over the fold's evaluation frames (cached in run.npz)."""
        out = self.run_dir / fold.name / "runs" / f"{name}.npz"
        frames = cache.split_indices(fold.eval)
        if out.is_file():
            with np.load(out, allow_pickle=False) as data:
                if data["checkpoint_sha256"].item() == file_sha256(checkpoint):
                    return RunResult(**{k: data[k] for k in PLAN_ARRAYS})
        result = self._timed(f"{fold.name}/run/{name}", lambda: self.infer(
            cache, fold, name, frames, checkpoint, scaffold_on))
        out.parent.mkdir(parents=True, exist_ok=True)
        with open_output(out, "wb") as handle:
            np.savez(handle, checkpoint_sha256=np.asarray(file_sha256(checkpoint)),
                     **plan_arrays(result))
        return result

    def camera_items(self, cache: PlanningCache, frames: np.ndarray) -> Any:
        """The camera items of the evaluation frames (kept when they are few)."""
        from stabledrive.data.camera_dataset import CameraDataset

        dataset = CameraDataset(cache, self.cfg.perception.images)
        if len(frames) > MAX_KEPT_FRAMES:
            return dataset
        if self._items is None:
            self._items = KeptItems(dataset)
        return self._items

    def infer(self, cache: PlanningCache, fold: Fold, name: str, frames: np.ndarray,
              checkpoint: Path, scaffold_on: bool) -> RunResult:
        """The sequential run of one variant over ``frames`` (``run_variant`` keeps it); with
        camera perception also its detection and map metrics (``perception.json``)."""
        items = self.camera_items(cache, frames) if self.camera else None
        result = run_checkpoint(cache, frames, checkpoint, scaffold_on, device=str(self.device),
                                progress=self.progress, camera_items=items)
        if self.camera:
            self.evaluate_perception(cache, fold, name, result)
        return result

    def evaluate_perception(self, cache: PlanningCache, fold: Fold, name: str,
                            result: RunResult) -> None:
        """Detection and map metrics of a camera variant's run, into
        ``FOLD/perception/NAME/``."""
        from stabledrive.data.nuscenes import load_nuscenes
        from stabledrive.evaluation.perception import evaluate_camera_perception

        out = self.run_dir / fold.name / "perception" / name
        if self._nusc is None:
            self._nusc = load_nuscenes(cache.manifest["dataroot"], cache.manifest["version"])
        block = evaluate_camera_perception(cache, result, self.cfg.evaluated_map_head, out,
                                           LABELS.get(name, name), nusc=self._nusc)
        write_text(out / "perception.json", json.dumps(block, indent=2))

    def evaluate_plans(self, cache: PlanningCache, fold: Fold, name: str, frames: np.ndarray,
                       plans_of: Callable[[np.ndarray], np.ndarray], meta: dict[str, Any],
                       subset: Any = None) -> tuple[dict[str, Any], PerSample]:
        """Evaluate one variant on the fold (or the LT subset); writes its report once.

        The per-sample values are recomputed on every call (cheap, deterministic): the paired
        bootstrap needs them, and a finished report is not rewritten.
        """
        folder = "eval_lt" if subset is not None else "eval"
        out = self.run_dir / fold.name / folder / name
        indices = evaluated_indices(cache, frames)
        scored = None
        if subset is not None:
            targets = set(int(i) for i in subset.target_indices)
            scored = np.asarray([int(i) in targets for i in indices])
        per, summary = evaluate(cache, indices, plans_of(indices), self.cfg.eval, scored=scored,
                                tpc_needs_predecessor=subset is not None)
        if not (out / "metrics.json").is_file():
            # No curves.png per variant (docs/reproduce.md): figures/comparison/ draws them.
            write_eval_report(out, LABELS.get(name, name), per, summary, meta, curves=False)
        return json.loads((out / "metrics.json").read_text()), per

    def evaluate_fold(self, cache: PlanningCache, fold: Fold,
                      variants: dict[str, tuple[Path, bool]], subset: Any = None
                      ) -> FoldEvaluation:
        frames = cache.split_indices(fold.eval)
        done = FoldEvaluation()

        def record(name: str, plans_of: Callable[[np.ndarray], np.ndarray],
                   meta: dict[str, Any]) -> None:
            done.summaries[name], done.per_sample[name] = self.evaluate_plans(
                cache, fold, name, frames, plans_of, meta)
            if subset is not None:
                done.lt_summaries[name], done.lt_per_sample[name] = self.evaluate_plans(
                    cache, fold, name, np.asarray(subset.frame_indices), plans_of, meta, subset)

        for name in REFERENCES:
            def reference(idx: np.ndarray, name: str = name) -> np.ndarray:
                return reference_plans(cache, idx, name)
            record(name, reference, {"planner": name})
        already: dict[tuple[Path, bool], RunResult] = {}  # the midpoint is also alpha 0.5
        for name, (checkpoint, scaffold_on) in variants.items():
            key = (checkpoint.resolve(), scaffold_on)
            if key not in already:
                already[key] = self.run_variant(cache, fold, name, checkpoint, scaffold_on)
            result = done.results[name] = already[key]
            position = {int(i): k for k, i in enumerate(result.indices)}

            def plans_of(idx: np.ndarray, result: RunResult = result,
                         position: dict[int, int] = position) -> np.ndarray:
                return result.plans[[position[int(i)] for i in idx]]
            record(name, plans_of, {"checkpoint": str(checkpoint),
                                    "checkpoint_sha256": file_sha256(checkpoint),
                                    "scaffold_at_inference": scaffold_on})
        return done

    # -- inference cost ------------------------------------------------------------------------

    def inference_cost(self, cache: PlanningCache, fold: Fold,
                       variants: dict[str, tuple[Path, bool]]) -> list[InferenceCost]:
        """The cycle cost of every cost variant (``tables/cost.json``: one process each; with
        camera perception per part, in this process: ``camera_cost``)."""
        if self.camera:
            return [c.cycle for c in self.camera_cost(cache, fold, variants)]
        out = self.run_dir / "tables" / "cost.json"
        if out.is_file():
            return [InferenceCost(**c) for c in json.loads(out.read_text())]
        if not isinstance(fold.eval, str):
            raise ValueError("inference cost runs on a named split")
        costs = []
        for name in COST_VARIANTS:
            checkpoint, scaffold_on = variants[name]
            measure = functools.partial(
                checkpoint_cost_isolated, LABELS[name], cache.root, checkpoint, fold.eval,
                scaffold_on, device=str(self.device), repeats=self.cfg.reproduce.cost_repeats,
                threads=self.cfg.train.num_threads)
            costs.append(self._timed(f"cost/{name}", measure))
        out.parent.mkdir(parents=True, exist_ok=True)
        write_text(out, json.dumps([c.to_dict() for c in costs], indent=2))
        return costs

    def camera_cost(self, cache: PlanningCache, fold: Fold,
                    variants: dict[str, tuple[Path, bool]]) -> list[CycleCost]:
        """Per-part cost of every cost variant of a camera run (``tables/cost_camera.json``,
        ``tables/cost_parts.md``)."""
        out = self.run_dir / "tables" / "cost_camera.json"
        if out.is_file():
            costs = [CycleCost.from_dict(c) for c in json.loads(out.read_text())]
        else:
            frames = cache.split_indices(fold.eval)
            repeats = self.cfg.reproduce.cost_repeats
            costs = []
            for name in COST_VARIANTS:
                checkpoint, scaffold_on = variants[name]

                def measure(name: str = name, checkpoint: Path = checkpoint,
                            scaffold_on: bool = scaffold_on) -> CycleCost:
                    return checkpoint_cost(
                        LABELS[name], cache, checkpoint, frames, scaffold_on,
                        device=str(self.device), warmup=1 if repeats > 1 else 0, repeats=repeats,
                        camera_items=self.camera_items(cache, frames))
                costs.append(self._timed(f"cost/{name}", measure))
            out.parent.mkdir(parents=True, exist_ok=True)
            write_text(out, json.dumps([c.to_dict() for c in costs], indent=2))
        write_text(out.with_name("cost_parts.md"), cost_parts_markdown(costs))
        return costs

    # -- the whole job -------------------------------------------------------------------------

    def run(self) -> Path | None:
        """The whole job: `train_all` on every rank, then the process group (if any) is
        closed and rank 0 alone writes the evaluation, cost and reports (`report`).

        Returns:
            ``summary.md`` on rank 0, None on the other ranks.
        """
        started = time.strftime("%Y-%m-%d %H:%M:%S %Z")
        trained = self.train_all()
        shutdown_distributed(self.context)  # every rank's training is done and written
        return self.report(trained, started) if self.context.is_main else None

    def train_all(self) -> TrainedFolds:
        """Every training stage of every fold (main, then the CV folds), on every rank: the
        cache, the stages and the retire / merge checkpoints, written by rank 0."""
        rc = self.cfg.reproduce
        if self.cfg.train.num_threads:
            torch.set_num_threads(self.cfg.train.num_threads)
        if self.context.is_main:
            write_text(self.run_dir / "config.json", self.cfg.to_json() + "\n")
            if self.context.is_distributed:
                self.log(f"[reproduce] {self.context.world_size} ranks ({self.context.backend}),"
                         f" global batch {self.cfg.train.global_batch_size} = "
                         f"{self.cfg.train.rows_per_rank(self.context.world_size)} rows per rank")
        cache = self.open_cache()
        if self.camera:
            scenes = image_scenes(cache)
            main = Fold("main", scenes, scenes)
        else:
            main = Fold("main", rc.train_split, rc.eval_split)
        variants = self.train_fold(cache, main, Budgets(rc.base_steps, rc.smm_init_steps,
                                                        rc.branch_steps))
        folds = {}
        if rc.cv_folds:
            budgets = Budgets(rc.cv_base_steps, rc.cv_smm_init_steps, rc.cv_branch_steps)
            for fold in cross_validation_folds(list(cache.manifest["scenes"]), rc.cv_folds):
                trained = self.train_fold(cache, fold, budgets)
                folds[fold.name] = (fold, {k: v for k, v in trained.items()
                                           if k in CV_VARIANTS})
        seeds = {seed: self.train_seed(cache, main, seed) for seed in rc.seeds}
        return TrainedFolds(cache, main, variants, folds, seeds)

    def report(self, trained: TrainedFolds, started: str) -> Path:
        """Rank 0, after `train_all`: every evaluation, the inference cost, every table and
        figure, ``summary.md`` (returned); ``started``: the job's start time."""
        cache, main, variants = trained.cache, trained.main, trained.main_variants
        subset, lt_note = self.lt_subset(cache, main)
        evaluation = self.evaluate_fold(cache, main, variants, subset)
        costs = self.inference_cost(cache, main, variants)
        cv = {name: (fold, self.evaluate_fold(cache, fold, fold_variants))
              for name, (fold, fold_variants) in trained.cross_validation.items()} or None
        seeds = self.seed_study(trained, evaluation) if trained.seeds else None
        report = ReportInputs(self.run_dir, self.cfg, self.timings)
        summary = write_outputs(report, cache, main, variants, evaluation, lt_note, costs, cv,
                                started, seed_spread=seeds)
        if self.camera:
            perception = perception_table(self.run_dir, main, [n for n in variants
                                                               if n in LABELS])
            camera_summary(summary, self.run_dir, main, self.base_origin(), perception)
        return summary

    # -- the seed study (reproduce.seeds) ------------------------------------------------------

    def seed_reproduction(self, seed: int) -> Reproduction:
        """This job with training seed ``seed`` and no seed study of its own (n = 1 only),
        sharing the run folder, the ranks and the timings."""
        cfg = with_overrides(self.cfg, [f"train.seed={seed}", "reproduce.seeds=[]"])
        other = Reproduction(cfg, self.run_dir, self.dataroot, self.version, self.progress,
                             self.log, self.context)
        other.history_frames, other.timings = (1,), self.timings
        return other

    def train_seed(self, cache: PlanningCache, main: Fold, seed: int
                   ) -> tuple[Fold, dict[str, tuple[Path, bool]]]:
        """The main fold's n = 1 variants trained again with ``seed`` (``seed<S>/``, as the
        main fold's folders), on every rank."""
        rc = self.cfg.reproduce
        fold = Fold(f"seed{seed}", main.train, main.eval)
        trained = self.seed_reproduction(seed).train_fold(
            cache, fold, Budgets(rc.base_steps, rc.smm_init_steps, rc.branch_steps))
        return fold, {name: trained[name] for name in SEED_VARIANTS}

    def seed_study(self, trained: TrainedFolds, evaluation: FoldEvaluation) -> Path:
        """Rank 0: the seed study's variants (`train_seed`) evaluated beside the main run's
        (``evaluation``); writes ``tables/seed_spread`` (returns its .md)."""
        rc = self.cfg.reproduce
        summaries = {self.cfg.train.seed: evaluation.summaries}
        for seed, (fold, variants) in trained.seeds.items():
            summaries[seed] = self.seed_reproduction(seed).evaluate_fold(
                trained.cache, fold, variants).summaries
        bootstrap = paired_differences(evaluation.per_sample, SEED_VARIANTS,
                                       num_resamples=rc.bootstrap_resamples,
                                       seed=rc.bootstrap_seed)
        main = trained.main
        split = main.eval if isinstance(main.eval, str) else ", ".join(main.eval)
        return write_seed_spread(self.run_dir / "tables", summaries, bootstrap, LABELS, split)

    def lt_subset(self, cache: PlanningCache, fold: Fold) -> tuple[Any, str]:
        """LT-nuScenes of the evaluation split; the scene rule is dropped if it keeps nothing."""
        from stabledrive.data.lt import curate, load_lt_manifest, write_manifest

        path = self.run_dir / "lt" / "manifest.json"
        note_path = path.with_suffix(".note.txt")
        if not (path.is_file() and note_path.is_file()):  # the note last: both, or redone
            curation = curate(cache, fold.eval, self.cfg.lt, scene_rule=True)
            note = "scene rule on"
            if not curation.manifest()["kept_scenes"]:
                curation = curate(cache, fold.eval, self.cfg.lt, scene_rule=False)
                note = ("the scene rule (SPEC §6) keeps no scene of this split, so the subset "
                        "uses --scene-rule off: every eligible target of every scene")
            write_manifest(curation.manifest(), path)
            write_text(note_path, note)
        return load_lt_manifest(path, cache), note_path.read_text()
