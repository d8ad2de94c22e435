"""``stabledrive ckpt retire|merge|inspect|export|import``: train-retire, fixed-midpoint
construction, inspection, export, and import of upstream (SparseDrive) checkpoints.

Thin commands over `stabledrive.checkpoint`. Every input is read safely (weights only); a
failing command writes nothing, and an existing output is replaced only with ``--force``.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

from stabledrive.outputs import STDOUT, write_text


def register(subparsers: argparse._SubParsersAction) -> None:
    ckpt = subparsers.add_parser("ckpt", help="retire, merge, inspect or export checkpoints",
                                 description="Train-retire (drop the MSTS scaffold), fixed-"
                                             "midpoint merge and inspection of checkpoints.")
    sub = ckpt.add_subparsers(dest="ckpt_command", metavar="CKPT_COMMAND", required=True)

    retire_parser = sub.add_parser(
        "retire", help="drop the scaffold and training state: T1 -> T1-off",
        description="Drop exactly the scaffold tensors (and optimiser, scheduler and RNG "
                    "state) of an MSTS-trained checkpoint. The planner tensors are unchanged, "
                    "and the result is checked to load strict=True into the deployed planner.")
    retire_parser.add_argument("input", type=Path, metavar="IN",
                               help="MSTS-trained stabledrive checkpoint (T1) to retire")
    retire_parser.add_argument("--out", type=Path, required=True, metavar="OUT",
                               help="where to write the retired checkpoint (T1-off)")
    retire_parser.add_argument("--force", action="store_true", help="replace an existing OUT")
    retire_parser.set_defaults(func=run_retire)

    merge = sub.add_parser(
        "merge", help="fixed-midpoint merge: C = (1 - alpha) A + alpha B",
        description="Interpolate every name-, shape- and dtype-matched floating tensor of two "
                    "architecture-aligned checkpoints (StableDrive: A = T0, B = T1-off, "
                    "alpha = 0.5); equal non-floating buffers are copied; scaffold, optimiser "
                    "and scheduler state are excluded. Mismatched names, shapes or dtypes and "
                    "unequal integer buffers are an error naming them. Also reads plain, "
                    "mmengine-style and safetensors files.")
    merge.add_argument("a", type=Path, metavar="A",
                       help="first checkpoint, weight 1 - alpha (StableDrive: T0)")
    merge.add_argument("b", type=Path, metavar="B",
                       help="second checkpoint, weight alpha (StableDrive: T1-off)")
    merge.add_argument("--alpha", type=float, default=0.5, help="weight of B (default 0.5)")
    merge.add_argument("--out", type=Path, required=True, metavar="C",
                       help="where to write the merged checkpoint")
    merge.add_argument("--report", type=Path, default=None,
                       help="also write the merge report as JSON here")
    merge.add_argument("--force", action="store_true", help="replace an existing C")
    merge.set_defaults(func=run_merge)

    inspect = sub.add_parser("inspect", help="summarise a checkpoint",
                             description="Layout, stage, step, tensor and parameter counts of "
                                         "planner and scaffold, training state, config.")
    inspect.add_argument("path", type=Path, metavar="CKPT",
                         help="checkpoint to summarise (stabledrive, plain PyTorch, mmengine "
                              "or .safetensors)")
    inspect.add_argument("--json", action="store_true", help="print JSON")
    inspect.set_defaults(func=run_inspect)

    export = sub.add_parser(
        "export", help="write the model weights as a plain {'state_dict': ...} file",
        description="Read a stabledrive, plain PyTorch, mmengine (OpenMMLab 2.x) or "
                    "safetensors file safely and write only its model weights (the planner's "
                    "for a stabledrive checkpoint) as {'state_dict': name -> tensor}, which "
                    "torch.load(weights_only=True) and mmengine's load_checkpoint read; OUT "
                    "ending in .safetensors gets a safetensors file (pip install "
                    "'stabledrive[safetensors]').")
    export.add_argument("input", type=Path, metavar="IN",
                        help="checkpoint to export (stabledrive, plain PyTorch, mmengine or "
                             ".safetensors)")
    export.add_argument("--out", type=Path, required=True, metavar="OUT",
                        help="file to write: {'state_dict': ...} for torch.load, or a "
                             "safetensors file when it ends in .safetensors")
    export.add_argument("--force", action="store_true", help="replace an existing OUT")
    export.set_defaults(func=run_export)

    importer = sub.add_parser(
        "import", help="convert an upstream SparseDrive checkpoint into ours",
        description="Read an upstream SparseDrive (mmcv) checkpoint safely (weights only), map "
                    "every key onto our SparseDrive model and write a stabledrive checkpoint. "
                    "A file with unmapped, missing or mis-shaped keys is refused with one line "
                    "listing them.")
    importer.add_argument("input", type=Path, metavar="FILE", help="upstream .pth file")
    importer.add_argument("--from", dest="source", choices=["sparsedrive"], required=True,
                          help="the upstream codebase the file comes from")
    importer.add_argument("--variant", choices=["stage1", "stage2", "stage2-6s", "reduced"],
                          default=None,
                          help="the upstream config it was trained with (default: stage2 if "
                               "it has motion-planning weights, else stage1); stage2-6s loads "
                               "a 3 s stage-2 file into the 6 s model: every tensor of "
                               "matching shape, the rest re-initialised and listed")
    importer.add_argument("--out", type=Path, required=True, metavar="OUT",
                          help="where to write the stabledrive checkpoint")
    importer.add_argument("--force", action="store_true", help="replace an existing OUT")
    importer.set_defaults(func=run_import)


def _check_output(out: Path, inputs: list[Path], force: bool) -> None:
    for source in inputs:
        if source.exists() and out.exists() and out.resolve() == source.resolve():
            raise ValueError(f"--out {out} is an input; write to a new file")
    if out.exists() and not force:
        raise ValueError(f"--out {out} exists; pass --force to replace it")


def run_retire(args: argparse.Namespace) -> int:
    from stabledrive.checkpoint import CheckpointError, load_checkpoint, retire, save_checkpoint
    from stabledrive.models.loading import load_planner

    _check_output(args.out, [args.input], args.force)
    checkpoint = load_checkpoint(args.input)
    try:
        retired = retire(checkpoint)
    except CheckpointError as error:
        raise CheckpointError(f"{args.input}: {error}") from None
    # The deployed planner (oracle or camera) must load it strict=True; errors name the input.
    load_planner(args.input, ckpt=retired)
    save_checkpoint(args.out, retired)
    record = retired["extra"]["retire"]
    print(f"ckpt retire: {args.input} ({record['from_stage']}) -> {args.out}: dropped "
          f"{record['dropped'] or 'nothing'} ({record['scaffold_tensors']} scaffold tensors, "
          f"{record['scaffold_parameters']:,} elements); {len(retired['planner'])} planner "
          "tensors kept unchanged; loads strict=True into the deployed planner")
    return 0


def run_merge(args: argparse.Namespace) -> int:
    from stabledrive.checkpoint import merge_checkpoints

    _check_output(args.out, [args.a, args.b], args.force)
    report = merge_checkpoints(args.a, args.b, args.alpha, args.out)
    print(f"ckpt merge: C = (1 - {report.alpha:g}) * {args.a} + {report.alpha:g} * {args.b} "
          f"-> {args.out}")
    print(report.to_markdown(), end="")
    if args.report is not None:
        write_text(args.report, json.dumps(report.to_dict(), indent=2) + "\n")
        print(f"ckpt merge: report written to {args.report}")
    return 0


_LIST_SHOWN = 8


def _shortened(value: Any) -> Any:
    """Long name lists (a merge report's tensor names) as their length; --json shows them."""
    if isinstance(value, dict):
        return {key: _shortened(item) for key, item in value.items()}
    if isinstance(value, list) and len(value) > _LIST_SHOWN:
        return f"<{len(value)} entries>"
    return value


def _describe(summary: dict[str, Any]) -> str:
    lines = []
    for key, value in summary.items():
        if key in ("model_config", "extra") and value:
            value = json.dumps(_shortened(value), sort_keys=True)
        lines.append(f"{key:>20}: {value}")
    return "\n".join(lines)


def run_export(args: argparse.Namespace) -> int:
    from stabledrive.checkpoint.export import export_state_dict

    _check_output(args.out, [args.input], args.force)
    kind, count = export_state_dict(args.input, args.out)
    print(f"ckpt export: {args.input} ({kind.value}) -> {args.out}: {count} tensors",
          file=sys.stderr if str(args.out) == STDOUT else sys.stdout)  # "-": stdout is the file
    return 0


def run_import(args: argparse.Namespace) -> int:
    from stabledrive.checkpoint import save_checkpoint
    from stabledrive.models.sparsedrive.checkpoint_import import (SparseDriveVariant,
                                                                  import_sparsedrive)

    _check_output(args.out, [args.input], args.force)
    variant = None if args.variant is None else SparseDriveVariant(args.variant)
    payload = import_sparsedrive(args.input, variant)
    save_checkpoint(args.out, payload)
    record = payload["extra"]["import"]  # type: ignore[index]
    reinitialised = record["reinitialised"]
    shapes = (f"re-initialised {len(reinitialised)}: {', '.join(reinitialised)}"
              if reinitialised else "every key mapped with equal shapes")
    print(f"ckpt import: {args.input} ({args.source} {record['variant']}) -> {args.out}: "
          f"{record['num_tensors']} tensors, {shapes}")
    return 0


def run_inspect(args: argparse.Namespace) -> int:
    from stabledrive.checkpoint import inspect_checkpoint

    summary = inspect_checkpoint(args.path)
    print(json.dumps(summary, indent=2) if args.json else _describe(summary))
    return 0
