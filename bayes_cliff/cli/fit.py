"""``bayes-cliff fit``: build a CLiFF map from a dataset (EM = MAP point map, SVI = posterior map)."""

from __future__ import annotations

from pathlib import Path

import jax

from bayes_cliff.cli import common
from bayes_cliff.errors import InputError, SettingsError

HELP = "fit a CLiFF map (per-cell semi-wrapped Gaussian mixtures) to a dataset; writes MAP.csv or MAP.nc"


def add_arguments(parser) -> None:
    common.add_dataset(parser)
    common.add_out(parser, metavar="MAP", help="MAP.csv (reference 11 columns) or MAP.nc")
    parser.add_argument("--model", metavar="TOML", help="model configuration ([grid], [priors], [fit] tables)")
    parser.add_argument("--resolution", type=float, metavar="M", help="grid spacing [m] (default 1.0)")
    parser.add_argument("--radius", type=float, metavar="M", help="gathering radius [m] (default: the resolution)")
    parser.add_argument("--engine", choices=("em", "svi", "laplace"),
                        help="em: MAP point map (default); laplace: posterior map from EM's MAP (draws: "
                        "--covariance, by default blocked Gibbs); svi: posterior map (mean-field SVI)")
    parser.add_argument("--covariance", choices=("conjugate", "laplace", "gibbs"),
                        help="with --engine laplace: how the posterior draws are made (default: the model's [fit] "
                        "covariance, else gibbs): gibbs samples every observation's component and winding "
                        "(blocked Gibbs from EM's MAP); conjugate: (mu, Sigma) at EM's responsibilities; laplace: "
                        "all from the Laplace normal at the MAP")
    common.add_seed(parser)
    scale = parser.add_argument_group("large data (EM; docs/scaling.md)")
    scale.add_argument("--stream", action="store_true", help="read the files one at a time, memory bounded by the "
                       "map (automatic above 1 GB of input)")
    scale.add_argument("--chunk-rows", type=int, metavar="N", help="rows gathered at once when streaming")
    scale.add_argument("--dask", action="store_true", help="run the streamed fit on Dask workers")
    scale.add_argument("--workers", type=int, metavar="N", help="with --dask: local worker processes (default: cores)")
    scale.add_argument("--scheduler", metavar="ADDRESS", help="with --dask: an existing cluster's scheduler")


def run(args) -> int:
    from bayes_cliff.data.readers import read
    from bayes_cliff.maps.fit import GridSettings, fit, settings
    from bayes_cliff.maps.io import write

    out = Path(args.out)
    if out.suffix.lower() not in (".csv", ".nc", ".netcdf"):
        raise SettingsError(f"--out {out}: map files end in .csv (reference format) or .nc (NetCDF)")
    for name in ("resolution", "radius"):
        value = getattr(args, name)
        if value is not None and not value > 0:
            raise SettingsError(f"--{name} must be > 0 m (got {value})")
    config = settings(args.model) if args.model else None  # validate the model file before reading data
    model = args.model
    if getattr(args, "covariance", None) is not None:
        engine = args.engine or (config.fit.engine if config else "em")
        if engine != "laplace":
            raise SettingsError(f"--covariance is an option of the posterior map: it needs --engine laplace "
                                f"(the engine is {engine})")
        from bayes_cliff import config as config_mod

        model = config_mod.load(args.model)
        model["fit"] = {**model.get("fit", {}), "covariance": args.covariance}
    from bayes_cliff.maps.distributed import fit_command

    cmap = fit_command(args, config)
    if cmap is None:  # in memory
        tr = read(args.data, args.format)
        cmap = fit(
            tr, resolution=args.resolution, radius=args.radius, engine=args.engine, key=jax.random.key(args.seed),
            config=model, progress=not getattr(args, "quiet", False),
            return_stats=out.suffix.lower() != ".csv" and (args.engine or (config.fit.engine if config else "em"))
            == "em",
        )
    online, cmap = (cmap, cmap.map) if hasattr(cmap, "stats") else (None, cmap)
    if cmap.n_locations == 0:
        need = (config.grid if config else GridSettings()).min_count
        raise InputError(str(args.data), f"no grid cell has at least {need} moving observations; nothing to write")
    write(online if online is not None else cmap, out)
    kind = "posterior map" if cmap.n_draws is not None else "map"
    extra = f", {cmap.n_draws} draws" if cmap.n_draws is not None else ""
    if getattr(cmap, "prior_only", None) is not None:  # the posterior's empty slots: mass, not components
        extra += f", {int(cmap.prior_only.sum())} prior-only slots"
    print(f"wrote {kind} {out}: {cmap.n_locations} locations, {cmap.n_active_components()} components{extra} "
          f"(resolution {cmap.resolution:g} m, radius {cmap.radius:g} m)")
    return 0
