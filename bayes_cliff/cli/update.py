"""``bayes-cliff update``: update a map with new data from the sufficient statistics its NetCDF file carries."""

from __future__ import annotations

from pathlib import Path

from bayes_cliff.cli import common
from bayes_cliff.errors import SettingsError

HELP = "update a map (MAP.nc from fit or update) with new data: stepwise EM from its sufficient statistics"


def add_arguments(parser) -> None:
    parser.add_argument("--map", required=True, metavar="OLD.nc", help="map with statistics (fit/update --out X.nc)")
    common.add_dataset(parser, help="the new data: a file or a quoted glob of files")
    common.add_out(parser, metavar="NEW.nc", help="the updated map (NetCDF, with its statistics)")
    parser.add_argument("--decay", type=float, metavar="D", help="forgetting factor in (0, 1] applied to the data "
                        "seen before (default: bayes_cliff.maps.update.DEFAULT_DECAY)")
    parser.add_argument("--model", metavar="TOML", help="model configuration ([grid] min_count, [priors], [fit])")
    parser.add_argument("--resolution", type=float, metavar="M", help="the new data's grid spacing [m]: must be the "
                        "map's (a check)")
    common.add_seed(parser)


def run(args) -> int:
    from bayes_cliff.data.readers import read
    from bayes_cliff.maps.fit import settings
    from bayes_cliff.maps.io import read_online, write
    from bayes_cliff.maps.update import DEFAULT_DECAY, update

    out = Path(args.out)
    if out.suffix.lower() not in (".nc", ".netcdf"):
        raise SettingsError(f"--out {out}: an updated map is written as NetCDF (.nc), which keeps its statistics")
    decay = DEFAULT_DECAY if args.decay is None else args.decay
    if not 0 < decay <= 1:
        raise SettingsError(f"--decay must be in (0, 1] (got {decay})")
    if args.model:
        settings(args.model)
    old = read_online(args.map)
    tr = read(args.data, args.format)
    import jax

    new = update(old, tr, decay=decay, key=jax.random.key(args.seed), config=args.model, resolution=args.resolution,
                 progress=not getattr(args, "quiet", False))
    write(new, out)
    if new is old:
        print(f"the new data add nothing to any cell: wrote {out} unchanged ({new.map.n_locations} locations)")
        return 0
    print(f"wrote map {out}: {new.map.n_locations} locations (was {old.map.n_locations}), "
          f"{new.map.n_active_components()} components, update {new.stats.updates}, decay {decay:g}")
    return 0
