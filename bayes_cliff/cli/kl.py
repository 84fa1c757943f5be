"""``bayes-cliff kl``: per-cell KL divergence between two maps, saved as NetCDF (+ a heatmap)."""

from __future__ import annotations

import json

from bayes_cliff.cli import common

HELP = "KL divergence per cell between two CLiFF maps (Monte Carlo, exact densities)"


def add_arguments(p):
    p.add_argument("--map-p", required=True, help="map P (.csv reference format or .nc)")
    p.add_argument("--map-q", required=True, help="map Q (.csv or .nc)")
    common.add_map_format(p, help="layout of the CSV maps P and Q: auto (default, each by its column count), "
                          "reference or online")
    common.add_out(p, metavar="KL.nc", help="output NetCDF (.nc) with kl_pq, kl_qp, kl_sym and standard errors")
    p.add_argument("--plot", help="also draw a heatmap of KL(P‖Q) to this PNG")
    p.add_argument("--background", help="background image for the plot (occupancy .yaml or a dataset image)")
    p.add_argument("--samples", type=int, default=4000, help="Monte Carlo draws per cell (default 4000)")
    common.add_seed(p)
    common.add_json(p, help="print a one-line JSON summary")


def run(args) -> int:
    import jax

    from bayes_cliff.atomic import atomic_path
    from bayes_cliff.errors import SettingsError
    from bayes_cliff.maps import io as map_files
    from bayes_cliff.maps import kl

    if args.samples < 2:
        raise SettingsError("--samples must be at least 2")
    if not str(args.out).endswith(".nc"):
        raise SettingsError("--out must end in .nc (NetCDF)")
    p = map_files.read(args.map_p, map_format=args.map_format)
    q = map_files.read(args.map_q, map_format=args.map_format)
    ds = kl.kl_divergence(p, q, jax.random.key(args.seed), n_samples=args.samples)
    with atomic_path(args.out) as tmp:
        ds.to_netcdf(tmp, engine="h5netcdf")
    if args.plot:
        from bayes_cliff.plot import heatmap, save_figure

        background = None
        if args.background:
            from bayes_cliff.data.background import read_background

            background = read_background(args.background)
        ax = heatmap(ds, background=background, resolution=min(p.resolution, q.resolution))
        save_figure(ax.figure, args.plot)
    summary = {
        "kl_pq_mean": float(ds.kl_pq.mean()),
        "kl_qp_mean": float(ds.kl_qp.mean()),
        "kl_sym_mean": float(ds.kl_sym.mean()),
        **{k: ds.attrs[k] for k in ("cells_both", "cells_p_only", "cells_q_only")},
    }
    if args.json:
        print(json.dumps(summary))
    else:
        print(f"KL(P‖Q) mean {summary['kl_pq_mean']:.4f} nats, KL(Q‖P) {summary['kl_qp_mean']:.4f}, "
              f"symmetric {summary['kl_sym_mean']:.4f} over {summary['cells_both']} shared cells "
              f"({summary['cells_p_only']} only in P, {summary['cells_q_only']} only in Q) -> {args.out}")
    return 0
