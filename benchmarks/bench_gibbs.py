"""The blocked Gibbs posterior map (``fit_laplace(covariance="gibbs")``) of the whole ATC training day, and its
speed against a plain-loop twin on a few cells.

    python benchmarks/bench_gibbs.py [--draws 100] [--burn-in N] [--thin N] [--loop-cells 20] [--loop-sweeps 5]
                                     [--no-full]

Prints the input sizes (tracks, observations, cells, rows), then
- EM (BIC, the point map the chain starts from): wall and CPU time;
- the Gibbs map over every cell at once, first call (compiles) and second call: wall and CPU time, sweeps,
  acceptance of the exact power-posterior step, draws relabelled;
- per sweep on ``--loop-cells`` cells: the vectorised sweep (``gibbs.sweep``, jitted) against
  :func:`loop_sweep`, the same sweep written as Python/NumPy loops over cells and observations, and the ratio.

Needs ``../shared/data/atc``. Not a timed test: the numbers depend on the machine and its load (reported).
"""

from __future__ import annotations

import argparse
import os
import time
import warnings

import numpy as np


def _log_terms(x, w, mu, cov, windings: int):
    """(K, 2W + 1) log w_k N((θ + 2πj, ρ) | μ_k, Σ_k) of one observation x, and its θ residuals (plain NumPy)."""
    out, res = [], []
    for k in range(len(w)):
        s_tt, s_tr, s_rr = cov[k, 0, 0], cov[k, 0, 1], cov[k, 1, 1]
        beta = s_tr / s_rr
        var_c = s_tt - s_tr * beta
        dr = x[1] - mu[k, 1]
        shift = beta * dr
        d0 = shift + (x[0] - mu[k, 0] - shift + np.pi) % (2 * np.pi) - np.pi
        row, rr = [], []
        for j in range(-windings, windings + 1):
            e = d0 + 2 * np.pi * j - shift
            row.append(np.log(w[k]) - np.log(2 * np.pi) - 0.5 * np.log(s_rr * var_c) - 0.5 * dr * dr / s_rr
                       - 0.5 * e * e / var_c)
            rr.append((d0 + 2 * np.pi * j, dr))
        out.append(row)
        res.append(rr)
    return np.asarray(out), res


