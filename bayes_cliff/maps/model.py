"""The per-cell Bayesian SWGMM as a NumPyro program over all cells at once.

For each cell c (plate ``"cell"``, C cells) with K component slots (plate ``"component"``) and padded
observations x_ci = (θ_ci [rad], ρ_ci [m/s]) (plate ``"observation"``), exactly the priors of
:mod:`bayes_cliff.maps.priors`:

* ``weights``        w_c ~ Dirichlet(α·1_K)                                   (C, K)
* ``mu_theta_offset`` φ_ck ~ Uniform(−π, π), μθ_ck = θref_ck + φ_ck                (K, C)
  A rotation of the uniform law on the circle is uniform, so μθ is flat on the circle whatever the reference
  heading θref is. With θref near the mode (EM's heading; :func:`bayes_cliff.maps.svi.fit_svi` and
  :func:`bayes_cliff.maps.nuts.fit_nuts` do this) the posterior of φ sits near 0, far from the ends ±π, so there
  is no seam for NUTS or for a normal guide in the unconstrained (logit) space, and the offset of a component
  without data is a proper uniform.
  (A 2-vector z ~ N(0, I₂) with μθ = atan2(z) was tried: a mean-field guide on z gives headings with heavy
  tails, kurtosis 10–2000, because the data say nothing about |z|.)
* ``mu_rho``         μρ_ck ~ Normal(speed_mean, speed_sd) truncated to μρ > 0 [m/s]   (K, C)
* ``precision_tril`` L_ck ~ WishartCholesky(ν, rate Ψ): the precision Σ⁻¹ = L Lᵀ ~ Wishart(ν, Ψ⁻¹), i.e.
  Σ ~ InverseWishart(ν, Ψ)                                                     (K, C, 2, 2)
* ``obs``            x_ci ~ SWGMM(w_c, (μθ, μρ)_c, Σ_c), padding masked out       (N, C)
  (:func:`cell_model`; :func:`bucket_model` and ``likelihood="fast"`` give the same density as per-cell factor
  sites through :func:`swgmm_loglik`, whose gradient comes from EM-style sufficient statistics)

Deterministic sites in cell-major order: ``mu_theta`` (C, K) in [0, 2π), ``cov`` (C, K, 2, 2).
Component-level sample sites are (K, C, ...) because the cell plate is the rightmost batch dim.

The truncation of μρ at 0 only changes the prior's normalising constant on μρ > 0, so the MAP (EM) and this
model share their modes whenever the speed means are positive.
"""

from __future__ import annotations

from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import numpyro
import numpyro.distributions as dist
from jax.scipy.special import gammaln, ndtr

from bayes_cliff.angles import TWO_PI, wrap_pi, wrap_positive
from bayes_cliff.compat import ensure_numpyro_submodules
from bayes_cliff.maps.distributions import swgmm
from bayes_cliff.maps.priors import Priors

# arviz imported before numpyro loses numpyro.distributions' submodules (numpyro.factor fails): see compat
ensure_numpyro_submodules()

_LOG_2PI = float(np.log(TWO_PI))
_MASKED_LOGW = -1e30  # log-weight of an unused slot: exp() is 0 and no inf − inf

#: the latent sample sites of the model, in order
LATENT_SITES = ("weights", "mu_theta_offset", "mu_rho", "precision_tril")


class Bucket(NamedTuple):
    """Rows of padded observations, each belonging to one cell (a cell may own several rows).

    index: (R,) int, each row's cell (a row of the parameter arrays); values: (R, N_b, 2) (θ [rad], ρ [m/s]);
    mask: (R, N_b) bool, real observations.
    """

    index: jax.Array
    values: jax.Array
    mask: jax.Array


# ----------------------------------------------------------------------------- pieces
def _psi(priors: Priors) -> jnp.ndarray:
    return jnp.asarray(priors.psi(), jnp.float32)


