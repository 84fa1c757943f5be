"""float32 (the package's JAX default) against float64 references, with the tolerances docs/hardening.md states.

- EM on a large cell (8,000 observations): ``fit_em`` (float32, JAX) against ``fit_em_loop`` (float64, NumPy) from
  the same initialisation;
- KL: the float32 per-sample log-density ratios of ``kl._mc_terms`` against float64 NumPy densities at the same draws;
- ``SemiWrappedNormal.log_prob`` far in the tails (up to 1,000 sd) against float64;
- CVM rollout positions over 150 steps against the float64 closed form.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.special import logsumexp

from bayes_cliff.loops.em import fit_em_loop
from bayes_cliff.maps.cells import gather_cells
from bayes_cliff.maps.cliffmap import CliffMap
from bayes_cliff.maps.distributions import SemiWrappedNormal, swgmm
from bayes_cliff.maps.em import fit_em
from bayes_cliff.maps.priors import Priors
from bayes_cliff.prediction.rollout import rollout

TWO_PI = 2.0 * np.pi


def cov2(sd_t, sd_r, corr):
    return np.array([[sd_t**2, corr * sd_t * sd_r], [corr * sd_t * sd_r, sd_r**2]])


def swn_logpdf64(value, loc, cov, windings=10):
    """float64 log-density of the semi-wrapped normal: the direct sum of the bivariate normal over the 2W + 1 copies
    θ + 2πk nearest the conditional mean of θ given ρ (W = 10: 21 windings, exact in float64 for σθ|ρ < 20 rad)."""
    value, loc, cov = (np.asarray(a, np.float64) for a in (value, loc, cov))
    d_t = value[..., 0] - loc[..., 0]
    d_r = value[..., 1] - loc[..., 1]
    tt, tr, rr = cov[..., 0, 0], 0.5 * (cov[..., 0, 1] + cov[..., 1, 0]), cov[..., 1, 1]
    det = tt * rr - tr * tr
    k0 = np.round((tr / rr * d_r - d_t) / TWO_PI)  # the copy nearest the conditional mean
    terms = []
    for j in range(-windings, windings + 1):
        t = d_t + TWO_PI * (k0 + j)
        terms.append(-0.5 * (rr * t * t - 2 * tr * t * d_r + tt * d_r * d_r) / det)
    return logsumexp(np.stack(terms), axis=0) - 0.5 * np.log(det) - np.log(TWO_PI)


def swgmm_logpdf64(value, weights, means, covs, mask):
    """float64 log-density of a mixture: value (..., 2); weights (..., K); means (..., K, 2); covs (..., K, 2, 2)."""
    comp = swn_logpdf64(np.asarray(value)[..., None, :], means, covs)
    w = np.where(mask, np.asarray(weights, np.float64), 0.0)
    with np.errstate(divide="ignore"):
        return logsumexp(np.log(w) + comp, axis=-1)


# ------------------------------------------------------------------------------------------------ EM on a large cell
N_LARGE = 8000  # 125 rows of 64: the 128-row bucket tests/test_em.py compiles (K = 2)
#: measured (8k / 64k / 256k observations): weights 9e-8 / 5e-7 / 7e-7, means 3e-8 / 6e-8 / 2e-7, covariances
#: 2e-7 / 7e-7 / 8e-7 relative, log posterior 4e-6 / 2e-6 / 1e-6 relative; the tolerances keep a 10x margin
EM_TOL = {"weights": 1e-5, "means": 1e-5, "covs_rel": 1e-5, "log_posterior_rel": 4e-5}


@pytest.fixture(scope="module")
def large_cell():
    """One cell of 8,000 observations from two overlapping components on both sides of the 0/2π seam (EM needs
    ~20 iterations from k-means++ here), headings in [-π, π)."""
    rng = np.random.default_rng(3)
    w, mu, cov = (0.55, 0.45), ((6.1, 1.2), (0.5, 0.95)), (cov2(0.25, 0.15, 0.3), cov2(0.3, 0.12, -0.2))
    comp = rng.choice(2, size=N_LARGE, p=w)
    draws = [rng.multivariate_normal(mu[k], cov[k], N_LARGE) for k in (0, 1)]
    v = np.where(comp[:, None] == 0, draws[0], draws[1])
    h = np.mod(v[:, 0] + np.pi, TWO_PI) - np.pi
    x, y = rng.uniform(-0.2, 0.2, N_LARGE), rng.uniform(-0.2, 0.2, N_LARGE)
    return gather_cells(x, y, h, v[:, 1], resolution=1.0, radius=0.4, min_count=5, min_speed=-np.inf)


def test_em_float32_matches_float64_on_a_large_cell(large_cell):
    assert large_cell.n_cells == 1 and large_cell.counts[0] == N_LARGE
    priors, key = Priors(n_components=2), jax.random.key(0)
    f32, info32 = fit_em(large_cell, priors, key, max_iter=300, tol=1e-6, progress=False, return_info=True)
    f64, info64 = fit_em_loop(large_cell, priors, key, max_iter=300, tol=1e-6, return_info=True)
    assert info32.converged.all() and info64.converged.all() and info64.n_iter[0] >= 10
    assert info32.n_iter[0] == info64.n_iter[0]
    w32, w64 = np.asarray(f32.weights, np.float64), np.asarray(f64.weights, np.float64)
    assert np.abs(w32 - w64).max() < EM_TOL["weights"]
    m32, m64 = np.asarray(f32.means, np.float64), np.asarray(f64.means, np.float64)
    d_theta = np.abs(np.mod(m32[..., 0] - m64[..., 0] + np.pi, TWO_PI) - np.pi)
    assert d_theta.max() < EM_TOL["means"] and np.abs(m32[..., 1] - m64[..., 1]).max() < EM_TOL["means"]
    c32, c64 = np.asarray(f32.covs, np.float64), np.asarray(f64.covs, np.float64)
    assert (np.abs(c32 - c64) <= EM_TOL["covs_rel"] * np.abs(c64).max((-1, -2), keepdims=True)).all()
    lp32, lp64 = float(info32.log_posterior[0]), float(info64.log_posterior[0])
    assert abs(lp32 - lp64) <= EM_TOL["log_posterior_rel"] * abs(lp64) + 1e-2, (lp32, lp64)


# ------------------------------------------------------------------------------------------------ KL
N_KL, C_KL = 4000, 4


def _kl_maps(eps: float):
    """Two maps over the same 4 cells, K = 2; q is p with every component's mean moved by ``eps`` sd."""
    rng = np.random.default_rng(5)
    w = rng.dirichlet([2, 2], C_KL)
    means = np.stack([rng.uniform(0, TWO_PI, (C_KL, 2)), rng.uniform(0.5, 1.5, (C_KL, 2))], -1)
    sd = np.stack([rng.uniform(0.05, 1.2, (C_KL, 2)), rng.uniform(0.05, 0.4, (C_KL, 2))], -1)
    corr = rng.uniform(-0.6, 0.6, (C_KL, 2))
    covs = np.stack([np.stack([sd[..., 0] ** 2, corr * sd[..., 0] * sd[..., 1]], -1),
                     np.stack([corr * sd[..., 0] * sd[..., 1], sd[..., 1] ** 2], -1)], -2)
    f32 = lambda a: jnp.asarray(a, jnp.float32)  # noqa: E731

    def make(m):
        return CliffMap(centres=f32(np.stack([np.arange(C_KL), np.zeros(C_KL)], -1)), weights=f32(w), means=f32(m),
                        covs=f32(covs), mask=jnp.ones((C_KL, 2), bool), observation_ratio=f32(np.ones(C_KL)),
                        motion_ratio=f32(np.ones(C_KL)), counts=jnp.zeros(C_KL, jnp.int32))

    return make(means), make(means + eps * sd)