def loop_sweep(values, w, mu, cov, rng, priors, windings: int = 2):
    """One plain blocked Gibbs sweep (s = 1) of one cell: loops over observations and components (the twin of
    ``gibbs.sweep(..., power="composite")``). Returns (w, μ, Σ)."""
    from scipy.stats import invwishart

    k = len(w)
    n, s1, s2 = np.zeros(k), np.zeros((k, 2)), np.zeros((k, 2, 2))
    for x in values:
        lt, res = _log_terms(x, w, mu, cov, windings)
        p = np.exp(lt - lt.max()).ravel()
        idx = rng.choice(len(p), p=p / p.sum())
        z, j = divmod(idx, 2 * windings + 1)
        d = np.asarray(res[z][j])
        n[z] += 1
        s1[z] += d
        s2[z] += np.outer(d, d)
    w = rng.dirichlet(priors.dirichlet_alpha + n)
    psi = np.asarray(priors.psi())
    mu, cov = mu.copy(), cov.copy()
    for c in range(k):
        cov[c] = invwishart(df=priors.cov_df + n[c], scale=psi + s2[c]).rvs(random_state=rng)
        prec = np.linalg.inv(cov[c])
        a = n[c] * prec + np.diag([0.0, 1.0 / priors.speed_sd**2])
        b = prec @ s1[c] + np.array([0.0, (priors.speed_mean - mu[c, 1]) / priors.speed_sd**2])
        if n[c] == 0:
            mu[c] = [rng.uniform(0, 2 * np.pi), abs(rng.normal(priors.speed_mean, priors.speed_sd))]
            continue
        v = np.linalg.inv(a)
        d = rng.multivariate_normal(v @ b, v)
        mu[c] = [(mu[c, 0] + d[0]) % (2 * np.pi), max(mu[c, 1] + d[1], 1e-3)]
    return w, mu, cov


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--draws", type=int, default=100)
    p.add_argument("--burn-in", type=int, default=None)
    p.add_argument("--thin", type=int, default=None)
    p.add_argument("--loop-cells", type=int, default=20)
    p.add_argument("--loop-sweeps", type=int, default=5)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--no-full", action="store_true", help="only the per-sweep ratio (EM still runs once)")
    args = p.parse_args(argv)
    warnings.simplefilter("ignore")
    import dataclasses
    import inspect

    import jax
    import jax.numpy as jnp

    from bayes_cliff.data.paths import shared_data_dir
    from bayes_cliff.data.readers import read
    from bayes_cliff.maps import gibbs
    from bayes_cliff.maps.cells import pack_rows
    from bayes_cliff.maps.fit import GridSettings, cells_of
    from bayes_cliff.maps.laplace import effective_counts, fit_laplace
    from bayes_cliff.maps.priors import Priors
    from bayes_cliff.maps.select import fit_selected

    defaults = inspect.signature(fit_laplace).parameters
    burn_in = defaults["burn_in"].default if args.burn_in is None else args.burn_in
    thin = defaults["thin"].default if args.thin is None else args.thin
    tr = read(str(shared_data_dir() / "atc" / "atc-1024-*_train.csv"), "atc-1hz")
    cells = cells_of(tr, GridSettings())
    rows = pack_rows(cells, 64)
    print(f"input: {tr.n_people} tracks, {len(cells.values):,} gathered observations, {cells.n_cells} cells, "
          f"{len(rows.row_cell):,} rows of 64; load {os.getloadavg()[0]:.1f}", flush=True)
    priors = dataclasses.replace(Priors(), n_components=5)
    t, c = time.perf_counter(), time.process_time()
    em = fit_selected(cells, priors, jax.random.key(args.seed), progress=False)
    print(f"EM (BIC): {time.perf_counter() - t:.1f} s wall, {time.process_time() - c:.1f} s CPU, "
          f"{em.n_active_components()} components", flush=True)
    for call in () if args.no_full else ("first (compiles)", "second"):
        t, c = time.perf_counter(), time.process_time()
        _, info = fit_laplace(cells, em, priors, jax.random.key(1), num_draws=args.draws, covariance="gibbs",
                              burn_in=burn_in, thin=thin, progress=False, return_info=True)
        g = info.gibbs
        print(f"Gibbs map, {call} call: {time.perf_counter() - t:.1f} s wall, {time.process_time() - c:.1f} s CPU "
              f"({g.sweeps} sweeps, burn-in {g.burn_in}, thin {g.thin}; acceptance {g.acceptance:.2f}, "
              f"{g.n_relabelled} (draw, cell) relabelled); load {os.getloadavg()[0]:.1f}", flush=True)
    # per sweep, vectorised against the plain loop, on a few cells spread over the sizes
    order = np.argsort(cells.counts)
    pick = order[np.linspace(0, len(order) - 1, args.loop_cells).astype(int)]
    sub, sub_em = cells.take(pick), em.take(pick)
    point = sub_em.posterior_mean()
    active = np.asarray(point.mask, bool)
    pk = pack_rows(sub, 64)
    _, s = effective_counts(sub, None)
    data = gibbs.Data(jnp.asarray(pk.values), jnp.asarray(pk.mask), jnp.asarray(pk.row_cell),
                      jnp.asarray(s, jnp.float32), jnp.asarray(active))
    state = gibbs._start(point, active)
    step = jax.jit(lambda st, key: gibbs.sweep(st, data, key, priors, power="composite"))
    jax.block_until_ready(step(state, jax.random.key(0)))
    t = time.perf_counter()
    for i in range(args.loop_sweeps):
        state = step(state, jax.random.key(i))
    jax.block_until_ready(state)
    vec = (time.perf_counter() - t) / args.loop_sweeps
    rng = np.random.default_rng(0)
    t = time.perf_counter()
    for _ in range(args.loop_sweeps):
        for ci in range(sub.n_cells):
            a = active[ci]
            loop_sweep(sub.cell(ci).astype(np.float64), np.asarray(point.weights[ci])[a],
                       np.asarray(point.means[ci])[a], np.asarray(point.covs[ci])[a], rng, priors)
    loop = (time.perf_counter() - t) / args.loop_sweeps
    print(f"one sweep of {args.loop_cells} cells ({int(sub.counts.sum()):,} observations, sizes "
          f"{int(sub.counts.min())}..{int(sub.counts.max())}): vectorised {vec * 1e3:.1f} ms, plain loop "
          f"{loop * 1e3:.0f} ms: {loop / vec:.0f}x; load {os.getloadavg()[0]:.1f}", flush=True)
    # the exact power-posterior sweep (people counted) without and with one collapsed component move
    _, s_pp = effective_counts(sub, 1.0)
    steps = gibbs.move_steps(point.weights, point.covs, sub.counts, s_pp, active)
    data = data._replace(scale=jnp.asarray(s_pp, jnp.float32), steps=jnp.asarray(steps))
    state = state._replace(loglik=gibbs.log_likelihood(state, data, 2))
    for moves in (0, 1):
        step = jax.jit(lambda st, key, m=moves: gibbs.sweep(st, data, key, priors, moves=m))
        jax.block_until_ready(step(state, jax.random.key(0)))
        t = time.perf_counter()
        st = state
        for i in range(args.loop_sweeps):
            st = step(st, jax.random.key(i))
        jax.block_until_ready(st)
        print(f"exact sweep (s = n_eff / n), {moves} collapsed move(s): "
              f"{(time.perf_counter() - t) / args.loop_sweeps * 1e3:.1f} ms; load {os.getloadavg()[0]:.1f}", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
