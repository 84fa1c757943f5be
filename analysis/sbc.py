"""Simulation-based calibration (SBC) of the map's posterior (the default ``engine="laplace"`` posterior map).

For each scenario, ``replicates`` cells are simulated from SWGMMs whose parameters are drawn from the model's
priors (:mod:`bayes_cliff.maps.priors`) except where the scenario fixes them:

* ``seam``: one component whose heading is drawn within ±0.3 rad of 0 (it lies across the 0/2π seam), 200 points;
* ``close``: two components 0.6 rad apart in heading (two close modes), weights (0.5, 0.5), 300 points;
* ``sparse``: one component, 10 points.

Every replicate is one cell, so EM (``priors.n_components`` = the scenario's K) and the posterior map
(:func:`bayes_cliff.maps.laplace.fit_laplace` with its defaults: conjugate (μ, Σ) draws, people counted; the
simulated rows are independent, one per person, so s = 1 and the power posterior is the plain one) run on all
replicates at once; ``covariance="laplace"`` checks the all-Laplace draws instead, ``covariance="gibbs"`` the
blocked Gibbs sampler (:mod:`bayes_cliff.maps.gibbs`: component and winding of every observation sampled). The
posterior draws are matched to the true components (:func:`bayes_cliff.maps.relabel.relabel_permutation`); the rank
of each true μθ (on the circle, relative to the posterior circular mean) and μρ among the ``draws`` posterior draws
is uniform on 0..draws when the posterior is calibrated. Reported: chi-square (``bins`` equal bins) and KS p-values
per scenario and parameter. The heading prior is uniform on the circle and the model is rotation-equivariant, so
fixing a heading (``seam``) keeps its rank uniform; fixing a separation (``close``) is not an exact SBC design (the
inference prior does not know it), so small p-values there say "the posterior of two close modes is not a normal".
Replicates whose EM fit pruned a component are left out (counted).

    python -m analysis.sbc [--replicates 200] [--draws 99] [--seed 0] [--covariance conjugate|laplace|gibbs]
"""

from __future__ import annotations

import argparse
import dataclasses
import sys

import numpy as np
import pandas as pd

SCENARIOS = {"seam": (1, 200), "close": (2, 300), "sparse": (1, 10)}


def _prior_draws(rng, n: int, k: int, priors):
    """Means (n, k, 2) and covariances (n, k, 2, 2) from the model's priors (μρ truncated at 0.2 m/s)."""
    from scipy.stats import invwishart

    theta = rng.uniform(0, 2 * np.pi, (n, k))
    rho = np.abs(rng.normal(priors.speed_mean, priors.speed_sd, (n, k)))
    rho = np.where(rho < 0.2, 0.2 + rng.uniform(0, 0.3, rho.shape), rho)
    cov = invwishart(df=priors.cov_df, scale=np.asarray(priors.psi())).rvs(n * k, random_state=rng)
    return np.stack([theta, rho], -1), cov.reshape(n, k, 2, 2)


def simulate(name: str, replicates: int, rng, priors):
    """(RaggedCells, true weights (R, K), means (R, K, 2), covs (R, K, 2, 2)) of one scenario."""
    from bayes_cliff.maps.cells import RaggedCells

    k, n_obs = SCENARIOS[name]
    means, covs = _prior_draws(rng, replicates, k, priors)
    if name == "seam":
        means[:, 0, 0] = np.mod(rng.uniform(-0.3, 0.3, replicates), 2 * np.pi)
    if name == "close":
        means[:, 1, 0] = np.mod(means[:, 0, 0] + 0.6, 2 * np.pi)
    w = np.full((replicates, k), 1.0 / k)
    vals = []
    for r in range(replicates):
        comp = rng.choice(k, size=n_obs, p=w[r])
        x = np.stack([rng.multivariate_normal(means[r, c], covs[r, c]) for c in comp])
        x[:, 0] = np.mod(x[:, 0], 2 * np.pi)
        vals.append(x)
    counts = np.full(replicates, n_obs)
    cells = RaggedCells(centres=np.stack([np.arange(replicates, dtype=float), np.zeros(replicates)], -1),
                        values=np.concatenate(vals).astype(np.float32), offsets=np.r_[0, np.cumsum(counts)],
                        counts=counts, observation_ratio=np.ones(replicates), motion_ratio=np.ones(replicates),
                        resolution=1.0, radius=1.0)
    return cells, w, means, covs