def precision_tril_to_cov(tril):
    """Covariance Σ = (L Lᵀ)⁻¹ from the precision's lower Cholesky factor, (..., 2, 2), in closed form."""
    a, b, c = tril[..., 0, 0], tril[..., 1, 0], tril[..., 1, 1]
    inv_det = 1.0 / (a * a * c * c)  # 1 / det(L Lᵀ)
    s_tt = (b * b + c * c) * inv_det
    s_tr = -a * b * inv_det
    s_rr = a * a * inv_det
    return jnp.stack([jnp.stack([s_tt, s_tr], -1), jnp.stack([s_tr, s_rr], -1)], -2)


def cov_to_precision_tril(cov):
    """Lower Cholesky factor of Σ⁻¹, (..., 2, 2), in closed form (inverse of :func:`precision_tril_to_cov`)."""
    s_tt, s_tr, s_rr = cov[..., 0, 0], cov[..., 0, 1], cov[..., 1, 1]
    det = s_tt * s_rr - s_tr * s_tr
    p_tt, p_tr, p_rr = s_rr / det, -s_tr / det, s_tt / det
    a = jnp.sqrt(p_tt)
    b = p_tr / a
    c = jnp.sqrt(jnp.maximum(p_rr - b * b, 1e-30))
    zero = jnp.zeros_like(a)
    return jnp.stack([jnp.stack([a, zero], -1), jnp.stack([b, c], -1)], -2)


def site_values_to_params(sites: dict, theta_ref=None) -> dict:
    """Map latent site values (any leading sample dims) to cell-major mixture parameters.

    Returns ``weights`` (..., C, K), ``means`` (..., C, K, 2) with θ in [0, 2π), ``covs`` (..., C, K, 2, 2).
    """
    theta = jnp.swapaxes(sites["mu_theta_offset"], -1, -2)
    if theta_ref is not None:
        theta = theta + theta_ref
    rho = jnp.swapaxes(sites["mu_rho"], -1, -2)
    covs = precision_tril_to_cov(jnp.swapaxes(sites["precision_tril"], -3, -4))
    means = jnp.stack([wrap_positive(theta), rho], -1)
    return {"weights": sites["weights"], "means": means, "covs": covs}


def sample_parameters(n_cells: int, priors: Priors, theta_ref=None) -> dict:
    """Sample the cell parameters (sites :data:`LATENT_SITES`, returned as a dict of their values).

    Also records the deterministic sites ``mu_theta`` (C, K) [rad, 0..2π) and ``cov`` (C, K, 2, 2).
    """
    k = priors.n_components
    alpha = jnp.full((k,), priors.dirichlet_alpha, jnp.float32)
    with numpyro.plate("cell", n_cells, dim=-1):
        weights = numpyro.sample("weights", dist.Dirichlet(alpha))
        with numpyro.plate("component", k, dim=-2):
            phi = numpyro.sample("mu_theta_offset", dist.Uniform(-jnp.pi, jnp.pi))
            mu_rho = numpyro.sample("mu_rho", dist.TruncatedNormal(priors.speed_mean, priors.speed_sd, low=0.0))
            tril = numpyro.sample("precision_tril", dist.WishartCholesky(priors.cov_df, rate_matrix=_psi(priors)))
    sites = {"weights": weights, "mu_theta_offset": phi, "mu_rho": mu_rho, "precision_tril": tril}
    p = site_values_to_params(sites, theta_ref)
    numpyro.deterministic("mu_theta", p["means"][..., 0])
    numpyro.deterministic("cov", p["covs"])
    return sites


def _observe(name: str, weights, means, covs, values, mask, slots=None):
    """Masked SWGMM sample site over padded observations (C, N, 2) given cell-major parameters (C, K, ...)."""
    n_cells, n_obs = mask.shape
    mix = swgmm(weights, means, covs, slots)  # batch (C,)
    with numpyro.plate("cell", n_cells, dim=-1), numpyro.plate("observation", n_obs, dim=-2), \
            numpyro.handlers.mask(mask=mask.T):
        numpyro.sample(name, mix, obs=jnp.swapaxes(values, 0, 1))


# ----------------------------------------------------------------------------- fast likelihood
def _slot_weights(weights, slots):
    """Weights renormalised over the used slots (all slots when ``slots`` is None) and that mask."""
    if slots is None:
        slots = jnp.ones(weights.shape, bool)
    total = jnp.sum(jnp.where(slots, weights, 0.0), -1, keepdims=True)
    return slots, total


