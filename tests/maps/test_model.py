"""The NumPyro CLiFF model: log_joint by hand, the fast likelihood against swgmm, the prior's parametrisation."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from numpyro.infer.util import log_density
from scipy import stats

from bayes_cliff.maps.cliffmap import CliffMap
from bayes_cliff.maps.distributions import swgmm
from bayes_cliff.maps.model import (
    LATENT_SITES,
    bucket_model,
    cell_model,
    cov_to_precision_tril,
    log_joint,
    precision_tril_to_cov,
    site_values_to_params,
    swgmm_loglik,
)
from bayes_cliff.maps.posterior import init_values
from bayes_cliff.maps.priors import Priors
from bayes_cliff.maps.svi import make_buckets

TWO_PI = 2 * np.pi


def _cov(s_t, s_r, corr):
    return np.array([[s_t**2, corr * s_t * s_r], [corr * s_t * s_r, s_r**2]])


@pytest.fixture(scope="module")
def tiny():
    """2 cells × 2 slots × up to 5 observations (one padded), one cell with a pruned slot."""
    pr = Priors(n_components=2, dirichlet_alpha=0.7, speed_mean=1.1, speed_sd=0.8, cov_df=6.0, theta_sd=0.4,
                rho_sd=0.25)
    weights = np.array([[0.6, 0.4], [1.0, 0.0]])
    means = np.array([[[0.2, 1.0], [6.1, 1.4]], [[3.0, 0.7], [0.0, 1.0]]])
    covs = np.stack([np.stack([_cov(0.5, 0.3, 0.4), _cov(0.9, 0.2, -0.6)]), np.stack([_cov(0.3, 0.1, 0.0), np.eye(2)])])
    active = np.array([[True, True], [True, False]])
    values = np.array([[[0.1, 0.9], [6.0, 1.3], [3.1, 1.2], [0.4, 1.1], [0.0, 0.0]],
                       [[2.9, 0.6], [3.3, 0.8], [1.0, 0.5], [0.2, 2.0], [5.9, 0.4]]])
    mask = np.array([[True, True, True, True, False], [True] * 5])
    params = {"weights": weights, "means": means, "covs": covs, "mask": active}
    return pr, params, values, mask


def _hand_log_joint(pr: Priors, params, values, mask) -> np.ndarray:
    """log p(w, μ, Σ, x) per cell with scipy and an explicit winding sum, active slots only."""
    out = []
    psi = np.asarray(pr.psi())
    for c in range(len(values)):
        act = params["mask"][c]
        w, mu, cov = params["weights"][c][act], params["means"][c][act], params["covs"][c][act]
        lp = stats.dirichlet(np.full(len(w), pr.dirichlet_alpha)).logpdf(w) if len(w) > 1 else 0.0
        for k in range(len(w)):
            lp += -math.log(TWO_PI)
            a = (0 - pr.speed_mean) / pr.speed_sd
            lp += stats.truncnorm(a, np.inf, loc=pr.speed_mean, scale=pr.speed_sd).logpdf(mu[k, 1])
            lp += stats.invwishart(df=pr.cov_df, scale=psi).logpdf(cov[k])
        for x in values[c][mask[c]]:
            dens = 0.0
            for k in range(len(w)):
                d_t = (x[0] - mu[k, 0] + np.pi) % TWO_PI - np.pi
                for j in (-1, 0, 1):
                    dens += w[k] * stats.multivariate_normal(np.zeros(2), cov[k]).pdf([d_t + TWO_PI * j,
                                                                                         x[1] - mu[k, 1]])
            lp += math.log(dens)
        out.append(lp)
    return np.array(out)


def test_log_joint_matches_hand_computation(tiny):
    pr, params, values, mask = tiny
    got = np.asarray(jax.jit(log_joint, static_argnums=3)(params, values, mask, pr), np.float64)
    want = _hand_log_joint(pr, params, values, mask)
    np.testing.assert_allclose(got, want, rtol=2e-5, atol=2e-4)


def test_log_joint_accepts_a_cliffmap(tiny):
    pr, params, values, mask = tiny
    f32 = lambda a: jnp.asarray(a, jnp.float32)  # noqa: E731
    cm = CliffMap(centres=jnp.zeros((2, 2)), weights=f32(params["weights"]), means=f32(params["means"]),
                  covs=f32(params["covs"]), mask=jnp.asarray(params["mask"]), observation_ratio=jnp.ones(2),
                  motion_ratio=jnp.ones(2), counts=jnp.array([4, 5], jnp.int32))
    lj = jax.jit(log_joint, static_argnums=3)
    np.testing.assert_allclose(lj(cm, values, mask, pr), lj(params, values, mask, pr), rtol=1e-6)


def test_precision_tril_round_trip():
    cov = jnp.asarray(np.stack([_cov(0.3, 0.2, 0.5), _cov(1.1, 0.05, -0.9), _cov(0.01, 0.4, 0.0)]), jnp.float32)
    tril = cov_to_precision_tril(cov)
    np.testing.assert_allclose(tril @ jnp.swapaxes(tril, -1, -2) @ cov, np.broadcast_to(np.eye(2), (3, 2, 2)),
                               atol=2e-4)
    np.testing.assert_allclose(precision_tril_to_cov(tril), cov, rtol=2e-4, atol=1e-7)


def _random_case(seed=0, c=3, n=23, k=3):
    rng = np.random.default_rng(seed)
    values = np.stack([rng.uniform(0, TWO_PI, (c, n)), rng.gamma(4.0, 0.3, (c, n))], -1).astype(np.float32)
    mask = rng.uniform(size=(c, n)) > 0.2
    w = rng.dirichlet(np.ones(k), c).astype(np.float32)
    theta = rng.uniform(0, TWO_PI, (c, k))
    rho = rng.uniform(0.5, 1.6, (c, k))
    covs = np.stack([[_cov(rng.uniform(0.1, 1.2), rng.uniform(0.05, 0.4), rng.uniform(-0.8, 0.8)) for _ in range(k)]
                     for _ in range(c)]).astype(np.float32)
    return values, mask, w, theta.astype(np.float32), rho.astype(np.float32), covs


def test_fast_likelihood_matches_swgmm_value_and_gradient():
    values, mask, w, theta, rho, covs = _random_case()
    tril = cov_to_precision_tril(jnp.asarray(covs))

    def reference(w, theta, rho, tril):
        mix = swgmm(w, jnp.stack([theta, rho], -1), precision_tril_to_cov(tril))
        lp = mix.log_prob(jnp.swapaxes(jnp.asarray(values), 0, 1))
        return jnp.sum(jnp.where(jnp.asarray(mask).T, lp, 0.0), 0)

    def fast(w, theta, rho, tril):
        return swgmm_loglik(w, theta, rho, tril, values[..., 0], values[..., 1], mask)

    args = (jnp.asarray(w), jnp.asarray(theta), jnp.asarray(rho), tril)
    np.testing.assert_allclose(jax.jit(fast)(*args), jax.jit(reference)(*args), rtol=1e-5)
    ct = jnp.asarray([0.3, -1.0, 2.0])
    g_ref = jax.jit(jax.grad(lambda *a: jnp.dot(reference(*a), ct), argnums=(0, 1, 2, 3)))(*args)
    g_fast = jax.jit(jax.grad(lambda *a: jnp.dot(fast(*a), ct), argnums=(0, 1, 2, 3)))(*args)
    for a, b in zip(g_fast, g_ref, strict=True):
        np.testing.assert_allclose(a, b, rtol=2e-4, atol=2e-4 * float(jnp.abs(b).max()))


def _sites(values, mask, w, theta, rho, covs, pr):
    cm = CliffMap(centres=jnp.zeros((len(w), 2)), weights=jnp.asarray(w), means=jnp.stack([theta, rho], -1),
                  covs=jnp.asarray(covs), mask=jnp.ones(w.shape, bool), observation_ratio=jnp.ones(len(w)),
                  motion_ratio=jnp.ones(len(w)), counts=jnp.asarray(mask.sum(1), jnp.int32))
    sites, theta_ref, _ = init_values(cm, mask.sum(1), pr)
    rng = np.random.default_rng(5)  # move off the init point so that every term matters
    sites["mu_theta_offset"] = sites["mu_theta_offset"] + jnp.asarray(rng.normal(0, 0.3, (3, len(w))), jnp.float32)
    return sites, theta_ref


def test_model_likelihood_paths_agree():
    """cell_model with the swgmm site, with the fast factor, and bucket_model: same log density and gradient."""
    pr = Priors()
    values, mask, *p = _random_case(seed=1)
    sites, theta_ref = _sites(values, mask, *p, pr)

    def density(model, args, kwargs):
        return jax.jit(jax.value_and_grad(lambda s: log_density(model, args, kwargs, s)[0]))(sites)

    ref = density(cell_model, (values, mask, pr), {"theta_ref": theta_ref})
    fast = density(cell_model, (values, mask, pr), {"theta_ref": theta_ref, "likelihood": "fast"})
    from bayes_cliff.maps.cells import CellObservations

    cells = CellObservations(np.zeros((3, 2)), values, mask, mask.sum(1), np.ones(3), np.ones(3))
    buckets = make_buckets(cells, row_length=8)
    rows = density(bucket_model, (buckets, theta_ref), {"n_cells": 3, "priors": pr})
    for other in (fast, rows):
        np.testing.assert_allclose(other[0], ref[0], rtol=1e-5)
        for name in LATENT_SITES:
            np.testing.assert_allclose(other[1][name], ref[1][name], rtol=1e-3, atol=1e-3)


def test_model_prior_is_the_inverse_wishart_of_priors(tiny):
    """log density of the model's sites = log_joint + the Jacobian of (w, φ, μρ, L) -> (w, μθ, μρ, Σ).

    With Σ⁻¹ = L Lᵀ (2×2): log p(L) = log p(Σ) + log 4 − 4 log L₀₀ − 5 log L₁₁, so this checks that the
    WishartCholesky site is exactly Σ ~ InverseWishart(ν, Ψ) and φ, μρ are the priors of priors.py.
    """
    pr = Priors()
    values, mask, w, theta, rho, covs = _random_case(seed=2)
    sites, theta_ref = _sites(values, mask, w, theta, rho, covs, pr)

    @jax.jit
    def both(sites):
        model_lp = log_density(cell_model, (values, mask, pr), {"theta_ref": theta_ref}, sites)[0]
        lt = sites["precision_tril"]
        jac = jnp.sum(jnp.log(4.0) - 4 * jnp.log(lt[..., 0, 0]) - 5 * jnp.log(lt[..., 1, 1]))
        return model_lp, jnp.sum(log_joint(site_values_to_params(sites, theta_ref), values, mask, pr)) + jac

    model_lp, want = both(sites)
    np.testing.assert_allclose(model_lp, want, rtol=1e-5)