def ranks(post, w, means, covs) -> pd.DataFrame:
    """Rank (0..D) of each true μθ, μρ among the posterior draws, per (replicate, component) kept."""
    from bayes_cliff.angles import wrap_pi
    from bayes_cliff.maps.relabel import apply_permutation, relabel_permutation

    post = post.fitted()  # a prior-only slot (a component EM pruned) is not a posterior of a true component
    m = np.asarray(post.means, np.float64)  # (D, R, K, 2)
    k = means.shape[1]
    keep = np.asarray(post.mask[0]).sum(1) == k
    var = np.stack([covs[..., 0, 0], covs[..., 1, 1]], -1)
    perm, _ = relabel_permutation(m[..., 0], m[..., 1], means[..., 0], means[..., 1], var)
    m = apply_permutation(m, perm, 2)
    centre = np.arctan2(np.sin(m[..., 0]).mean(0), np.cos(m[..., 0]).mean(0))
    d_draw = wrap_pi(m[..., 0] - centre)
    d_true = wrap_pi(means[..., 0] - centre)
    rank_t = (d_draw < d_true[None]).sum(0)
    rank_r = (m[..., 1] < means[None, ..., 1]).sum(0)
    rep, comp = np.nonzero(np.broadcast_to(keep[:, None], rank_t.shape))
    return pd.DataFrame({"replicate": rep, "component": comp, "mu_theta": rank_t[rep, comp],
                         "mu_rho": rank_r[rep, comp]})


def uniformity(r: np.ndarray, n_draws: int, bins: int, rng) -> dict:
    """Chi-square and KS p-values of ranks 0..n_draws against the uniform."""
    from scipy import stats

    hist = np.histogram(r, bins=bins, range=(-0.5, n_draws + 0.5))[0]
    u = (r + rng.uniform(0, 1, len(r))) / (n_draws + 1)
    return {"n": int(len(r)), "chi2_p": float(stats.chisquare(hist).pvalue),
            "ks_p": float(stats.kstest(u, "uniform").pvalue)}


def run(replicates: int = 200, draws: int = 99, seed: int = 0, bins: int = 10, scenarios=tuple(SCENARIOS),
        progress: bool = False, covariance: str | None = None, moves: int = 0) -> pd.DataFrame:
    """The SBC table: one row per (scenario, parameter) with n, chi2_p, ks_p, and the replicates left out;
    ``moves``: collapsed component moves per Gibbs sweep (``fit_laplace(moves=)``)."""
    import jax

    from bayes_cliff.maps.em import fit_em
    from bayes_cliff.maps.laplace import fit_laplace
    from bayes_cliff.maps.priors import Priors

    rng = np.random.default_rng(seed)
    rows = []
    for i, name in enumerate(scenarios):
        k = SCENARIOS[name][0]
        priors = dataclasses.replace(Priors(), n_components=k)
        cells, w, means, covs = simulate(name, replicates, rng, priors)
        key = jax.random.fold_in(jax.random.key(seed), i)
        em = fit_em(cells, priors, jax.random.fold_in(key, 0), progress=progress)
        extra = ({} if covariance is None else {"covariance": covariance}) | ({"moves": moves} if moves else {})
        post = fit_laplace(cells, em, priors, jax.random.fold_in(key, 1), num_draws=draws, progress=progress, **extra)
        table = ranks(post, w, means, covs)
        for par in ("mu_theta", "mu_rho"):
            rows.append({"scenario": name, "parameter": par, "left_out": int(replicates - table["replicate"].nunique()),
                         **uniformity(table[par].to_numpy(), draws, bins, rng)})
    return pd.DataFrame(rows)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--replicates", type=int, default=200)
    p.add_argument("--draws", type=int, default=99)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--scenarios", nargs="*", default=list(SCENARIOS), choices=list(SCENARIOS))
    p.add_argument("--covariance", choices=["conjugate", "laplace", "gibbs"], default=None,
                   help="the posterior map's (mu, Sigma) draws (default: fit_laplace's default)")
    p.add_argument("--moves", type=int, default=0, help="Gibbs: collapsed component moves per sweep (default 0)")
    a = p.parse_args(argv)
    table = run(a.replicates, a.draws, a.seed, scenarios=tuple(a.scenarios), covariance=a.covariance, moves=a.moves)
    print(table.to_string(index=False))
    return 0


if __name__ == "__main__":
    sys.exit(main())