@jax.jit
def _log_ratio32(x, wp, mp, cp, kp, wq, mq, cq, kq):
    """What kl._mc_terms computes after drawing x ~ p: log p(x) - log q(x), float32."""
    return swgmm(wp, mp, cp, kp).log_prob(x) - swgmm(wq, mq, cq, kq).log_prob(x)


def _draw64(cmap, n, rng):
    """x ~ the map's mixtures (NumPy, float64): (n, cells, 2), θ wrapped to [0, 2π)."""
    w, means, covs = (np.asarray(a, np.float64) for a in (cmap.weights, cmap.means, cmap.covs))
    c = w.shape[0]
    comp = (rng.random((n, c, 1)) > np.cumsum(w, -1)[None]).sum(-1).clip(0, w.shape[1] - 1)
    mu = np.take_along_axis(means[None], comp[..., None, None], 2)[:, :, 0]
    chol = np.linalg.cholesky(np.take_along_axis(covs[None], comp[..., None, None, None], 2)[:, :, 0])
    x = mu + np.einsum("ncij,ncj->nci", chol, rng.normal(size=(n, c, 2)))
    x[..., 0] = np.mod(x[..., 0], TWO_PI)
    return x


@pytest.mark.parametrize("eps", [1.0, 1e-2, 1e-4])
def test_kl_float32_log_ratios_match_float64(eps):
    """Per draw, float32 log p − log q is within 2e-6·(1 + |log p|) nats of float64; the per-cell mean (taken in
    float64 by kl._kl_cells) is off by far less than its Monte Carlo standard error, even for KL ~ 1e-8 nats."""
    p, q = _kl_maps(eps)
    x = _draw64(p, N_KL, np.random.default_rng(1)).astype(np.float32)
    d32 = np.asarray(_log_ratio32(jnp.asarray(x), p.weights, p.means, p.covs, p.mask, q.weights, q.means, q.covs,
                                  q.mask), np.float64)
    lp64 = swgmm_logpdf64(x, *(np.asarray(a) for a in (p.weights, p.means, p.covs, p.mask)))
    lq64 = swgmm_logpdf64(x, *(np.asarray(a) for a in (q.weights, q.means, q.covs, q.mask)))
    d64 = lp64 - lq64
    scale = 1.0 + np.maximum(np.abs(lp64), np.abs(lq64))
    assert (np.abs(d32 - d64) <= 2e-6 * scale).all(), np.abs(d32 - d64).max()
    se = d64.std(0, ddof=1) / np.sqrt(N_KL)
    bias = np.abs(d32.mean(0) - d64.mean(0))
    assert (bias <= 1e-6 * (1.0 + np.abs(lp64).mean(0))).all(), bias
    if eps >= 1e-2:
        assert (bias < 0.05 * se).all(), (bias, se)


