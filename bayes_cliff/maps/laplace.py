"""Posterior CLiFF maps from EM's MAP: a Laplace approximation (one full-rank Gaussian per cell), conjugate
draws at EM's responsibilities, or (the default, ``covariance="gibbs"``) the blocked Gibbs sampler of
:mod:`bayes_cliff.maps.gibbs`, which also samples each observation's component; all share the people count and
the prior-only empty slots below.

The posterior of the model of :mod:`bayes_cliff.maps.model` factorises over cells, so per cell c (restricted to
the K_c slots the point map uses, as :func:`bayes_cliff.maps.nuts.fit_nuts` samples it) it is approximated by a
normal in an unconstrained parametrisation u_c, per active slot k:

* η_k: log-weights, w = softmax(η) over the active slots, η of the heaviest slot fixed at 0 (the gauge);
* φ_k = μθ_k − θ*_k [rad], the heading relative to the point map's (no seam near the mode);
* μρ_k [m/s];
* (a_k, b_k, c_k): the log-Cholesky factor of Σ_k, Σ = L Lᵀ, L = [[e^a, 0], [b, e^c]].

log q(u) = log p(w, μ, Σ | x) + log |∂(w, μ, Σ)/∂u| (the density of u). The precision is minus its Hessian at
the point map (EM's MAP, the joint mode of (w, μ, Σ); ``newton_steps`` damped Newton steps move to the mode of
log q first)
(``jax.hessian`` over rows of observations, vmapped, summed per cell; the prior's term vmapped over cells). Draws
are u* + P^{-1/2} z, mapped back to maps; the component means are then widened to the Student t that integrates
their covariance out (:func:`t_scale`: the normal at the joint mode is too narrow when a component has few
observations; ×1.6 in sd at 5). Eigenvalues of P below ``min_precision`` (a flat or saddle direction,
e.g. a tiny component) are raised to it, counted (``LaplaceInfo.n_floored``); a cell whose Hessian is not finite
keeps its point estimate in every draw (``LaplaceInfo.n_point_cells``); a draw with μρ ≤ 0 is clipped to
``MIN_SPEED_DRAW`` (``LaplaceInfo.n_clipped``). Labels are those of the point map by construction.

Compared with NUTS on the same cells (``bayes-cliff diagnose``), mean field SVI was 7–18× too narrow in heading;
this per-cell full-rank normal includes the correlations between weights, means and covariances.

Evidence is counted by people (``per_person``, :func:`effective_counts`): a cell's rows come from few people, so
its likelihood is raised to s = n_eff / n (n_eff = min(n, per_person · people)) in the precision, and by
default each component's (μ, Σ) is drawn from its conditionally conjugate power posterior with n_eff,k =
s · w_k N_c (:func:`conjugate_draws`): few people leave Σ near the prior's spread. ``empty_slots`` adds the
slots the point map left empty with their posterior weight and prior (:func:`empty_slot_draws`), flagged in
``CliffMap.prior_only``: their mass is in the posterior predictive (score, coverage, cell densities), but
posterior means, arrows, KL, rollouts and NUTS starts use the fitted components only (``CliffMap.fitted``).
"""

from __future__ import annotations

import time
import warnings
from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from tqdm.auto import tqdm

from bayes_cliff.angles import wrap_pi, wrap_positive
from bayes_cliff.errors import DataWarning, SettingsError
from bayes_cliff.maps.cells import as_ragged, pack_rows
from bayes_cliff.maps.cliffmap import COV_FLOOR, CliffMap, repair_covariances
from bayes_cliff.maps.distributions import wrapped_normal_logpdf
from bayes_cliff.maps.priors import Priors

_LOG_2PI = float(np.log(2 * np.pi))
#: unconstrained coordinates per slot: η, φ, μρ, a, b, c
N_COORD = 6
#: smallest speed [m/s] a draw may have
MIN_SPEED_DRAW = 1e-3
#: the options of ``fit_laplace(covariance=...)`` and the default (chosen in docs/bayesian-maps.md)
COVARIANCES = ("conjugate", "laplace", "gibbs")
COVARIANCE = "gibbs"
#: windings of the Hessian (Laplace) and of the Gibbs sampler's latent j (j ∈ −W..W) when ``windings=None``
LAPLACE_WINDINGS, GIBBS_WINDINGS = 2, 1
#: effective independent observations per person in a cell (chosen on a validation split of the ATC ``_train``
#: people, docs/bayesian-maps.md)
PER_PERSON = 1.0


