"""``bayes-cliff diagnose``: NUTS on a few cells of a map's data, compared with the map's posterior (ArviZ).

The cells are drawn (``--seed``) to span sparse and dense ones (:func:`bayes_cliff.maps.nuts.pick_cells`); NUTS
runs on the model restricted to the map's components with each cell's likelihood raised to the power s = n_eff / n
(evidence counted by people, ``--per-person``, as the default Laplace map counts it: both describe the same
posterior), one chain per (cell, chain) vmapped, every chain started at the map, and every draw relabelled to the
map's components by whole components (:mod:`bayes_cliff.maps.relabel`), as the map's own draws are. Cells whose
chains did not mix (an R-hat above 1.01) are rerun once with replica exchange (``--tempering``) and optionally
longer (``--rerun-length``; :func:`bayes_cliff.maps.nuts.fit_nuts_rerun`). Written to ``--out DIR``:
``diagnose.nc`` (the NUTS DataTree, with a group ``comparison``: per component the NUTS and map posterior sd of μθ
and μρ) and ``diagnose.png`` (map sd against NUTS sd per component). A point map (no draws) gets the NUTS-only
diagnostics: the sd ratios are null, and a warning says so.
"""

from __future__ import annotations

import json
import warnings
from pathlib import Path

from bayes_cliff.cli import common
from bayes_cliff.errors import DataWarning, InputError, SettingsError

#: default ``--rerun-length`` (1: the rerun of a cell that did not mix is as long as the plain run) and
#: ``--tempering`` (the replica-exchange ladder :data:`bayes_cliff.maps.nuts.LADDER`): docs/bayesian-maps.md
RERUN_LENGTH = 1
TEMPERING = "1,0.6,0.36,0.22"

HELP = "NUTS on a few cells of the map's data vs the map's posterior: R-hat, ESS, posterior sd ratios (ArviZ)"


def add_arguments(parser) -> None:
    parser.add_argument("--map", required=True, metavar="MAP", help="MAP.nc (a posterior map) or a point map")
    common.add_map_format(parser)
    common.add_dataset(parser, help="the tracks the map was fitted to (a file or a quoted glob)")
    parser.add_argument("--cells", type=int, default=6, metavar="N", help="cells to run NUTS on (default 6)")
    parser.add_argument("--heldout", metavar="PATH", help="held-out tracks (same format): posterior-predictive "
                        "90%% coverage of their velocities (ppc_cover90)")
    parser.add_argument("--warmup", type=int, default=1000, metavar="N", help="NUTS warm-up steps (default 1000)")
    parser.add_argument("--samples", type=int, default=1000, metavar="N", help="NUTS draws per chain (default 1000)")
    parser.add_argument("--chains", type=int, default=4, metavar="N", help="NUTS chains per cell (default 4)")
    parser.add_argument("--per-person", type=float, default=None, metavar="P",
                        help="count each cell's evidence as P observations per person, as the map's posterior does "
                        "(default: the Laplace map's default, 1; 0: rows independent)")
    parser.add_argument("--rerun-length", type=int, default=RERUN_LENGTH, metavar="L",
                        help="rerun the cells whose NUTS did not mix (an R-hat above 1.01) once with twice the "
                        f"warm-up and L times the draws, thinned by L (default {RERUN_LENGTH}: no longer)")
    parser.add_argument("--tempering", default=TEMPERING, metavar="B,B,..",
                        help="inverse temperatures of replica exchange for that rerun, 1 first and decreasing "
                        f"(default {TEMPERING}: 4x its cost; 1: none, and with --rerun-length 1 no rerun)")
    parser.add_argument("--model", metavar="TOML", help="model configuration the map was fitted with ([priors])")
    common.add_seed(parser)
    common.add_json(parser, help="print one line of JSON: cells, share_r_hat_ok, ess_bulk_min, sd_ratio_median, "
                    "sd_ratio_within_1_5 (and ppc_cover90 with --heldout)")
    common.add_out(parser, metavar="DIR", required=False, help="folder for diagnose.nc and diagnose.png")


