"""KL divergence between two CLiFF maps, per cell, by Monte Carlo with exact log-densities.

There is no closed form for mixtures, so for every cell both maps cover

    KL(p‖q) ≈ (1/n) Σ_i [log p(x_i) − log q(x_i)],   x_i ~ p,

with standard error sd/√n. The semi-wrapped densities are evaluated exactly (windings around the conditional
mean of θ given ρ, :mod:`bayes_cliff.maps.distributions`), so the θ = 0/2π seam costs nothing.
(``arviz.kl_divergence`` is a nearest-neighbour estimate in Euclidean space, blind to the seam, and is not used.)
Cells are paired by centre distance, nearest first and one-to-one (within half a grid step, :func:`match_cells`);
cells that only one map covers are kept and marked in ``coverage`` with KL left missing.

Numerics: float32 log-densities are accurate to ~1e-6 relative, far below the Monte Carlo error of
a few thousand draws; KL(p‖p) is exactly 0 because both terms are the same computation.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from scipy.spatial import cKDTree

from bayes_cliff.maps.cliffmap import CliffMap
from bayes_cliff.maps.distributions import swgmm

COVERAGE = ("both", "p_only", "q_only")


def match_cells(p: CliffMap, q: CliffMap, tol: float | None = None):
    """Pair cells of ``p`` and ``q`` by centre distance: returns (both_p, both_q, only_p, only_q) index arrays.

    Two cells pair when their centres lie within ``tol`` [m] (Euclidean; default half the finer grid step), nearest
    first and one-to-one: rounds of mutual nearest neighbours among the cells still unpaired (``cKDTree``), which
    is the greedy matching by increasing distance. No cell pairs twice, whatever ``tol``; ``both_p`` is sorted.
    """
    cp, cq = np.asarray(p.centres, np.float64), np.asarray(q.centres, np.float64)
    tol = 0.5 * min(p.resolution, q.resolution) if tol is None else float(tol)
    pair_p, pair_q = [], []
    free_p, free_q = np.arange(len(cp)), np.arange(len(cq))
    bound = tol * (1 + 1e-9) + 1e-12
    while len(free_p) and len(free_q):
        dq, nq = cKDTree(cq[free_q]).query(cp[free_p], k=1, distance_upper_bound=bound)  # p -> nearest free q
        dp, np_ = cKDTree(cp[free_p]).query(cq[free_q], k=1, distance_upper_bound=bound)  # q -> nearest free p
        has = np.isfinite(dq)
        ip = np.flatnonzero(has)
        mutual = ip[np.isfinite(dp[nq[ip]]) & (np_[nq[ip]] == ip)]
        if len(mutual) == 0:
            break
        pair_p.append(free_p[mutual])
        pair_q.append(free_q[nq[mutual]])
        free_p = np.setdiff1d(free_p, pair_p[-1])
        free_q = np.setdiff1d(free_q, pair_q[-1])
    both_p = np.concatenate(pair_p) if pair_p else np.zeros(0, int)
    both_q = np.concatenate(pair_q) if pair_q else np.zeros(0, int)
    order = np.argsort(both_p, kind="stable")
    both_p, both_q = both_p[order].astype(int), both_q[order].astype(int)
    return both_p, both_q, np.setdiff1d(np.arange(len(cp)), both_p), np.setdiff1d(np.arange(len(cq)), both_q)


def _sub(m: CliffMap, idx):
    return m.weights[idx], m.means[idx], m.covs[idx], m.mask[idx]


@jax.jit
def _mc_terms(key, wp, mp, cp, kp, wq, mq, cq, kq, n_samples_template):
    """log p(x) − log q(x) for x ~ p, shape (n, cells)."""
    p = swgmm(wp, mp, cp, kp)
    q = swgmm(wq, mq, cq, kq)
    x = p.sample(key, n_samples_template.shape)
    return p.log_prob(x) - q.log_prob(x)


def _kl_cells(p, q, ip, iq, key, n_samples: int, chunk: int = 256):
    """Monte Carlo KL over matched cells, in fixed-size chunks (one compilation, padded last chunk)."""
    n = len(ip)
    mean = np.zeros(n)
    se = np.zeros(n)
    if n == 0:
        return mean, se
    chunk = min(chunk, 1 << int(np.ceil(np.log2(n))))
    template = jnp.zeros((n_samples,))
    for start in range(0, n, chunk):
        stop = min(start + chunk, n)
        take = np.r_[np.arange(start, stop), np.full(chunk - (stop - start), start)]  # pad with a real cell
        key, sub = jax.random.split(key)
        d = np.asarray(_mc_terms(sub, *_sub(p, ip[take]), *_sub(q, iq[take]), template), np.float64)
        d = d[:, : stop - start]
        mean[start:stop] = d.mean(0)
        se[start:stop] = d.std(0, ddof=1) / np.sqrt(n_samples)
    return mean, se


def kl_divergence(p: CliffMap, q: CliffMap, key: jax.Array, *, n_samples: int = 4000):
    """Per-cell KL(p‖q), KL(q‖p) and their sum (symmetric, Jeffreys), with Monte Carlo standard errors.

    Posterior maps are reduced to their posterior mean first, of their fitted components (prior-only slots,
    ``CliffMap.prior_only``, have no meaningful mean and are left out: the KL compares the flows both maps
    fitted; the held-out score is where the prior-only mass counts). Returns an ``xarray.Dataset`` over dim
    ``cell`` (the union of both maps' cells) with coordinates ``x``, ``y`` [m] and ``coverage`` ("both",
    "p_only", "q_only"), and variables ``kl_pq``, ``kl_pq_se``, ``kl_qp``, ``kl_qp_se``, ``kl_sym``,
    ``kl_sym_se`` [nats]; KL values are NaN exactly where ``coverage != "both"`` (undefined there), so
    ``ds.kl_pq.mean()`` averages the cells both maps cover.
    """
    import xarray as xr

    if n_samples < 2:
        raise ValueError("n_samples must be at least 2 (for a standard error)")
    p, q = p.posterior_mean(), q.posterior_mean()
    bp, bq, op, oq = match_cells(p, q)
    k1, k2 = jax.random.split(key)
    kl_pq, se_pq = _kl_cells(p, q, bp, bq, k1, n_samples)
    kl_qp, se_qp = _kl_cells(q, p, bq, bp, k2, n_samples)

    cp, cq = np.asarray(p.centres, np.float64), np.asarray(q.centres, np.float64)
    xy = np.concatenate([cp[bp], cp[op], cq[oq]]).reshape(-1, 2)
    coverage = np.array(["both"] * len(bp) + ["p_only"] * len(op) + ["q_only"] * len(oq), dtype=object)
    pad = np.full(len(op) + len(oq), np.nan)

    def col(v):
        return ("cell", np.concatenate([v, pad]))

    ds = xr.Dataset(
        {
            "kl_pq": col(kl_pq),
            "kl_pq_se": col(se_pq),
            "kl_qp": col(kl_qp),
            "kl_qp_se": col(se_qp),
            "kl_sym": col(kl_pq + kl_qp),
            "kl_sym_se": col(np.sqrt(se_pq**2 + se_qp**2)),
        },
        coords={"x": ("cell", xy[:, 0]), "y": ("cell", xy[:, 1]), "coverage": ("cell", coverage.astype(str))},
        attrs={
            "n_samples": int(n_samples),
            "estimator": "Monte Carlo, exact semi-wrapped log-densities, x ~ p (resp. q)",
            "units": "nats",
            "cells_both": int(len(bp)),
            "cells_p_only": int(len(op)),
            "cells_q_only": int(len(oq)),
        },
    )
    for v in ds.data_vars:
        ds[v].attrs["units"] = "nats"
    return ds