class LaplaceInfo(NamedTuple):
    """What :func:`fit_laplace` did: cells, Newton steps, cells whose precision had eigenvalues raised to
    ``min_precision`` (``n_floored``), cells kept at their point estimate (``n_point_cells``), draws with μρ
    clipped (``n_clipped``), the mode's log density gain per cell summed [nats], seconds."""

    n_cells: int
    newton_steps: int
    n_floored: int
    n_point_cells: int
    n_clipped: int
    mode_gain: float
    seconds: float
    gibbs: object = None  #: with ``covariance="gibbs"``: the sampler's :class:`~bayes_cliff.maps.gibbs.GibbsInfo`


# ----------------------------------------------------------------------------- parametrisation
def to_unconstrained(cmap: CliffMap):
    """(u (C, K, 6), θ* (C, K), active (C, K), free (C, K, 6)) of a point map: u at the map's parameters."""
    w = np.asarray(cmap.weights, np.float64)
    active = np.asarray(cmap.mask, bool) & (w > 0)
    ref = np.argmax(np.where(active, w, -1.0), axis=1)
    eta = np.log(np.where(active, w, 1.0)) - np.log(np.maximum(w[np.arange(len(w)), ref], 1e-300))[:, None]
    cov = np.asarray(cmap.covs, np.float64)
    cov, _ = repair_covariances(np.where(active[..., None, None], cov, np.eye(2)), floor=COV_FLOOR)
    l11 = np.sqrt(cov[..., 0, 0])
    l21 = cov[..., 1, 0] / l11
    l22 = np.sqrt(np.maximum(cov[..., 1, 1] - l21**2, 1e-12))
    u = np.stack([np.where(active, eta, 0.0), np.zeros_like(w), np.asarray(cmap.means[..., 1], np.float64),
                  np.log(l11), l21, np.log(l22)], -1)
    free = np.broadcast_to(active[..., None], u.shape).copy()
    free[np.arange(len(w)), ref, 0] = False
    theta_ref = np.asarray(cmap.means[..., 0], np.float64)
    return (jnp.asarray(u, jnp.float32), jnp.asarray(theta_ref, jnp.float32), jnp.asarray(active),
            jnp.asarray(free))


def from_unconstrained(u, theta_ref, active):
    """(weights (..., K), μθ (..., K) [rad, unwrapped], μρ (..., K), Σ (..., K, 2, 2)) from u (..., K, 6)."""
    eta = jnp.where(active, u[..., 0], -1e30)
    w = jax.nn.softmax(eta, axis=-1)
    w = jnp.where(active, w, 0.0)
    e_a, b, e_c = jnp.exp(u[..., 3]), u[..., 4], jnp.exp(u[..., 5])
    s_tt, s_tr, s_rr = e_a * e_a, e_a * b, b * b + e_c * e_c
    cov = jnp.stack([jnp.stack([s_tt, s_tr], -1), jnp.stack([s_tr, s_rr], -1)], -2)
    return w, theta_ref + u[..., 1], u[..., 2], cov


def log_prior_u(u, theta_ref, active, priors: Priors):
    """log p(w, μ, Σ) + log |Jacobian| at u (K, 6) of one cell (normalising constants left out) [nats]."""
    w, _, rho, cov = from_unconstrained(u, theta_ref, active)
    alpha = priors.dirichlet_alpha
    log_w = jnp.log(jnp.where(active, w, 1.0))
    a, c = u[..., 3], u[..., 5]
    log_det = 2.0 * (a + c)
    psi = jnp.asarray(priors.psi(), jnp.float32)
    s_tt, s_tr, s_rr = cov[..., 0, 0], cov[..., 0, 1], cov[..., 1, 1]
    det = jnp.exp(log_det)
    trace = (psi[0, 0] * s_rr - 2.0 * psi[0, 1] * s_tr + psi[1, 1] * s_tt) / det  # tr(Ψ Σ⁻¹)
    log_iw = -0.5 * (priors.cov_df + 3.0) * log_det - 0.5 * trace
    log_speed = -0.5 * ((rho - priors.speed_mean) / priors.speed_sd) ** 2
    log_jac = 3.0 * a + 2.0 * c  # ∂(Σθθ, Σθρ, Σρρ)/∂(a, b, c) = 4 e^{3a} e^{2c}
    per_slot = alpha * log_w + log_iw + log_speed + log_jac  # Dirichlet (α − 1) log w + softmax Jacobian log w
    return jnp.sum(jnp.where(active, per_slot, 0.0))