def _fast_forward(weights, mu_theta, mu_rho, tril, theta, rho, mask, slots, windings):
    """Per-cell log-likelihood (C,) and the responsibility-weighted moments (C, K, 6) of the wrapped residuals."""
    a, b, c = tril[..., 0, 0], tril[..., 1, 0], tril[..., 1, 1]
    slots, total = _slot_weights(weights, slots)
    logw = jnp.where(slots, jnp.log(jnp.where(slots, weights, 1.0)) - jnp.log(total), _MASKED_LOGW)
    const = logw + jnp.log(a) + jnp.log(c) - _LOG_2PI  # (C, K)
    q, d_theta, d_rho = [], [], []
    for k in range(weights.shape[-1]):
        dr = rho - mu_rho[:, k, None]
        shift = -(b[:, k, None] / a[:, k, None]) * dr  # conditional mean of θ given ρ, relative to μθ
        dt0 = shift + wrap_pi(theta - mu_theta[:, k, None] - shift)
        u2 = c[:, k, None] * dr
        base = b[:, k, None] * dr
        dts = [dt0 + TWO_PI * j for j in range(-windings, windings + 1)]
        q.append([const[:, k, None] - 0.5 * ((a[:, k, None] * dt + base) ** 2 + u2 * u2) for dt in dts])
        d_theta.append(dts)
        d_rho.append(dr)
    top = q[0][0]
    for row in q:
        for t in row:
            top = jnp.maximum(top, t)
    e = [[jnp.exp(t - top) for t in row] for row in q]
    total = sum(x for row in e for x in row)
    ll = jnp.sum(jnp.where(mask, top + jnp.log(total), 0.0), -1)
    inv = jnp.where(mask, 1.0 / total, 0.0)
    stats = []
    for ek, dtk, dr in zip(e, d_theta, d_rho, strict=True):
        r = sum(ek) * inv
        rt = sum(x * d for x, d in zip(ek, dtk, strict=True)) * inv
        rtt = sum(x * d * d for x, d in zip(ek, dtk, strict=True)) * inv
        stats.append(jnp.stack([r.sum(-1), rt.sum(-1), (r * dr).sum(-1), rtt.sum(-1), (rt * dr).sum(-1),
                                (r * dr * dr).sum(-1)], -1))
    return ll, jnp.stack(stats, 1)


@partial(jax.custom_vjp, nondiff_argnums=(8,))
def swgmm_loglik(weights, mu_theta, mu_rho, precision_tril, theta, rho, mask, slots=None, windings: int = 2):
    """Per-cell SWGMM log-likelihood Σ_i log p(θ_i, ρ_i), shape (C,), with an exact gradient from sufficient stats.

    Same density as :func:`bayes_cliff.maps.distributions.swgmm` (weights renormalised; the θ residual is taken
    around the conditional mean of θ given ρ, wrapped, then 2π·(−W..W) shifts: W = 2 is exact to float32 for
    σθ|ρ up to 2.5 rad). ``weights``, ``mu_theta`` [rad], ``mu_rho`` [m/s]: (C, K); ``precision_tril``: (C, K, 2, 2),
    the lower Cholesky factor of Σ⁻¹; ``theta``, ``rho``, ``mask``: (C, N), observations last; ``slots`` (C, K)
    bool: the mixture uses only these slots, weights renormalised over them (None: all).
    The backward pass needs only the per-(cell, component) responsibility-weighted moments of the residuals
    (the E-step of EM), so a gradient costs about one forward pass (≈6× faster than autodiff through the
    mixture on CPU). Reverse mode only (``jax.grad``; no ``jvp``/Hessians); data get no gradient.
    """
    return _fast_forward(weights, mu_theta, mu_rho, precision_tril, theta, rho, mask, slots, windings)[0]


def _fast_fwd(weights, mu_theta, mu_rho, precision_tril, theta, rho, mask, slots, windings):
    ll, stats = _fast_forward(weights, mu_theta, mu_rho, precision_tril, theta, rho, mask, slots, windings)
    return ll, (weights, slots, precision_tril, stats)