# ------------------------------------------------------------------------------------------------ log_prob tails
Z_TAIL = np.array([0.0, 3.0, 10.0, 30.0, 100.0, 1000.0])
SPREADS = [(0.01, 0.02, 0.0), (0.001, 0.001, 0.0), (0.3, 0.2, 0.5), (1.5, 1.0, -0.9), (1.0, 0.05, 0.99)]


@jax.jit
def _tail_lp(loc, cov, value):
    return SemiWrappedNormal(loc, covariance_matrix=cov).log_prob(value)


@pytest.mark.parametrize("spread", SPREADS, ids=[f"sd{s[0]}-{s[1]}-r{s[2]}" for s in SPREADS])
def test_log_prob_far_in_the_tails_matches_float64(spread):
    cov = cov2(*spread)
    loc = np.array([2.0, 1.3])
    rho = loc[1] + np.concatenate([Z_TAIL, -Z_TAIL]) * spread[1]
    theta = loc[0] + np.array([0.0, 0.5, np.pi, -np.pi + 1e-3, 3.0, -2.0]) * min(1.0, 3 * spread[0])
    th, rh = np.meshgrid(theta, rho, indexing="ij")
    value = np.stack([th, rh], -1)
    lp32 = np.asarray(_tail_lp(jnp.asarray(loc, jnp.float32), jnp.asarray(cov, jnp.float32),
                               jnp.asarray(value, jnp.float32)), np.float64)
    # the float64 reference at the float32-rounded inputs (input rounding is not the density's error)
    lp64 = swn_logpdf64(np.asarray(value, np.float32), np.asarray(loc, np.float32), np.asarray(cov, np.float32))
    assert np.isfinite(lp32).all()
    # float32: ~4e-7 relative, growing like eps / (1 - corr²) (cancellation in ρ - b·z1); 1.7e-6 at corr 0.99
    rel = 1e-6 * max(2.0, 0.2 / (1.0 - spread[2] ** 2))
    assert (np.abs(lp32 - lp64) <= rel * np.abs(lp64) + 2e-5).all(), np.abs(lp32 - lp64).max()


# ------------------------------------------------------------------------------------------------ rollout positions
def test_cvm_positions_over_150_steps_match_float64():
    rng = np.random.default_rng(2)
    p, steps, dt = 64, 150, 0.4
    xy = rng.uniform(-60, 80, (p, 2))
    speed, heading = rng.uniform(0.2, 2.5, p), rng.uniform(-np.pi, np.pi, p)
    out = rollout(jax.random.key(0), jnp.asarray(xy, jnp.float32), jnp.asarray(speed, jnp.float32),
                  jnp.asarray(heading, jnp.float32), None, n_steps=steps, samples=1, dt=dt, beta=1.0)
    k = np.arange(steps)
    h32 = np.asarray(jnp.asarray(heading, jnp.float32), np.float64)
    s32 = np.asarray(jnp.asarray(speed, jnp.float32), np.float64)
    ex = xy[:, :1] + s32[:, None] * np.cos(h32)[:, None] * dt * k
    ey = xy[:, 1:] + s32[:, None] * np.sin(h32)[:, None] * dt * k
    err = np.hypot(np.asarray(out["x"])[:, 0] - ex, np.asarray(out["y"])[:, 0] - ey)
    assert err.max() < 1e-3, err.max()  # metres, after 60 s at up to 2.5 m/s from up to 80 m out