def loglik_u(u, theta_ref, active, values, mask, windings: int = 2):
    """Σ_i log p(θ_i, ρ_i | u) of one row of observations ``values`` (N, 2), ``mask`` (N,), u (K, 6) [nats]."""
    w, mu_t, mu_r, cov = from_unconstrained(u, theta_ref, active)
    s_tt, s_tr, s_rr = cov[..., 0, 0], cov[..., 0, 1], cov[..., 1, 1]
    beta = s_tr / s_rr
    sigma_c = jnp.sqrt(jnp.maximum(s_tt - s_tr * beta, 1e-12))
    d_rho = values[:, 1:2] - mu_r  # (N, K)
    shift = beta * d_rho
    r = wrap_pi(values[:, 0:1] - mu_t - shift)
    log_rho = -0.5 * d_rho * d_rho / s_rr - 0.5 * jnp.log(s_rr) - 0.5 * _LOG_2PI
    log_comp = log_rho + wrapped_normal_logpdf(r, sigma_c, windings) + jnp.log(jnp.where(active, w, 1.0))
    log_comp = jnp.where(active, log_comp, -1e30)
    lp = jax.scipy.special.logsumexp(log_comp, axis=-1)
    return jnp.sum(jnp.where(mask, lp, 0.0))


# ----------------------------------------------------------------------------- derivatives
def _flat(fn, shape):
    return lambda v, *a: fn(v.reshape(shape), *a)


@partial(jax.jit, static_argnames=("windings", "hessian"))
def _rows_terms(u_rows, ref_rows, act_rows, values, mask, *, windings: int, hessian: bool):
    """Per row: log-likelihood, and with ``hessian`` its gradient (R, 6K) and Hessian (R, 6K, 6K)."""
    shape = u_rows.shape[1:]
    f = _flat(partial(loglik_u, windings=windings), shape)

    def one(u, ref, act, v, m):
        flat = u.reshape(-1)
        if not hessian:
            return f(flat, ref, act, v, m)
        g = jax.grad(f)(flat, ref, act, v, m)
        return f(flat, ref, act, v, m), g, jax.hessian(f)(flat, ref, act, v, m)

    return jax.vmap(one)(u_rows, ref_rows, act_rows, values, mask)


@partial(jax.jit, static_argnames=("priors", "hessian"))
def _prior_terms(u, theta_ref, active, *, priors: Priors, hessian: bool):
    shape = u.shape[1:]
    f = _flat(partial(log_prior_u, priors=priors), shape)

    def one(uc, ref, act):
        flat = uc.reshape(-1)
        if not hessian:
            return f(flat, ref, act)
        return f(flat, ref, act), jax.grad(f)(flat, ref, act), jax.hessian(f)(flat, ref, act)

    return jax.vmap(one)(u, theta_ref, active)


class _Rows(NamedTuple):
    values: np.ndarray
    mask: np.ndarray
    row_cell: np.ndarray


def _log_density(u, theta_ref, active, rows: _Rows, priors, *, hessian: bool, chunk: int, windings: int,
                 bar=None, scale=None):
    """Per cell log q(u) (C,), and with ``hessian`` its gradient (C, 6K) and Hessian (C, 6K, 6K) (numpy).
    ``scale`` (C,): the power s_c of each cell's likelihood (the tempered posterior p(θ) p(x | θ)^s_c)."""
    n_cells, k = active.shape
    e = N_COORD * k
    out = _prior_terms(u, theta_ref, active, priors=priors, hessian=hessian)
    lp = np.asarray(out[0] if hessian else out, np.float64)
    g = np.asarray(out[1], np.float64) if hessian else None
    h = np.asarray(out[2], np.float64) if hessian else None
    n_rows = len(rows.row_cell)
    for start in range(0, n_rows, chunk):
        idx = np.arange(start, start + chunk)
        idx = np.where(idx < n_rows, idx, n_rows - 1)
        real = np.arange(start, min(start + chunk, n_rows))
        cell = rows.row_cell[idx]
        res = _rows_terms(u[cell], theta_ref[cell], active[cell], jnp.asarray(rows.values[idx]),
                          jnp.asarray(rows.mask[idx] & (np.arange(start, start + chunk) < n_rows)[:, None]),
                          windings=windings, hessian=hessian)
        c_real = rows.row_cell[real]
        m = len(real)
        sc = np.ones(m) if scale is None else np.asarray(scale, np.float64)[c_real]
        if hessian:
            np.add.at(lp, c_real, sc * np.asarray(res[0], np.float64)[:m])
            np.add.at(g, c_real, sc[:, None] * np.asarray(res[1], np.float64)[:m])
            np.add.at(h, c_real, sc[:, None, None] * np.asarray(res[2], np.float64)[:m].reshape(m, e, e))
        else:
            np.add.at(lp, c_real, sc * np.asarray(res, np.float64)[:m])
        if bar is not None:
            bar.update(m)
    return (lp, g, h) if hessian else lp


