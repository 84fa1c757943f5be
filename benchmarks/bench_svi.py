"""Posterior map of the whole ATC training day (Laplace, the default, or SVI), and NUTS on a few of its cells.

    python benchmarks/bench_svi.py [--engine laplace|svi] [--steps 1000] [--draws 100] [--guide normal|lowrank]
                                   [--nuts-cells 4] [--chains 2] [--warmup 500] [--samples 500] [--no-nuts]
                                   [--save MAP.nc]

Prints the input sizes (tracks, observations, cells, padded rows), then
- EM (the initialisation): wall time;
- SVI over every cell at once: compile time, run time, ELBO at the start and end, and what the posterior says
  (median posterior sd of the headings and speeds; how it scales with the component's observations);
- NUTS on ``--nuts-cells`` cells spread over the range of cell sizes, ``--chains`` chains (in parallel when the
  host has the cores): wall time, largest R-hat and smallest bulk ESS over the used components, divergences,
  and the ratio of NUTS to SVI posterior sds for the same components.

Needs ``../shared/data/atc`` (the ATC 1 Hz training files). Not a timed test: the numbers depend on the machine
and its load (say so when you report them).
"""

from __future__ import annotations

import argparse
import os
import sys
import time
import warnings


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--engine", default="laplace", choices=("laplace", "svi"))
    p.add_argument("--steps", type=int, default=1000)
    p.add_argument("--draws", type=int, default=100)
    p.add_argument("--guide", default="normal", choices=("normal", "lowrank"))
    p.add_argument("--nuts-cells", type=int, default=4)
    p.add_argument("--chains", type=int, default=2)
    p.add_argument("--warmup", type=int, default=500)
    p.add_argument("--samples", type=int, default=500)
    p.add_argument("--no-nuts", action="store_true")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--save", default=None, help="write the posterior map here (.nc) for figures")
    args = p.parse_args(argv)

    import numpyro

    numpyro.set_host_device_count(max(args.chains, 1))  # before JAX starts: one CPU device per chain
    import dataclasses

    import arviz as az
    import jax
    import numpy as np

    from bayes_cliff.data.paths import shared_data_dir
    from bayes_cliff.data.readers import read
    from bayes_cliff.maps.fit import GridSettings, cells_of
    from bayes_cliff.maps.laplace import fit_laplace
    from bayes_cliff.maps.nuts import compare_sd, fit_nuts, mixing, sd_agreement
    from bayes_cliff.maps.posterior import centre_angles
    from bayes_cliff.maps.priors import Priors
    from bayes_cliff.maps.select import fit_selected
    from bayes_cliff.maps.svi import fit_svi, make_buckets

    data = shared_data_dir() / "atc"
    pattern = str(data / "atc-1024-*_train.csv")
    if not data.is_dir() or not list(data.glob("atc-1024-*_train.csv")):
        print(f"ATC training files not found at {pattern}; nothing to benchmark")
        return 0
    key = jax.random.key(args.seed)
    k_em, k_svi, k_nuts = jax.random.split(key, 3)
    priors = dataclasses.replace(Priors(), n_components=5)  # the default fit: BIC over K_max = 5 slots
    print(f"devices: {jax.local_device_count()} x {jax.devices()[0].platform}, cores: {os.cpu_count()}")

    t = time.perf_counter()
    tr = read(pattern, format="atc-1hz")
    cells = cells_of(tr, GridSettings())
    print(f"ATC train: {tr.n_people} tracks, {tr.n_rows} rows; grid 1 m: {cells.n_cells} cells, "
          f"{int(cells.counts.sum())} (cell, observation) pairs, counts median {int(np.median(cells.counts))}, "
          f"max {int(cells.counts.max())} ({time.perf_counter() - t:.1f} s)")
    rows = make_buckets(cells)[0]
    print(f"SVI layout: {rows.mask.shape[0]} rows x {rows.mask.shape[1]} observations "
          f"({rows.mask.size} slots, {rows.mask.mean():.0%} used)")

    t = time.perf_counter()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        em = fit_selected(cells, priors, k_em, progress=False)
    print(f"EM (BIC, K_max 5): {time.perf_counter() - t:.1f} s, {em.n_locations} locations, "
          f"{em.n_active_components()} components")
    if em.n_locations != cells.n_cells:  # EM dropped a cell whose fit was not finite
        have = {tuple(c) for c in np.asarray(em.centres, np.float64).round(4).tolist()}
        keep = [i for i, c in enumerate(np.asarray(cells.centres, np.float32).astype(np.float64).round(4).tolist())
                if tuple(c) in have]
        cells = cells.take(np.asarray(keep))

    t, cpu = time.perf_counter(), time.process_time()
    if args.engine == "laplace":
        post, linfo = fit_laplace(cells, em, priors, k_svi, num_draws=args.draws, return_info=True, progress=True)
        print(f"Laplace ({args.draws} draws): {time.perf_counter() - t:.1f} s wall, {time.process_time() - cpu:.1f} s "
              f"CPU, load {os.getloadavg()[0]:.1f}; {linfo}")
    else:
        post, info = fit_svi(cells, em, priors, k_svi, steps=args.steps, num_draws=args.draws, guide=args.guide,
                             return_info=True, progress=True)
    total = time.perf_counter() - t
    mask = np.asarray(post.fitted().mask[0])  # the fitted components (prior-only slots left out)
    th = centre_angles(np.asarray(post.means[..., 0]), sample_axes=(0,))
    sd_t, sd_r = th.std(0)[mask], np.asarray(post.means[..., 1]).std(0)[mask]
    n_k = (np.asarray(post.weights).mean(0) * np.asarray(cells.counts)[:, None])[mask]
    slope_t = np.polyfit(np.log(n_k), np.log(sd_t), 1)[0]
    slope_r = np.polyfit(np.log(n_k), np.log(sd_r), 1)[0]
    if args.engine == "svi":
        print(f"SVI ({args.guide}, {args.steps} steps, {args.draws} draws): total {total:.1f} s = compile "
              f"{info.compile_s:.1f} s + run {info.run_s:.1f} s ({1e3 * info.run_s / max(args.steps, 1):.0f} "
              f"ms/step); ELBO loss {info.losses[:10].mean():.6g} -> {info.losses[-10:].mean():.6g}")
    print(f"  posterior map: {post.n_draws} draws x {post.n_locations} locations, {int(mask.sum())} components; "
          f"median posterior sd: heading {np.median(sd_t):.4f} rad, speed {np.median(sd_r):.4f} m/s; "
          f"log sd vs log n_k slopes: {slope_t:.2f} (heading), {slope_r:.2f} (speed) (1/sqrt(n): -0.5)")

    if args.save:
        from bayes_cliff.maps.io import write

        write(post, args.save)
    if args.no_nuts:
        return 0
    order = np.argsort(cells.counts)
    pick = order[(np.linspace(0.3, 0.97, args.nuts_cells) * (len(order) - 1)).astype(int)]
    t = time.perf_counter()
    from bayes_cliff.maps.laplace import PER_PERSON, effective_counts

    # the Laplace map counts evidence by people: NUTS samples the same power posterior (SVI: rows independent)
    scale = effective_counts(cells, PER_PERSON)[1][pick] if args.engine == "laplace" else None
    dt = fit_nuts(cells, pick, priors, k_nuts, num_warmup=args.warmup, num_samples=args.samples,
                  num_chains=args.chains, init=em, scale=scale)
    wall = time.perf_counter() - t
    active = dt["constant_data"]["active"]
    rhat = az.rhat(dt, var_names=["mu_theta", "mu_rho", "weights"])
    ess = az.ess(dt, var_names=["mu_theta", "mu_rho", "weights"])
    worst_rhat = max(float(rhat[v].where(active).max()) for v in ("mu_theta", "mu_rho", "weights"))
    least_ess = min(float(ess[v].where(active).min()) for v in ("mu_theta", "mu_rho", "weights"))
    div = int(dt["sample_stats"]["diverging"].sum())
    print(f"NUTS: cells {pick.tolist()} with {cells.counts[pick].tolist()} observations, {args.chains} chains x "
          f"({args.warmup} warmup + {args.samples} draws): {wall:.1f} s; max R-hat {worst_rhat:.3f}, "
          f"min bulk ESS {least_ess:.0f}, {div} divergences")
    print(f"  mixing (relabelled draws, active slots): {mixing(dt)}")
    table = compare_sd(dt, post, pick)
    print(f"  posterior map sd / NUTS sd: {sd_agreement(table)}")
    print(table.round(4).to_string(index=False))
    print(az.summary(dt, var_names=["mu_theta", "mu_rho", "weights"], kind="all").dropna().to_string())
    return 0


if __name__ == "__main__":
    sys.exit(main())