def _fast_bwd(windings, res, g):
    weights, slots, tril, st = res
    a, b, c = tril[..., 0, 0], tril[..., 1, 0], tril[..., 1, 1]
    n, s_t, s_r, s_tt, s_tr, s_rr = (st[..., i] for i in range(6))
    g = g[:, None]
    used, total = _slot_weights(weights, slots)
    # log N = log a + log c − log 2π − ½(u1² + u2²), u1 = a·dθ + b·dρ, u2 = c·dρ (Lᵀ times the residual)
    g_w = jnp.where(used, g * (n / weights - jnp.sum(n, -1, keepdims=True) / total), 0.0)
    au = a * s_t + b * s_r
    g_mt = g * a * au
    g_mr = g * (b * au + c * c * s_r)
    g_a = g * (n / a - (a * s_tt + b * s_tr))
    g_b = -g * (a * s_tr + b * s_rr)
    g_c = g * (n / c - c * s_rr)
    zero = jnp.zeros_like(g_a)
    g_tril = jnp.stack([jnp.stack([g_a, zero], -1), jnp.stack([g_b, g_c], -1)], -2)
    return g_w, g_mt, g_mr, g_tril, None, None, None, None


swgmm_loglik.defvjp(_fast_fwd, _fast_bwd)


def _cell_params(weights, phi, mu_rho, tril, theta_ref):
    """Cell-major (weights, μθ, μρ, precision tril) from the model's sites (no wrapping needed for the likelihood)."""
    theta = jnp.swapaxes(phi, 0, 1)
    if theta_ref is not None:
        theta = theta + theta_ref
    return weights, theta, jnp.swapaxes(mu_rho, 0, 1), jnp.swapaxes(tril, 0, 1)


# ----------------------------------------------------------------------------- models
def cell_model(values, mask, priors: Priors, theta_ref=None, slots=None, *, likelihood: str = "swgmm"):
    """The SWGMM model of C cells: ``values`` (C, N, 2) (θ [rad], ρ [m/s]) padded, ``mask`` (C, N) bool.

    ``theta_ref`` (C, K) [rad]: reference headings, μθ = θref + ``mu_theta_offset`` (no effect on the prior; put
    them near the modes, e.g. EM's headings: with θref = 0 a heading near π sits at the offset's edge).
    ``likelihood="swgmm"``: the observed sample site ``obs`` (N, C) with :func:`~bayes_cliff.maps.distributions.swgmm`
    (log-likelihood and predictive utilities see it); ``"fast"``: the same density as a per-cell factor site
    ``obs_loglik`` (C,) through :func:`swgmm_loglik`, several times cheaper to differentiate (NUTS, SVI).
    ``slots`` (C, K) bool: the mixture uses only these slots, its weights renormalised over them. By the
    aggregation property of the Dirichlet, the renormalised weights are Dirichlet(α·1_{K_c}): this is exactly
    the model restricted to those slots (what EM keeps after pruning, and what :func:`log_joint` scores); the
    unused slots' parameters keep their priors and do not touch the data. None: all K slots.
    """
    values = jnp.asarray(values, jnp.float32)
    mask = jnp.asarray(mask, bool)
    n_cells = mask.shape[0]
    sites = sample_parameters(n_cells, priors, theta_ref)
    if likelihood == "swgmm":
        p = site_values_to_params(sites, theta_ref)
        _observe("obs", p["weights"], p["means"], p["covs"], values, mask, slots)
    elif likelihood == "fast":
        params = _cell_params(*(sites[n] for n in LATENT_SITES), theta_ref)
        with numpyro.plate("cell", n_cells, dim=-1):
            numpyro.factor("obs_loglik", swgmm_loglik(*params, values[..., 0], values[..., 1], mask, slots))
    else:
        raise ValueError(f"likelihood must be 'swgmm' or 'fast', got {likelihood!r}")