def _precision(h, free, min_precision: float):
    """Eigen-decomposition of the precision −H over the free coordinates (others: identity, no spread).
    Returns (eigenvalues floored, eigenvectors, cells with a floored eigenvalue, cells with a non-finite H)."""
    f = free.reshape(len(free), -1)
    both = f[:, :, None] & f[:, None, :]
    bad = ~np.isfinite(h).all((1, 2))
    p = np.where(both, -np.where(bad[:, None, None], 0.0, h), 0.0)
    p = 0.5 * (p + np.swapaxes(p, 1, 2)) + np.eye(p.shape[1])[None] * (~f)[:, None, :]
    vals, vecs = np.linalg.eigh(p)
    low = (vals < min_precision).any(1) & ~bad
    return np.maximum(vals, min_precision), vecs, low, bad


def _newton(u, theta_ref, active, free, rows, priors, *, steps, chunk, windings, min_precision, progress,
            scale=None):
    """Damped Newton steps to the mode of log q; returns (u, log q gain, (eigenvalues, eigenvectors, low, bad))."""
    n_cells = active.shape[0]
    f = np.asarray(free).reshape(n_cells, -1)
    total = (steps + 1) * len(rows.row_cell)
    gain = np.zeros(n_cells)
    with tqdm(total=total, desc="Laplace", unit="row", disable=not progress, leave=False) as bar:
        for it in range(steps + 1):
            lp, g, h = _log_density(u, theta_ref, active, rows, priors, hessian=True, chunk=chunk,
                                    windings=windings, bar=bar, scale=scale)
            vals, vecs, low, bad = _precision(h, np.asarray(free), min_precision)
            if it == steps:
                return u, float(gain.sum()), (vals, vecs, low, bad)
            g = np.where(f & np.isfinite(g), g, 0.0)
            step = np.einsum("cij,cj,ckj,ck->ci", vecs, 1.0 / vals, vecs, g)
            step = np.where(bad[:, None], 0.0, step).reshape(np.shape(u))
            best, best_lp = np.asarray(u), lp
            for t in (1.0, 0.5, 0.25):
                trial = np.asarray(u) + t * step
                lt = _log_density(jnp.asarray(trial, jnp.float32), theta_ref, active, rows, priors, hessian=False,
                                  chunk=chunk, windings=windings, scale=scale)
                better = np.isfinite(lt) & (lt > best_lp)
                best = np.where(better[:, None, None], trial, best)
                best_lp = np.where(better, lt, best_lp)
            gain += best_lp - lp
            u = jnp.asarray(best, jnp.float32)
    raise AssertionError("unreachable")


# ----------------------------------------------------------------------------- the engine
def t_scale(n_k, cov_df: float, key, num_draws: int) -> np.ndarray:
    """(D, C, K) factors that turn normal deviations of a component mean into the marginal Student t of μ.

    For one Gaussian component with n observations, a flat prior on μ and Σ ~ IW(ν, Ψ), the joint mode has
    Σ̂ = Λ/(ν + n + 3) (Λ = Ψ + scatter) and the Laplace covariance of μ is Σ̂/n, while the exact marginal of μ
    is a t with d = ν + n − 3 degrees of freedom and covariance Λ/(n(ν + n − 5)): the Laplace sd is too small by
    √((ν + n + 3)/(ν + n − 5)) (×1.6 at n = 5, ×1.26 at n = 14, ×1.04 at n = 100). Each draw's mean deviation is
    multiplied by √((ν + n + 3)/χ²_d), which gives exactly that t. n = n_k = w_k·N_c per component (d ≥ 3).
    """
    n_k = np.asarray(n_k, np.float64)
    d = np.maximum(cov_df + n_k - 3.0, 3.0)
    chi2 = 2.0 * _gamma(key, d / 2.0, (num_draws, *d.shape))
    return np.sqrt((cov_df + n_k + 3.0) / np.maximum(chi2, 1e-6))


def _draws(u, theta_ref, active, decomposition, key, num_draws: int, n_k=None, cov_df: float = 5.0):
    """(weights, means, covs, n clipped) of ``num_draws`` draws u* + P^{-1/2} z (numpy, leading draw axis); with
    ``n_k`` (C, K) the mean coordinates get the Student-t factors of :func:`t_scale`."""
    vals, vecs, _, bad = decomposition
    n_cells, k, _ = u.shape
    k_z, k_t = jax.random.split(key)
    z = np.asarray(jax.random.normal(k_z, (num_draws, n_cells, k * N_COORD)), np.float64)
    delta = np.einsum("cij,cj,dcj->dci", vecs, 1.0 / np.sqrt(vals), z)
    delta = np.where(bad[None, :, None], 0.0, delta).reshape(num_draws, n_cells, k, N_COORD)
    if n_k is not None:
        delta[..., 1:3] *= t_scale(n_k, cov_df, k_t, num_draws)[..., None]
    ud = np.asarray(u, np.float64)[None] + delta
    w, mt, mr, cov = (np.asarray(a, np.float64) for a in jax.jit(from_unconstrained)(
        jnp.asarray(ud, jnp.float32), theta_ref, active))
    act = np.asarray(active)
    clipped = act[None] & (mr < MIN_SPEED_DRAW)
    mr = np.maximum(mr, MIN_SPEED_DRAW)
    means = np.stack([np.asarray(wrap_positive(mt), np.float64), mr], -1)
    means[..., 0] = np.where(means[..., 0] >= 2 * np.pi, 0.0, means[..., 0])
    return w, means, cov, int(clipped.sum())


