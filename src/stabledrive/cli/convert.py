"""``stabledrive convert-results``: a SparseDrive/MomAD results pickle as our predictions .npz."""

from __future__ import annotations

import argparse
from pathlib import Path

from stabledrive.evaluation.upstream import (UPSTREAM_FORMATS, check_against_cache,
                                             check_upstream_plans, load_upstream_plans,
                                             write_plans_npz)

DESCRIPTION = """\
Read the results pickle that SparseDrive's or MomAD's tools/test.py writes (--out, or
work_dir/results.pkl) together with the infos pickle it ran on, and write the selected plans
(final_planning, LIDAR_TOP frame, x right, y forward, metres) as a predictions .npz for
`stabledrive eval --predictions`: sample_tokens (N,) and plans (N, T, 2), T = the model's
ego_fut_ts (6 for a 3 s model, 12 for a 6 s one). Results are matched to the infos' samples in
timestamp order, as the upstream dataset orders them. Both pickles are read without running any
code from them: only containers, numpy arrays and torch tensors are accepted. The plans go
through eval's frame and plausibility check first (against the infos' GT futures, or the
--cache's when the infos carry none): plans that look x/y swapped, mirrored, rotated, global or
implausible are refused, and --no-sanity converts them anyway.
"""


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "convert-results", help="SparseDrive/MomAD results pickle -> predictions .npz",
        description=DESCRIPTION, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("results", type=Path, metavar="RESULTS.pkl",
                        help="the results pickle of the upstream test script")
    parser.add_argument("--format", required=True, choices=UPSTREAM_FORMATS,
                        help="which code base wrote it (the file structure is the same)")
    parser.add_argument("--infos", type=Path, required=True, metavar="INFOS.pkl",
                        help="the infos pickle of the test run (the config's ann_file)")
    parser.add_argument("--cache", type=Path, default=None,
                        help="optional planning cache: refuse infos whose GT futures disagree "
                             "with it (another dataroot or frame)")
    parser.add_argument("--out", type=Path, required=True, metavar="PLANS.npz",
                        help="predictions file to write (.npz)")
    parser.add_argument("--no-sanity", action="store_true",
                        help="convert plans that look like another frame (x/y swapped, "
                             "mirrored, rotated, global) or hold implausible values; refused "
                             "by default")
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    upstream = load_upstream_plans(args.results, args.infos, args.format)
    cache = None
    if args.cache is not None:
        from stabledrive.data.cache import PlanningCache

        cache = PlanningCache.open(args.cache)
        check_against_cache(upstream, cache)
    checked = ("frame check skipped (--no-sanity)" if args.no_sanity else
               check_upstream_plans(upstream, str(args.results), cache))
    out = write_plans_npz(args.out, upstream.sample_tokens, upstream.plans)
    print(f"convert-results: {len(upstream.sample_tokens)} plans of {upstream.plans.shape[1]} "
          f"steps ({args.format}), {checked} -> {out}")
    return 0
