"""Plain-loop MAP-EM: the reference that ``bayes_cliff.maps.em.fit_em`` is tested and benchmarked against.

:func:`fit_em_loop` fits one cell at a time in float64 NumPy (a Python loop over cells and iterations), with the
same objective, the same ECM steps, the same stopping rule and the same k-means++ start (shared code) as the fast
vectorised :func:`bayes_cliff.maps.em.fit_em`. Slow by design; used only by ``tests/`` and ``benchmarks/``.
"""

from __future__ import annotations

import math
from functools import partial

import jax
import numpy as np

from bayes_cliff.angles import TWO_PI, wrap_pi, wrap_positive
from bayes_cliff.errors import SettingsError
from bayes_cliff.maps.cells import CellObservations, RaggedCells, as_ragged, numpy_rng
from bayes_cliff.maps.cliffmap import COV_FLOOR
from bayes_cliff.maps.em import EMInfo, EMParams, empty_fit, init_subsample, kmeans_init, to_cliffmap
from bayes_cliff.maps.priors import Priors

_LOG_2PI = float(np.log(TWO_PI))


def _np_log_prior(w, mu, cov, alive, priors: Priors) -> float:
    alpha, m0, s0, nu, k = priors.dirichlet_alpha, priors.speed_mean, priors.speed_sd, priors.cov_df, len(w)
    psi = np.asarray(priors.psi())
    out = (alpha - 1) * np.log(w[alive]).sum() + math.lgamma(k * alpha) - k * math.lgamma(alpha)
    z = (mu[alive, 1] - m0) / s0
    out += (-0.5 * z * z - np.log(s0) - 0.5 * _LOG_2PI - _LOG_2PI).sum()
    half = 0.5 * nu
    const = half * np.log(np.linalg.det(psi)) - nu * np.log(2) - (
        0.5 * np.log(np.pi) + math.lgamma(half) + math.lgamma(half - 0.5)
    )
    c = cov[alive]
    iw = const - 0.5 * (nu + 3) * np.log(np.linalg.det(c)) - 0.5 * np.einsum("ij,kji->k", psi, np.linalg.inv(c))
    return float(out + iw.sum())


def _np_e_step(x, w, mu, cov, alive, windings: int):
    """One cell's E-step in NumPy: (n, s1, s2) over all K slots (0 on dead ones) and the log likelihood."""
    k = len(w)
    ka = np.flatnonzero(alive)
    shifts = np.arange(-windings, windings + 1)
    c = cov[ka]
    d_r = x[None, :, 1] - mu[ka, 1:2]
    s = (c[:, 0, 1] / c[:, 1, 1])[:, None] * d_r  # windings counted from the conditional mean of θ given ρ
    d_t = s + wrap_pi(x[None, :, 0] - mu[ka, 0:1] - s)  # (Ka, n)
    a = np.sqrt(c[:, 0, 0])[:, None]
    b = (c[:, 1, 0] / a[:, 0])[:, None]
    cc = np.sqrt(c[:, 1, 1] - b[:, 0] ** 2)[:, None]
    base = np.log(w[ka])[:, None] - np.log(a) - np.log(cc) - _LOG_2PI
    dt_j = d_t[None] + TWO_PI * shifts[:, None, None]  # (J, Ka, n)
    z1 = dt_j / a
    z2 = (d_r[None] - b * z1) / cc
    lp = base[None] - 0.5 * (z1 * z1 + z2 * z2)
    top = lp.max((0, 1))
    e = np.exp(lp - top)
    z = e.sum((0, 1))
    r = e / z
    n, s1, s2 = np.zeros(k), np.zeros((k, 2)), np.zeros((k, 2, 2))
    n[ka] = r.sum((0, 2))
    s1[ka, 0] = (r * dt_j).sum((0, 2))
    s1[ka, 1] = (r * d_r[None]).sum((0, 2))
    s2[ka, 0, 0] = (r * dt_j * dt_j).sum((0, 2))
    s2[ka, 0, 1] = s2[ka, 1, 0] = (r * dt_j * d_r[None]).sum((0, 2))
    s2[ka, 1, 1] = (r * d_r[None] ** 2).sum((0, 2))
    return n, s1, s2, float((top + np.log(z)).sum())