def _check(args) -> None:
    for name in ("cells", "warmup", "samples", "chains", "rerun_length"):
        if getattr(args, name) < 1:
            raise SettingsError(f"--{name.replace('_', '-')} must be >= 1 (got {getattr(args, name)})")
    try:
        args.ladder = tuple(float(b) for b in str(args.tempering).split(","))
    except ValueError:
        raise SettingsError(f"--tempering must be comma-separated numbers, got {args.tempering!r}") from None
    from bayes_cliff.maps.nuts import check_temperatures

    try:
        check_temperatures(args.ladder)
    except SettingsError as err:
        raise SettingsError(f"--tempering: {err}") from None
    if args.per_person is not None and not args.per_person >= 0:
        raise SettingsError(f"--per-person must be >= 0 (got {args.per_person})")
    if args.out and Path(args.out).exists() and not Path(args.out).is_dir():
        raise SettingsError(f"--out {args.out}: exists and is not a folder")


def _ppc_cover90(cmap, path: str, fmt: str, key) -> tuple[float, int]:
    """Share of held-out moving velocities inside their cell's 90 % posterior-predictive HDR, and their count."""
    import numpy as np

    from bayes_cliff.angles import wrap_positive
    from bayes_cliff.data.readers import read
    from bayes_cliff.evaluation import calibration
    from bayes_cliff.maps.cells import MIN_SPEED

    o = read(path, fmt).observations()
    moving = np.asarray(o["speed"]) >= MIN_SPEED
    cell = calibration.nearest_cell(cmap, np.asarray(o["x"])[moving], np.asarray(o["y"])[moving], cmap.radius)
    values = np.c_[wrap_positive(np.asarray(o["heading"])[moving]), np.asarray(o["speed"])[moving]]
    inside = cell >= 0
    if not inside.any():
        raise InputError(str(path), "no held-out moving observation falls within the map's radius of a location")
    _, u = calibration.velocity_levels(cmap, cell[inside], values[inside], key)
    return float(calibration.coverage(u, [0.9])[0]), int(inside.sum())


def _figure(table, path: Path) -> None:
    import matplotlib.pyplot as plt
    import numpy as np

    from bayes_cliff.plot.style import save_figure

    fig, axes = plt.subplots(1, 2, figsize=(8.4, 4.0))
    for ax, var, unit in ((axes[0], "theta", "rad"), (axes[1], "rho", "m/s")):
        x = table[f"nuts_{var}_sd"].to_numpy()
        if f"map_{var}_sd" in table:
            y = table[f"map_{var}_sd"].to_numpy()
            lo, hi = np.nanmin(np.r_[x, y, 1e-3]), np.nanmax(np.r_[x, y, 1e-2])
            grid = np.array([lo * 0.8, hi * 1.25])
            ax.fill_between(grid, grid / 1.5, grid * 1.5, color="0.9", label="within ×1.5")
            ax.plot(grid, grid, color="0.5", lw=1)
            sc = ax.scatter(x, y, c=np.log10(table["count"]), cmap="viridis", s=24, zorder=3)
            ax.set_xscale("log")
            ax.set_yscale("log")
            ax.set_ylabel(f"map posterior sd of μ{'θ' if var == 'theta' else 'ρ'} [{unit}]")
            fig.colorbar(sc, ax=ax, label="log10 observations in the cell")
        else:
            ax.bar(np.arange(len(x)), x)
            ax.set_ylabel(f"NUTS posterior sd [{unit}] (the map has no draws)")
        ax.set_xlabel(f"NUTS posterior sd of μ{'θ' if var == 'theta' else 'ρ'} [{unit}]")
    axes[0].legend(loc="upper left", fontsize=8)
    fig.suptitle("Map posterior vs NUTS, per component of the diagnosed cells", fontsize=10)
    fig.tight_layout()
    save_figure(fig, path)


def _write(out: Path, dt, table) -> None:
    import xarray as xr

    from bayes_cliff.atomic import atomic_path

    out.mkdir(parents=True, exist_ok=True)
    dt = dt.copy()
    dt["comparison"] = xr.Dataset.from_dataframe(table.reset_index(drop=True).rename_axis("row"))
    with atomic_path(out / "diagnose.nc") as tmp:
        dt.to_netcdf(tmp, engine="h5netcdf")
    _figure(table, out / "diagnose.png")