def effective_counts(cells, per_person: float | None):
    """(n_eff (C,), s (C,)): each cell's evidence counted by its people, n_eff = min(n, per_person · people),
    and the likelihood power s = n_eff / n (1 where ``per_person`` is None or the cells carry no people count)."""
    n = np.asarray(cells.counts, np.float64)
    people = getattr(cells, "people", None)
    if per_person is None or people is None:
        return n, np.ones_like(n)
    if not per_person > 0:
        raise SettingsError(f"per_person must be > 0 observations per person (got {per_person})")
    n_eff = np.minimum(n, float(per_person) * np.maximum(np.asarray(people, np.float64), 1.0))
    return n_eff, n_eff / np.maximum(n, 1.0)


def _gamma(key, a, shape) -> np.ndarray:
    """Gamma(a, 1) draws (float64, ``shape``) from a NumPy generator seeded by the JAX ``key`` (the same key gives
    the same draws; JAX's rejection sampler takes ~3 s per 700,000 draws on CPU, NumPy ~0.03 s)."""
    rng = np.random.default_rng(np.asarray(jax.random.key_data(key)).ravel().tolist())
    return rng.standard_gamma(np.broadcast_to(np.asarray(a, np.float64), shape))


def _wishart_tril(key, df, shape):
    """Bartlett factors B (*shape, 2, 2) of a Wishart(df, I) in 2-D: B Bᵀ ~ W(df, I); ``df`` (*shape) > 1."""
    k1, k2, k3 = jax.random.split(key, 3)
    df = np.asarray(df, np.float64)
    c1 = 2.0 * _gamma(k1, df / 2.0, shape)
    c2 = 2.0 * _gamma(k2, (df - 1.0) / 2.0, shape)
    z = jax.random.normal(k3, shape)
    b = np.zeros((*shape, 2, 2))
    b[..., 0, 0], b[..., 1, 1], b[..., 1, 0] = np.sqrt(np.asarray(c1)), np.sqrt(np.asarray(c2)), np.asarray(z)
    return b


def conjugate_draws(means, covs, n_k, s, priors: Priors, key, num_draws: int):
    """(means (D, C, K, 2), covs (D, C, K, 2, 2)) of each component's conditionally conjugate power posterior.

    A component of EM's MAP with n_k = w_k N_c observations has scatter S = (ν + 3 + n_k) Σ̂ − Ψ (the inverse
    of EM's M-step). Its likelihood raised to the power s (n_eff = s n_k effective observations) gives, at fixed
    responsibilities, Σ ~ IW(ν + n_eff − 1, Λ) with Λ = Ψ + s S (flat μ integrated out) and μ | Σ normal with
    precision n_eff Σ⁻¹ + diag(0, 1/speed_sd²) (the speed prior). With s = 1 the μ marginal is the Student t of
    :func:`t_scale`; with few people Σ returns to the prior's spread. ``means``/``covs`` (C, K, ...), ``s`` (C,).
    """
    nu, psi = float(priors.cov_df), np.asarray(priors.psi(), np.float64)
    n_k = np.maximum(np.asarray(n_k, np.float64), 1e-3)
    s = np.asarray(s, np.float64)[:, None]
    n_eff = s * n_k
    lam = (1.0 - s)[..., None, None] * psi + (s * (nu + 3.0 + n_k))[..., None, None] * np.asarray(covs, np.float64)
    lam = 0.5 * (lam + np.swapaxes(lam, -1, -2))
    k_w, k_z = jax.random.split(key)
    shape = (num_draws, *n_k.shape)
    # Σ⁻¹ = A B Bᵀ Aᵀ ~ W(df, Λ⁻¹), A = chol(Λ⁻¹)
    a = np.linalg.cholesky(np.linalg.inv(lam))
    ab = np.einsum("ckij,dckjl->dckil", a, _wishart_tril(k_w, np.broadcast_to(nu + n_eff - 1.0, shape), shape))
    prec = ab @ np.swapaxes(ab, -1, -2)
    cov = np.linalg.inv(prec)
    lam_speed = 1.0 / priors.speed_sd**2
    post_prec = n_eff[None, ..., None, None] * prec + np.diag([0.0, lam_speed])
    mu_hat = np.asarray(means, np.float64)
    rhs = np.einsum("dckij,ckj->dcki", n_eff[None, ..., None, None] * prec, mu_hat)
    rhs[..., 1] += lam_speed * priors.speed_mean
    centre = np.linalg.solve(post_prec, rhs[..., None])[..., 0]
    z = np.asarray(jax.random.normal(k_z, (*shape, 2)), np.float64)
    lc = np.linalg.cholesky(post_prec)  # μ = centre + L⁻ᵀ z has covariance post_prec⁻¹
    dev = np.linalg.solve(np.swapaxes(lc, -1, -2), z[..., None])[..., 0]
    return centre + dev, cov


