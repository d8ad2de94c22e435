"""Benchmark: how every data-sized step grows from the bundled 404 keyframes to trainval size.

    .venv/bin/python benchmarks/bench_scale.py [--factors 1,4,16] [--work DIR] [--out DIR]
    .venv/bin/python benchmarks/bench_scale.py --factors 1,4,16,85    # + trainval size (~34 k)

For each factor it writes the stand-in dataroot of ``benchmarks/scale_data.py`` (the bundled
scenes x factor, fresh tokens, poses and times; x85 = 850 scenes, 34,340 keyframes, 150 val
scenes) and runs every step in a fresh process, recording its wall time and its peak RSS
(``wait4``; the process's own peak after imports is printed beside it):

* ``build``: ``stabledrive data build`` (the CLI's code, ``--preset nuscenes-full``);
* ``open``: ``PlanningCache.open``; ``sampler``: one epoch of the train split through the
  oracle training's ``SceneSequentialSampler`` and ``cache.batch`` (24 rows, no model);
* ``camera0`` / ``camera1``: the camera DataLoader (training pipeline, 704 x 256) over the first
  ``--camera-samples`` six-camera samples with 0 / 1 worker processes;
* ``eval``: the 6 s protocol (L2, collision, both TPCs) of constant-velocity plans on the
  evaluated samples of the ``val`` split; ``lt``: LT-nuScenes curation of all samples (manifest
  written); ``pdm``: pdm-lite of the same plans on ``val``, map source included.

It fits ``log time = a + b log N`` per step (least squares on CPU seconds; N = the samples the
step works on) and writes ``scale.md`` (table, exponents), ``scale.json`` and ``scale.png``
(log-log) into ``--out`` (default ``WORK/results``; without ``--work``,
``$TMPDIR/bench_scale_results``). Goals (issue #25): every exponent <= 1.2; build <= 10 min for
34 k keyframes on 16 cores; eval <= 2 s on ~6,019 val samples; cache <= 4 GB; camera loader
>= 60 six-camera samples/s on 16 workers. Results and their reading: docs/scale.md.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))  # scale_data beside this file

STEPS = ("build", "open", "sampler", "camera0", "camera1", "eval", "lt", "pdm")
MARKER = "BENCH_SCALE_RESULT "
#: The time the exponents are fitted on (camera1's decoding runs in its worker process, so
#: its main process's CPU time is not its cost: camera1 is read from its wall time).
CLOCK = "cpu_s"
PRESET = "nuscenes-full"


def _peak_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # Linux: KiB


# -- the steps, each run in its own process -------------------------------------------------


class _Clock:
    """Wall and CPU seconds of this process since creation (CPU time is what a shared,
    loaded machine distorts least; wall time is what a user waits)."""

    def __init__(self) -> None:
        self.wall, self.cpu = time.perf_counter(), time.process_time()

    def times(self) -> dict[str, float]:
        return {"seconds": time.perf_counter() - self.wall,
                "cpu_s": time.process_time() - self.cpu}


def _worker(step: str, dataroot: Path, cache_dir: Path, scratch: Path,
            camera_samples: int) -> dict[str, Any]:
    import torch

    torch.set_num_threads(1)
    from stabledrive.config import LTConfig, resolve_config
    from stabledrive.data.cache import PlanningCache

    cfg = resolve_config(PRESET, None, [])
    if step == "build":
        from stabledrive.cli import main as cli

        base = _peak_rss_mb()
        clock = _Clock()
        code = cli(["data", "build", "--dataroot", str(dataroot), "--version", "v1.0-trainval",
                    "--out", str(cache_dir), "--preset", PRESET, "--no-progress"])
        seconds = clock.times()
        if code:
            raise SystemExit(f"data build failed ({code})")
        manifest = json.loads((cache_dir / "manifest.json").read_text())
        return {**seconds, "base_rss_mb": base, "n": manifest["num_samples"],
                "build_seconds_manifest": manifest["build_seconds"]}
    base = _peak_rss_mb()
    clock = _Clock()
    cache = PlanningCache.open(cache_dir, expected=cfg.data)
    if step == "open":
        return {**clock.times(), "base_rss_mb": base,
                "n": cache.num_samples,
                "arrays_mb": sum(v.nbytes for v in cache.arrays.values()) / 2**20}
    base = _peak_rss_mb()
    if step == "sampler":
        from stabledrive.data.sampler import SceneSequentialSampler, scene_segments

        clock = _Clock()
        indices = cache.split_indices("train")
        segments = scene_segments(cache.arrays["scene_name"][indices], indices,
                                  cfg.train.segments_per_scene)
        rows = cfg.train.rows_per_rank(1)
        sampler = SceneSequentialSampler(segments, rows, seed=cfg.train.seed)
        steps = -(-len(indices) // rows)
        for _ in range(steps):
            batch_indices, reset = next(sampler)
            cache.batch(batch_indices, cfg.model.max_agents, cfg.model.max_polylines,
                        reset=reset)
        return {**clock.times(), "base_rss_mb": base,
                "n": int(len(indices)), "steps": steps, "rows": rows}
    if step in ("camera0", "camera1"):
        from stabledrive.data.camera_dataset import CameraDataset, collate_camera_items

        workers = int(step[-1])
        dataset = CameraDataset(cache, cfg.perception.images, train=True, seed=0)
        chosen = dataset.samples_with_all_cameras()[:camera_samples]
        keys = [[(int(i), k)] for k, i in enumerate(chosen)]  # batch 1, draw = step
        loader = torch.utils.data.DataLoader(dataset, batch_sampler=keys, num_workers=workers,
                                             collate_fn=collate_camera_items)
        clock = _Clock()
        for cameras, _ in loader:
            assert cameras.images.shape[-2:] == (cfg.perception.images.image_height,
                                                 cfg.perception.images.image_width)
        seconds = clock.times()
        return {**seconds, "base_rss_mb": base, "n": cache.num_samples,
                "decoded": len(chosen), "samples_per_s": len(chosen) / seconds["seconds"],
                "samples_per_cpu_s": len(chosen) / seconds["cpu_s"]}
    from stabledrive.config import EvalConfig
    from stabledrive.evaluation.evaluate import evaluate, evaluated_indices, reference_plans

    val = evaluated_indices(cache, cache.split_indices("val"))
    plans = reference_plans(cache, val, "constant-velocity")
    base = _peak_rss_mb()
    if step == "eval":
        clock = _Clock()
        _, summary = evaluate(cache, val, plans, EvalConfig())
        return {**clock.times(), "base_rss_mb": base,
                "n": int(len(cache.split_indices("val"))), "evaluated": int(len(val)),
                "l2_avg_m": summary["reporting"]["momad_cumulative"]["l2_m"]["avg"]}
    if step == "lt":
        from stabledrive.data.lt import curate, write_manifest

        clock = _Clock()
        curation = curate(cache, "all", LTConfig())
        write_manifest(curation.manifest(), scratch / "lt.json")
        return {**clock.times(), "base_rss_mb": base,
                "n": cache.num_samples, "scored": len(curation.scored)}
    if step == "pdm":
        from stabledrive.data.map_expansion import map_source_for_cache
        from stabledrive.navsim.evaluate import evaluate_pdm_lite

        clock = _Clock()
        _, summary = evaluate_pdm_lite(cache, val, plans, map_source_for_cache(cache),
                                       show_progress=False)
        return {**clock.times(), "base_rss_mb": base,
                "n": int(len(cache.split_indices("val"))), "evaluated": int(len(val)),
                "v1_score": summary["v1_lite"]["score"]["mean"]}
    raise ValueError(f"unknown step {step!r}")


def run_step(step: str, dataroot: Path, cache_dir: Path, scratch: Path,
             camera_samples: int) -> dict[str, Any]:
    """Run one step in a fresh process; its result plus wall time and peak RSS (wait4)."""
    command = [sys.executable, str(Path(__file__).resolve()), "--worker", step,
               "--dataroot", str(dataroot), "--cache", str(cache_dir), "--work", str(scratch),
               "--camera-samples", str(camera_samples)]
    env = dict(os.environ, OMP_NUM_THREADS="1")
    start = time.perf_counter()
    process = subprocess.Popen(command, stdout=subprocess.PIPE, env=env, text=True)
    assert process.stdout is not None
    output = process.stdout.read()
    _, status, usage = os.wait4(process.pid, 0)
    process.returncode = os.waitstatus_to_exitcode(status)
    if process.returncode:
        raise RuntimeError(f"step {step} failed with status {process.returncode}")
    line = next(x for x in reversed(output.splitlines()) if x.startswith(MARKER))
    result = json.loads(line[len(MARKER):])
    result["process_s"] = time.perf_counter() - start
    result["peak_rss_mb"] = usage.ru_maxrss / 1024.0
    return result


# -- fits, table and plot ---------------------------------------------------------------------


def growth_exponent(n: list[float], seconds: list[float]) -> float:
    """Least-squares slope b of log(seconds) = a + b log(n) (nan with < 2 distinct n)."""
    x, y = np.log(np.asarray(n, float)), np.log(np.asarray(seconds, float))
    if len(np.unique(x)) < 2:
        return float("nan")
    return float(np.polyfit(x, y, 1)[0])


def write_report(results: dict[int, dict[str, dict[str, Any]]], out: Path,
                 generate_s: dict[int, float]) -> None:
    from stabledrive.outputs import write_figure, write_text

    factors = sorted(results)
    steps = [s for s in STEPS if all(s in results[f] for f in factors)]

    def cost(step: str, factor: int, clock: str) -> float:
        """The fitted time: a camera step decodes a fixed number of samples, so its cost per
        decoded sample is fitted against N."""
        r = results[factor][step]
        return r[clock] / r["decoded"] if step.startswith("camera") else r[clock]

    exponents = {step: {clock: growth_exponent([results[f][step]["n"] for f in factors],
                                               [cost(step, f, clock) for f in factors])
                        for clock in ("cpu_s", "seconds")} for step in steps}
    joined = " / ".join(f"x{f}" for f in factors)
    lines = [f"| step | N ({joined}) | CPU s | wall s | peak RSS MB | exponent (CPU) | "
             f"exponent (wall) |", "|---|---|---|---|---|---|---|"]
    for step in steps:
        row = [results[f][step] for f in factors]
        cpu = "n/a (in the worker)" if step == "camera1" else " / ".join(
            f"{r['cpu_s']:.3g}" for r in row)
        cpu_exponent = "n/a" if step == "camera1" else f"{exponents[step]['cpu_s']:.2f}"
        lines.append(f"| {step} | " + " / ".join(f"{r['n']:,}" for r in row) + f" | {cpu} | "
                     + " / ".join(f"{r['seconds']:.3g}" for r in row) + " | "
                     + " / ".join(f"{r['peak_rss_mb']:,.0f}" for r in row)
                     + f" | {cpu_exponent} | {exponents[step]['seconds']:.2f} |")
    top = results[factors[-1]]
    notes = ["- dataroot generation (not a product step): "
             + ", ".join(f"x{f} {generate_s[f]:.1f} s" for f in factors if f in generate_s)]
    for step in ("camera0", "camera1"):
        if step in top:
            per_core = (", per CPU-second of the decoding process " + ", ".join(
                f"x{f} {results[f][step]['samples_per_cpu_s']:.2f}" for f in factors)
                if step == "camera0" else "")
            notes.append(f"- {step}: wall " + ", ".join(
                f"x{f} {results[f][step]['samples_per_s']:.2f}" for f in factors)
                + f" six-camera samples/s{per_core} ({top[step]['decoded']} samples decoded "
                  f"per run, 704 x 256, training augmentation)")
    if "eval" in top:
        notes.append(f"- eval at x{factors[-1]}: {top['eval']['evaluated']:,} evaluated of "
                     f"{top['eval']['n']:,} val samples in {top['eval']['seconds']:.3f} s")
    text = "\n".join(["# bench_scale", "", *lines, "", *notes, ""])
    write_text(out / "scale.md", text)
    write_text(out / "scale.json", json.dumps({"results": {str(f): results[f] for f in factors},
                                               "exponents": exponents,
                                               "generate_s": generate_s}, indent=2))
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    figure, axis = plt.subplots(figsize=(7, 4.5))
    for step in steps:
        n = [results[f][step]["n"] for f in factors]
        clock = "seconds" if step == "camera1" else CLOCK
        seconds = [results[f][step][clock] for f in factors]
        axis.loglog(n, seconds, "o-", label=f"{step} (b = {exponents[step][clock]:.2f})")
    reference = np.asarray([min(results[f]["open"]["n"] for f in factors) if "open" in steps
                            else 404, max(r["n"] for f in factors for r in results[f].values())])
    axis.loglog(reference, reference / reference[0] * 0.1, "k:", label="slope 1")
    axis.set_xlabel("samples N the step works on")
    axis.set_ylabel("CPU time of the step [s] (camera1: wall)")
    axis.set_title("bench_scale: time vs data size (bundled scenes x " +
                   ", ".join(str(f) for f in factors) + ")", fontsize=9)
    axis.grid(True, which="both", alpha=0.3)
    axis.legend(fontsize=7)
    figure.tight_layout()
    write_figure(figure, out / "scale.png", dpi=120)
    plt.close(figure)
    print(text)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--factors", default="1,4,16",
                        help="comma-separated replication factors (85: trainval size)")
    parser.add_argument("--steps", default=",".join(STEPS), help="comma-separated steps")
    parser.add_argument("--work", type=Path, default=None,
                        help="where the dataroots and caches go (default: a temporary folder)")
    parser.add_argument("--out", type=Path, default=None,
                        help="where the report goes (default: WORK/results with --work, else "
                             "bench_scale_results in the system's temporary folder, which "
                             "outlives the temporary WORK)")
    parser.add_argument("--source", type=Path, default=None,
                        help="bundled dataroot (default: as `data build`)")
    parser.add_argument("--camera-samples", type=int, default=42)
    parser.add_argument("--reuse", action="store_true",
                        help="keep the results of the steps not in --steps from an earlier run "
                             "with this --work (WORK/xF/results.json); --steps '' only reports")
    parser.add_argument("--worker", default=None, help=argparse.SUPPRESS)
    parser.add_argument("--dataroot", type=Path, default=None, help=argparse.SUPPRESS)
    parser.add_argument("--cache", type=Path, default=None, help=argparse.SUPPRESS)
    args = parser.parse_args()

    if args.worker is not None:
        result = _worker(args.worker, args.dataroot, args.cache, args.work, args.camera_samples)
        result["worker_peak_rss_mb"] = _peak_rss_mb()
        print(MARKER + json.dumps(result), flush=True)
        return

    from scale_data import replicate_nuscenes

    from stabledrive.data.nuscenes import dataroot_from_env

    source = args.source or dataroot_from_env()
    factors = [int(f) for f in args.factors.split(",")]
    steps = [s for s in args.steps.split(",") if s]
    unknown = sorted(set(steps) - set(STEPS))
    if unknown:
        parser.error(f"--steps: unknown {unknown}; known {list(STEPS)}")
    with tempfile.TemporaryDirectory(prefix="bench_scale_") as tmp:
        work = args.work or Path(tmp)
        out = args.out or (work / "results" if args.work
                           else Path(tempfile.gettempdir()) / "bench_scale_results")
        results: dict[int, dict[str, dict[str, Any]]] = {}
        generate_s: dict[int, float] = {}
        for factor in factors:
            dataroot, cache_dir = work / f"x{factor}" / "dataroot", work / f"x{factor}" / "cache"
            generated = work / f"x{factor}" / "generate.json"
            if not (dataroot / "v1.0-trainval" / "sample_annotation.json").is_file():
                start = time.perf_counter()
                replicate_nuscenes(source, dataroot, factor)
                generated.write_text(json.dumps({"seconds": time.perf_counter() - start}))
            if generated.is_file():
                generate_s[factor] = json.loads(generated.read_text())["seconds"]
            saved = work / f"x{factor}" / "results.json"
            results[factor] = {}
            if args.reuse and saved.is_file():
                kept = {k: v for k, v in json.loads(saved.read_text()).items() if k not in steps}
                results[factor].update(kept)
                print(f"x{factor}: {sorted(kept)} read from {saved}")
            if "build" in steps or not (cache_dir / "manifest.json").is_file():
                shutil.rmtree(cache_dir, ignore_errors=True)  # time a build, not a kept cache
                steps_here = ["build"] + [s for s in steps if s != "build"]
            else:
                steps_here = steps
            for step in steps_here:
                result = run_step(step, dataroot, cache_dir, work / f"x{factor}",
                                  args.camera_samples)
                results[factor][step] = result
                print(f"x{factor} {step}: N {result['n']:,}, {result['seconds']:.3f} s wall, "
                      f"{result['cpu_s']:.3f} s CPU, "
                      f"peak RSS {result['peak_rss_mb']:,.0f} MB (after imports "
                      f"{result['base_rss_mb']:,.0f} MB)", flush=True)
            saved.write_text(json.dumps(results[factor], indent=2))
        write_report(results, out, generate_s)
        print(f"bench_scale: wrote {out / 'scale.md'}, scale.json, scale.png")


if __name__ == "__main__":
    main()