def _cells(args, cmap):
    """The map's cells gathered from ``--data`` (same grid), in the map's order, and the priors of the fit."""
    import dataclasses

    from bayes_cliff.data.readers import read
    from bayes_cliff.maps.fit import cells_of, settings
    from bayes_cliff.maps.posterior import cells_for_map

    s = settings(args.model) if args.model else settings(None)
    grid = dataclasses.replace(s.grid, resolution=float(cmap.resolution), radius=float(cmap.radius))
    try:
        cells = cells_for_map(cells_of(read(args.data, args.format), grid), cmap)
    except ValueError as err:
        raise InputError(str(args.data), f"these tracks do not give the map's cells: {err}") from None
    return cells, dataclasses.replace(s.priors, n_components=int(cmap.n_components))


def diagnose(args) -> dict:
    """The diagnostics as a dict (JSON keys), writing ``--out`` when given."""
    import jax
    import numpy as np

    from bayes_cliff.maps import laplace, nuts
    from bayes_cliff.maps.io import read as read_map

    cmap = read_map(args.map, map_format=args.map_format)
    if cmap.n_locations == 0:
        raise InputError(str(args.map), "the map has no location")
    if not cmap.is_posterior:
        warnings.warn(f"{args.map} is a point map (no posterior draws): NUTS-only diagnostics, sd ratios are null",
                      DataWarning, stacklevel=2)
    cells, priors = _cells(args, cmap)
    k_pick, k_nuts, k_ppc = jax.random.split(jax.random.key(args.seed), 3)
    idx = nuts.pick_cells(cells.counts, args.cells, k_pick)
    per_person = laplace.PER_PERSON if args.per_person is None else (args.per_person or None)
    _, scale = laplace.effective_counts(cells, per_person)
    dt = nuts.fit_nuts_rerun(cells, idx, priors, k_nuts, temperatures=getattr(args, "ladder", nuts.LADDER),
                             longer=getattr(args, "rerun_length", RERUN_LENGTH), num_warmup=args.warmup,
                             num_samples=args.samples, num_chains=args.chains, init=cmap, scale=scale[idx],
                             progress_bar=not getattr(args, "quiet", False))
    table = nuts.compare_sd(dt, cmap if cmap.is_posterior else None, idx)
    mix, agree = nuts.mixing(dt), nuts.sd_agreement(table)
    res = {"cells": [int(i) for i in idx], "counts": [int(c) for c in np.asarray(cells.counts)[idx]],
           "n_params": mix["n_params"], "share_r_hat_ok": mix["share_r_hat_ok"], "r_hat_max": mix["r_hat_max"],
           "ess_bulk_min": mix["ess_bulk_min"], "share_ess_ok": mix["share_ess_ok"], **agree,
           "map_posterior": bool(cmap.is_posterior), "relabelled_draws": int(dt["posterior"].attrs["relabelled_draws"]),
           "divergences": int(np.asarray(dt["sample_stats"]["diverging"]).sum()),
           "likelihood_power": [round(float(v), 4) for v in scale[idx]],
           "rerun_cells": list(dt["posterior"].attrs.get("rerun_cells", [])),
           "swap_accept": list(dt["posterior"].attrs.get("swap_accept", []))}
    if args.heldout:
        res["ppc_cover90"], res["ppc_n_obs"] = _ppc_cover90(cmap, args.heldout, args.format, k_ppc)
    if args.out:
        _write(Path(args.out), dt, table)
    return res


def run(args) -> int:
    import math

    _check(args)
    res = diagnose(args)
    clean = {k: (None if isinstance(v, float) and not math.isfinite(v) else round(v, 6) if isinstance(v, float)
                 else v) for k, v in res.items()}
    if args.json:
        print(json.dumps(clean, separators=(",", ":")))
        return 0
    print(f"cells     {clean['cells']} ({clean['counts']} observations)")
    print(f"mixing    R-hat <= 1.01 on {clean['share_r_hat_ok']} of {clean['n_params']} parameters (max "
          f"{clean['r_hat_max']}); bulk ESS min {clean['ess_bulk_min']}; {clean['divergences']} divergences")
    if clean["rerun_cells"]:
        print(f"rerun     cells {clean['rerun_cells']} did not mix and were rerun (--rerun-length, --tempering; "
              f"swap acceptance {clean['swap_accept']})")
    print(f"posterior map sd / NUTS sd: median {clean['sd_ratio_median']}, within x1.5: "
          f"{clean['sd_ratio_within_1_5']}" + ("" if clean["map_posterior"] else " (point map: no draws)"))
    if "ppc_cover90" in clean:
        print(f"held-out  {clean['ppc_cover90']} of {clean['ppc_n_obs']:,} velocities inside the 90% predictive HDR")
    return 0