def empty_slot_draws(w, act, n_eff, priors: Priors, key):
    """The model's unused slots in the posterior: (weights (D, C, K), means (D, C, K, 2), covs (D, C, K, 2, 2),
    which slots (C, K) were empty).

    Under the Dirichlet(α) over a cell's K slots, the K − K_c slots the point map left empty keep posterior weight
    (Dirichlet(n_eff + K_c α, α, …, α) between the used slots as a block and each empty slot) and their
    parameters' prior: μθ ~ U[0, 2π), μρ ~ N(speed_mean, speed_sd) truncated to > 0, Σ ~ IW(ν, Ψ). So a cell seen
    by few people keeps mass ≈ (K − K_c) α / (n_eff + K α) for flows nobody in it showed. ``w`` (D, C, K): the used
    slots' weight draws; ``act`` (C, K); ``n_eff`` (C,)."""
    w = np.asarray(w, np.float64)
    d, c, k = w.shape
    act = np.asarray(act, bool)
    empty = ~act
    alpha = float(priors.dirichlet_alpha)
    ks = jax.random.split(key, 6)
    block = _gamma(ks[0], np.asarray(n_eff, np.float64) + act.sum(1) * alpha, (d, c))
    g = _gamma(ks[1], alpha, (d, c, k)) * empty[None]
    total = np.maximum(block + g.sum(-1), 1e-30)
    w_new = np.where(act[None], w * (block / total)[..., None], g / total[..., None])
    theta = np.asarray(jax.random.uniform(ks[2], (d, c, k), maxval=2 * np.pi), np.float64)
    low = -priors.speed_mean / priors.speed_sd
    rho = priors.speed_mean + priors.speed_sd * np.asarray(jax.random.truncated_normal(ks[3], low, np.inf, (d, c, k)),
                                                           np.float64)
    psi = np.asarray(priors.psi(), np.float64)
    a = np.linalg.cholesky(np.linalg.inv(psi))
    ab = np.einsum("ij,dckjl->dckil", a, _wishart_tril(ks[4], np.full((d, c, k), priors.cov_df), (d, c, k)))
    cov = np.linalg.inv(ab @ np.swapaxes(ab, -1, -2))
    return w_new, np.stack([theta, np.maximum(rho, MIN_SPEED_DRAW)], -1), cov, empty