def _np_m_step(n, s1, s2, count, w, mu, cov, alive, priors: Priors):
    """One cell's ECM M-step in NumPy (same rules as :func:`bayes_cliff.maps.em.m_step`)."""
    alpha, m0, s0, nu = priors.dirichlet_alpha, priors.speed_mean, priors.speed_sd, priors.cov_df
    psi = np.asarray(priors.psi())
    wnum = np.where(alive, np.maximum(n + alpha - 1, 0), 0.0)
    if wnum.sum() <= 0 and count > 0:
        wnum[np.argmax(np.where(alive, n, -1.0))] = 1.0
    live = wnum > 0
    w = wnum / max(wnum.sum(), 1e-30)
    mu, cov = mu.copy(), cov.copy()
    for j in np.flatnonzero(live):
        if n[j] <= 1e-6:
            delta = np.zeros(2)
        else:
            prec = np.linalg.inv(cov[j])
            amat = n[j] * prec + np.diag([0.0, 1 / s0**2])
            bvec = prec @ s1[j] + np.array([0.0, (m0 - mu[j, 1]) / s0**2])
            delta = np.linalg.solve(amat, bvec)
        outer = np.outer(s1[j], delta)
        scatter = s2[j] - outer - outer.T + n[j] * np.outer(delta, delta) if n[j] > 1e-6 else np.zeros((2, 2))
        c = (psi + scatter) / (nu + 3 + n[j])
        cov[j] = c + max(COV_FLOOR - np.linalg.eigvalsh(c)[0], 0) * np.eye(2)
        mu[j] = mu[j] + delta
        mu[j, 0] = wrap_positive(mu[j, 0])
    return w, mu, cov, live


def _np_em_cell(x, stats0, params0, priors: Priors, max_iter: int, tol: float, windings: int):
    """Plain NumPy (float64) EM of one cell from its k-means statistics; same steps and stopping rule as fit_em."""
    n, s1, s2 = stats0
    w, mu, cov, alive = params0
    trace, converged, lp_prev = [], False, None
    for it in range(max_iter + 1):
        w, mu, cov, alive = _np_m_step(n, s1, s2, len(x), w, mu, cov, alive, priors)
        n, s1, s2, loglik = _np_e_step(x, w, mu, cov, alive, windings)
        lp = loglik + _np_log_prior(w, mu, cov, alive, priors)
        trace.append(lp)
        if it > 0 and abs(lp - lp_prev) <= tol * max(abs(lp), len(x), 1):
            converged = True
            break
        lp_prev = lp
    return (w, mu, cov, alive), it, converged, np.asarray(trace)


def fit_em_loop(
    cells: CellObservations | RaggedCells,
    priors: Priors | None = None,
    key: jax.Array | None = None,
    *,
    max_iter: int = 200,
    tol: float = 1e-5,
    windings: int = 2,
    init_size: int = 256,
    lloyd_iters: int = 10,
    return_info: bool = False,
):
    """Reference: the same MAP-EM as :func:`~bayes_cliff.maps.em.fit_em` as a plain per-cell NumPy loop (float64).

    It starts from the same k-means++ initialisation as ``fit_em`` for the same ``key`` (the initialisation is
    shared code), then runs each cell's EM in its own Python loop. For tests and the speed benchmark.
    """
    if key is None:
        raise SettingsError("fit_em_loop needs a jax.random key")
    priors = Priors() if priors is None else priors
    priors.check()
    cells = as_ragged(cells, "fit_em_loop")
    if cells.n_cells == 0:
        return empty_fit(cells, priors, max_iter, return_info, "EM loop")
    rng = numpy_rng(key)
    st, par = kmeans_init(*init_subsample(cells, init_size, rng), rng, priors, lloyd_iters)
    k, c = priors.n_components, cells.n_cells
    out = EMParams(np.zeros((c, k)), np.zeros((c, k, 2)), np.tile(np.eye(2), (c, k, 1, 1)), np.zeros((c, k), bool))
    n_iter, conv, lp = np.zeros(c, np.int64), np.zeros(c, bool), np.zeros(c)
    trace = np.full((max_iter + 1, c), np.nan)
    f64 = partial(np.asarray, dtype=np.float64)
    for i in range(c):
        stats0 = (f64(st.n[i]), f64(st.s1[i]), f64(st.s2[i]))
        params0 = (f64(par.weights[i]), f64(par.means[i]), f64(par.covs[i]), np.asarray(par.alive[i]))
        (w, mu, cov, alive), it, cv, tr = _np_em_cell(f64(cells.cell(i)), stats0, params0, priors, max_iter, tol,
                                                      windings)
        out.weights[i], out.means[i], out.covs[i], out.alive[i] = w, mu, cov, alive
        n_iter[i], conv[i], lp[i] = it, cv, tr[-1]
        trace[: len(tr), i] = tr
    cmap = to_cliffmap(cells, out, source="EM loop")
    info = EMInfo(n_iter=n_iter, converged=conv, log_posterior=lp, trace=trace)
    return (cmap, info) if return_info else cmap