def bucket_model(buckets: tuple[Bucket, ...], theta_ref, slots=None, *, n_cells: int, priors: Priors):
    """The model with the observations in buckets of rows (factor sites ``obs_0``, ``obs_1``, ...).

    The parameter sites are shared, (C, K) over all ``n_cells``; bucket b's rows gather their cells' parameters
    by ``buckets[b].index`` and go through :func:`swgmm_loglik`. Same posterior as :func:`cell_model`, with
    padding under one row per cell however unequal the cells are. ``slots``: as in :func:`cell_model`.
    """
    sites = sample_parameters(n_cells, priors, theta_ref)
    w, mt, mr, tril = _cell_params(*(sites[n] for n in LATENT_SITES), theta_ref)
    for b, bucket in enumerate(buckets):
        i = bucket.index
        used = None if slots is None else slots[i]
        ll = swgmm_loglik(w[i], mt[i], mr[i], tril[i], bucket.values[..., 0], bucket.values[..., 1], bucket.mask,
                          used)
        numpyro.factor(f"obs_{b}", ll)


# ----------------------------------------------------------------------------- log density
def _as_params(params):
    """CliffMap (point map) or dict(weights, means, covs[, mask]) -> (weights, means, covs, mask)."""
    if hasattr(params, "weights") and hasattr(params, "covs"):
        w, m, c, a = params.weights, params.means, params.covs, params.mask
    else:
        w, m, c = params["weights"], params["means"], params["covs"]
        a = params.get("mask")
    w, m, c = (jnp.asarray(v, jnp.float32) for v in (w, m, c))
    a = jnp.ones(w.shape, bool) if a is None else jnp.asarray(a, bool)
    return w, m, c, a


def log_prior(params, priors: Priors):
    """Per-cell log prior density (C,) of (w, μθ, μρ, Σ) over the active slots (see :func:`log_joint`)."""
    w, m, c, active = _as_params(params)
    alpha = priors.dirichlet_alpha
    k_c = active.sum(-1).astype(jnp.float32)
    safe_w = jnp.where(active, w, 1.0)
    log_dir = gammaln(k_c * alpha) - k_c * gammaln(alpha) + (alpha - 1.0) * jnp.sum(
        jnp.where(active, jnp.log(safe_w), 0.0), -1
    )
    log_theta = -jnp.log(TWO_PI)
    log_rho = dist.Normal(priors.speed_mean, priors.speed_sd).log_prob(m[..., 1]) - jnp.log(
        ndtr(priors.speed_mean / priors.speed_sd)
    )
    log_rho = jnp.where(m[..., 1] > 0, log_rho, -jnp.inf)
    safe_c = jnp.where(active[..., None, None], c, jnp.eye(2))
    log_cov = dist.InverseWishart(priors.cov_df, scale_matrix=_psi(priors)).log_prob(safe_c)
    per_slot = jnp.where(active, log_theta + log_rho + log_cov, 0.0)
    return log_dir + per_slot.sum(-1)


def log_likelihood(params, values, mask):
    """Per-cell SWGMM log-likelihood (C,) of padded observations ``values`` (C, N, 2), ``mask`` (C, N)."""
    w, m, c, active = _as_params(params)
    mix = swgmm(w, m, c, active)
    lp = mix.log_prob(jnp.swapaxes(jnp.asarray(values, jnp.float32), 0, 1))  # (N, C)
    return jnp.sum(jnp.where(jnp.asarray(mask, bool).T, lp, 0.0), 0)


def log_joint(params, values, mask, priors: Priors):
    """Per-cell log posterior density, up to the evidence: log p(w, μθ, μρ, Σ) + log p(x | ·), shape (C,).

    ``params``: a point :class:`~bayes_cliff.maps.cliffmap.CliffMap` or a dict ``weights`` (C, K), ``means``
    (C, K, 2) (θ [rad], ρ [m/s]), ``covs`` (C, K, 2, 2), optional ``mask`` (C, K). Density with respect to
    Lebesgue measure on (w, μθ, μρ, Σ) (the parametrisation EM maximises; Σ ~ InverseWishart(ν, Ψ)).
    Slots that are masked out (pruned by EM) are left out of the model: the Dirichlet is then over the cell's
    K_c active slots. With every slot active this is the full model's log joint density.
    """
    return log_prior(params, priors) + log_likelihood(params, values, mask)
