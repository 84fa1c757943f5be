"""``bayes-cliff score``: mean log-likelihood of held-out observations under a map, and its coverage."""

from __future__ import annotations

import json

from bayes_cliff.cli import common
from bayes_cliff.errors import SettingsError
from bayes_cliff.maps.cells import MIN_SPEED

HELP = "mean log-likelihood per held-out observation (nats) under a map, over the observations it covers"


def add_arguments(parser) -> None:
    parser.add_argument("--map", required=True, metavar="MAP",
                        help="MAP.csv (reference 11 columns or online 10 columns) or MAP.nc")
    common.add_map_format(parser)
    common.add_dataset(parser)
    parser.add_argument("--radius", type=float, metavar="M",
                        help="an observation is covered by the nearest map location within this [m] (default: the "
                             "map's radius; for a CSV map, its grid spacing)")
    parser.add_argument("--min-speed", type=float, default=MIN_SPEED, metavar="V",
                        help=f"only moving samples (speed >= V m/s) are scored (default {MIN_SPEED:g})")
    common.add_json(parser, help="print one line of JSON: loglik_mean, n_obs, covered_share, loglik_mean_penalised "
                    "(all observations, an uncovered one under a broad fallback density), loglik_median, "
                    "n_below_minus20")


def run(args) -> int:
    from bayes_cliff.data.readers import read
    from bayes_cliff.maps.io import read as read_map
    from bayes_cliff.maps.score import score

    if args.radius is not None and not args.radius > 0:
        raise SettingsError(f"--radius must be > 0 m (got {args.radius})")
    cmap = read_map(args.map, map_format=args.map_format)
    tr = read(args.data, args.format)
    res = score(cmap, tr, radius=args.radius, min_speed=args.min_speed)
    if args.json:
        keys = ("loglik_mean", "n_obs", "covered_share", "loglik_mean_penalised", "loglik_median", "n_below_minus20")
        out = {k: res[k] for k in keys}
        for k in ("loglik_mean", "covered_share", "loglik_mean_penalised", "loglik_median"):
            out[k] = None if out[k] != out[k] else round(out[k], 6)
        print(json.dumps(out, separators=(",", ":")))
        return 0
    ll = "n/a (no covered observation)" if res["n_obs"] == 0 else f"{res['loglik_mean']:.4f} nats per observation"
    print(f"map       {args.map} ({cmap.n_locations} locations, {cmap.n_active_components()} components)")
    print(f"loglik    {ll}")
    print(f"covered   {res['n_obs']:,} of {res['n_total']:,} moving observations ({100 * res['covered_share']:.1f}%)")
    print(f"all       {res['loglik_mean_penalised']:.4f} nats per observation (uncovered ones under the fallback: "
          "uniform heading, half-normal speed sd 2 m/s)")
    print(f"median    {res['loglik_median']:.4f} nats; {res['n_below_minus20']:,} covered observation(s) "
          "below -20 nats")
    return 0