def fit_laplace(cells, init: CliffMap, priors: Priors | None = None, key: jax.Array | None = None, *,
                num_draws: int = 100, newton_steps: int = 0, min_precision: float = 1.0, windings: int | None = None,
                student_t: bool = True, per_person: float | None = PER_PERSON, covariance: str = COVARIANCE,
                empty_slots: bool = True, burn_in: int = 20, thin: int = 1, power: str = "exact", moves: int = 0,
                row_length: int = 64, chunk: int = 256, progress: bool = True, return_info: bool = False):
    """Posterior CLiFF map (``num_draws`` draws) by a per-cell Laplace approximation at the MAP (module docstring).

    :param cells: ``CellObservations`` / ``RaggedCells``, one per location of ``init``, in the same order.
    :param init: the point map (EM's MAP, e.g. from :func:`bayes_cliff.maps.select.fit_selected`); its used slots
        are the posterior map's components. A posterior map is taken at its posterior mean.
    :param priors: the priors the point map was fitted with (``n_components`` is not used).
    :param newton_steps: Newton steps from ``init`` to the mode of the unconstrained density (0: the Hessian at
        ``init`` itself).
    :param min_precision: floor of the precision's eigenvalues (1/variance in the unconstrained coordinates).
    :param student_t: draw the component means from the Student t that integrates the covariance out
        (:func:`t_scale`; exact for one conjugate component at EM's joint MAP, i.e. with ``newton_steps=0``)
        instead of the normal (too narrow for components of a few observations).
    :param per_person: count a cell's evidence by its people: n_eff = min(n, per_person · people) effective
        observations (:func:`effective_counts`; needs ``cells.people``, e.g. from ``cells_of``), the likelihood
        raised to s = n_eff / n in the precision, the t widening and the covariance's degrees of freedom. None:
        every observation independent.
    :param covariance: ``"gibbs"`` (default, :data:`COVARIANCE`): weights, μ and Σ from the blocked Gibbs sampler
        that also samples each observation's component and winding (:func:`bayes_cliff.maps.gibbs.gibbs_draws`,
        started at ``init``; no Hessian: ``newton_steps``, ``min_precision``, ``student_t`` and ``chunk`` are not
        used); ``"conjugate"``: each component's (μ, Σ) drawn from its conditionally conjugate power posterior at
        EM's responsibilities (:func:`conjugate_draws`), the weights from the Laplace normal; ``"laplace"``: all
        from the Laplace normal (μ widened by :func:`t_scale`).
    :param burn_in: with ``"gibbs"``: sweeps discarded before the first kept draw [count].
    :param thin: with ``"gibbs"``: sweeps between kept draws [count].
    :param power: with ``"gibbs"`` and s < 1: ``"exact"`` (the power posterior NUTS samples, a Metropolis–Hastings
        step per sweep) or ``"composite"`` (Π_i Σ_k (w_k N_k)^s; :func:`bayes_cliff.maps.gibbs.sweep`).
    :param moves: with ``"gibbs"`` and ``"exact"``: collapsed component moves per sweep on the marginal power
        posterior (:func:`bayes_cliff.maps.gibbs.component_move`; one more pass over the data each, so ≈ +40 % time
        per move). 0 (default): off; they speed up broad components only over chains of thousands of sweeps
        (docs/bayesian-maps.md, *The default draws*), so use them with a large ``thin``.
    :param empty_slots: also draw the slots the point map left empty, with their posterior weight and their
        prior (:func:`empty_slot_draws`): every slot is then in the mask, and the added ones are flagged in the
        map's ``prior_only`` (:class:`CliffMap`; NetCDF variable ``prior_only``). Better held-out scores and
        coverage where few people were seen, chosen on a validation split (docs/bayesian-maps.md); False: the
        fitted components only (what SBC and NUTS compare per component).
    :param windings: 2π shifts summed on each side of θ's conditional mean: in the Hessian (None: 2) and, with
        ``"gibbs"``, the latent windings j ∈ −W..W (None: 1; relative density error ≤ 2·exp(−4.5π²/σ²θ|ρ): 3e-5
        at σθ|ρ = 2 rad, 1 % for a near-uniform component of 2.9 rad; W = 2 costs 1.4× the time).
    :param chunk: rows of ``row_length`` observations per compiled Hessian call (memory ∝ chunk · (6K)²).
    """
    if key is None:
        raise SettingsError("fit_laplace needs a jax.random key (key=jax.random.key(seed))")
    if num_draws < 1:
        raise SettingsError(f"num_draws must be >= 1 (got {num_draws})")
    t0 = time.perf_counter()
    priors = Priors() if priors is None else priors
    cells = as_ragged(cells, "fit_laplace")
    point = init.posterior_mean()
    if point.n_locations != cells.n_cells:
        raise SettingsError(f"fit_laplace: the map has {point.n_locations} locations but there are {cells.n_cells} "
                            "cells; they must correspond one to one")
    u, theta_ref, active, free = to_unconstrained(point)
    packed = pack_rows(cells, int(row_length))
    rows = _Rows(packed.values, packed.mask, packed.row_cell)
    if covariance not in COVARIANCES:
        raise SettingsError(f"covariance must be one of {', '.join(COVARIANCES)} (got {covariance!r})")
    _, scale = effective_counts(cells, per_person)
    if covariance == "gibbs":
        return _fit_gibbs(cells, init, point, priors, key, scale, t0, num_draws=int(num_draws), per_person=per_person,
                          empty_slots=empty_slots, burn_in=int(burn_in), thin=int(thin), power=power, moves=int(moves),
                          windings=GIBBS_WINDINGS if windings is None else int(windings),
                          row_length=int(row_length), progress=progress, return_info=return_info)
    u, gain, dec = _newton(u, theta_ref, active, free, rows, priors, steps=int(newton_steps), chunk=int(chunk),
                           windings=LAPLACE_WINDINGS if windings is None else int(windings),
                           min_precision=float(min_precision), progress=progress,
                           scale=scale)
    n_k = np.asarray(point.weights, np.float64) * np.asarray(cells.counts, np.float64)[:, None]
    k_draw, k_conj, k_empty = jax.random.split(key, 3)
    w, means, covs, n_clip = _draws(u, theta_ref, active, dec, k_draw, int(num_draws),
                                    n_k * scale[:, None] if student_t else None, float(priors.cov_df))
    if covariance == "conjugate":
        act0 = np.asarray(active)
        _, mt_u, mr_u, cov_u = (np.asarray(a, np.float64) for a in from_unconstrained(u, theta_ref, active))
        c_hat, _ = repair_covariances(np.where(act0[..., None, None], cov_u, np.eye(2)), floor=COV_FLOOR)
        m_hat = np.where(act0[..., None], np.stack([mt_u, mr_u], -1), [0.0, priors.speed_mean])  # at u (Newton)
        mc, covs = conjugate_draws(m_hat, c_hat, np.where(act0, n_k, 1.0), scale, priors, k_conj, int(num_draws))
        means = np.stack([np.asarray(wrap_positive(mc[..., 0]), np.float64), mc[..., 1]], -1)
        means[..., 0] = np.where(means[..., 0] >= 2 * np.pi, 0.0, means[..., 0])
        n_clip = int((np.asarray(active)[None] & (means[..., 1] < MIN_SPEED_DRAW)).sum())
        means[..., 1] = np.maximum(means[..., 1], MIN_SPEED_DRAW)
    act = np.broadcast_to(np.asarray(active), w.shape)
    prior_only = None
    if empty_slots and not np.asarray(active).all():
        n_eff, _ = effective_counts(cells, per_person)
        w, m_e, c_e, empty = empty_slot_draws(w, active, n_eff, priors, k_empty)
        means = np.where(empty[None, ..., None], m_e, means)
        covs = np.where(empty[None, ..., None, None], c_e, covs)
        act = np.broadcast_to(np.asarray(active) | empty, w.shape)
        prior_only = jnp.asarray(empty)
    covs, _ = repair_covariances(covs, act)
    info = LaplaceInfo(cells.n_cells, int(newton_steps), int(dec[2].sum()), int(dec[3].sum()), n_clip, gain,
                       time.perf_counter() - t0)
    return _finish(point, init, w, means, covs, act, prior_only, info, int(num_draws), return_info)


