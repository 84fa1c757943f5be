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
    parser.add_argument("--engine", choices=("em", "svi"), help="em: MAP point map (default); svi: posterior map")
    common.add_seed(parser)
    parser.add_argument("--quiet", action="store_true", help="no progress bar")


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
    tr = read(args.data, args.format)
    cmap = fit(
        tr, resolution=args.resolution, radius=args.radius, engine=args.engine, key=jax.random.key(args.seed),
        config=args.model, progress=not args.quiet,
    )
    if cmap.n_locations == 0:
        need = (config.grid if config else GridSettings()).min_count
        raise InputError(str(args.data), f"no grid cell has at least {need} moving observations; nothing to write")
    write(cmap, out)
    kind = "posterior map" if cmap.n_draws is not None else "map"
    extra = f", {cmap.n_draws} draws" if cmap.n_draws is not None else ""
    print(f"wrote {kind} {out}: {cmap.n_locations} locations, {cmap.n_active_components()} components{extra} "
          f"(resolution {cmap.resolution:g} m, radius {cmap.radius:g} m)")
    return 0
