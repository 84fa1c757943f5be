"""``bayes-cliff paper``: regenerate every figure and table of the paper's evaluation, and report.md."""

from __future__ import annotations

import sys

from bayes_cliff.cli import common

HELP = "regenerate every figure and table of the paper (ATC, or the synthetic scene without data) + report.md"


def add_arguments(parser) -> None:
    parser.add_argument("--quick", action="store_true",
                        help="small version (2 sizes, 2 draws, 20 s horizon, short LSTM/SVI/NUTS): a few minutes")
    common.add_out(parser, required=False, default="paper/build", metavar="FOLDER",
                   help="output folder (default: paper/build)")
    common.add_seed(parser, help="seed of every random step (default 0)")
    common.add_data(parser, required=False, metavar="FOLDER", help="folder holding atc/ (default: ../shared/data)")
    parser.add_argument("--stages", default=None,
                        help="comma-separated subset of: data_efficiency, lstm_curves, horizons, map_kl, uncertainty, "
                             "qualitative")
    parser.add_argument("--repetitions", type=int, default=None, help="override the number of draws per size")
    parser.add_argument("--no-cache", action="store_true", help="recompute everything (cache/ is neither read nor "
                                                                 "written)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bars")


def run(args) -> int:
    from analysis.runner import PaperSettings
    from analysis.runner import run as run_paper

    overrides = {"seed": args.seed}
    if args.repetitions is not None:
        overrides["repetitions"] = args.repetitions
    settings = PaperSettings.quick(**overrides) if args.quick else PaperSettings.full(**overrides)
    stages = None if not args.stages else [s.strip() for s in args.stages.split(",") if s.strip()]
    command = "bayes-cliff " + " ".join(sys.argv[1:]) if sys.argv and sys.argv[0].endswith("bayes-cliff") else \
        "bayes-cliff paper" + (" --quick" if args.quick else "") + f" --out {args.out}"
    result = run_paper(settings, args.out, data_dir=args.data, stages=stages, use_cache=not args.no_cache,
                       progress=not (args.no_progress or getattr(args, "quiet", False)), command=command)
    for r in result.records:
        print(f"{r.name:16s} {r.status:6s} {r.wall_s:8.1f} s  cache: {r.hits} reused, {r.misses} computed"
              + (f"  {r.error}" if r.error else ""), file=sys.stderr)
    print(f"report: {result.report}")
    return 0 if result.ok else 1