def _finish(point, init, w, means, covs, act, prior_only, info, num_draws: int, return_info: bool):
    """The posterior CliffMap of the draws (warnings for the counts in ``info``)."""
    if info.n_point_cells:
        warnings.warn(f"Laplace: {info.n_point_cells} cell(s) have a non-finite Hessian; they keep their point "
                      "estimate in every draw", DataWarning, stacklevel=3)
    if info.n_clipped:
        warnings.warn(f"Laplace: {info.n_clipped} draw(s) of a component speed were <= 0 and were clipped to "
                      f"{MIN_SPEED_DRAW:g} m/s", DataWarning, stacklevel=3)
    f32 = partial(jnp.asarray, dtype=jnp.float32)
    post = CliffMap(centres=f32(point.centres), weights=f32(w), means=f32(means), covs=f32(covs), mask=jnp.asarray(act),
                    observation_ratio=f32(point.observation_ratio), motion_ratio=f32(point.motion_ratio),
                    counts=jnp.asarray(point.counts, jnp.int32), resolution=init.resolution, radius=init.radius,
                    n_draws=int(num_draws), prior_only=prior_only)
    return (post, info) if return_info else post


def _fit_gibbs(cells, init, point, priors, key, scale, t0, *, num_draws, per_person, empty_slots, burn_in, thin,
               power, windings, row_length, progress, return_info, moves=0):
    """``fit_laplace(covariance="gibbs")``: the blocked Gibbs draws of the fitted components, then the prior-only
    empty slots as for the other options."""
    from bayes_cliff.maps.gibbs import gibbs_draws

    k_draw, k_empty = jax.random.split(key)
    w, means, covs, active, ginfo = gibbs_draws(cells, point, priors, k_draw, scale=scale, num_draws=num_draws,
                                                burn_in=burn_in, thin=thin, windings=windings, power=power,
                                                row_length=row_length, progress=progress, moves=moves)
    act = np.broadcast_to(active, w.shape)
    prior_only = None
    if empty_slots and not active.all():
        n_eff, _ = effective_counts(cells, per_person)
        w, m_e, c_e, empty = empty_slot_draws(w, active, n_eff, priors, k_empty)
        means = np.where(empty[None, ..., None], m_e, means)
        covs = np.where(empty[None, ..., None, None], c_e, covs)
        act = np.broadcast_to(active | empty, w.shape)
        prior_only = jnp.asarray(empty)
    covs, _ = repair_covariances(covs, act)
    info = LaplaceInfo(cells.n_cells, 0, 0, 0, 0, 0.0, time.perf_counter() - t0, ginfo)
    return _finish(point, init, w, means, covs, act, prior_only, info, num_draws, return_info)
