"""SemiWrappedNormal and swgmm: normalisation, shapes, sampling moments, periodicity, masking."""

from __future__ import annotations

from functools import partial

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from bayes_cliff.angles import wrap_pi as wrap_angle
from bayes_cliff.angles import wrap_positive
from bayes_cliff.maps.distributions import SemiWrappedNormal, swgmm

TWO_PI = 2 * np.pi
#: RBG keys: the same statistics as threefry, but far cheaper to compile on CPU (test time)
KEY = partial(jax.random.key, impl="rbg")


def _cov(s_t, s_r, corr):
    return np.array([[s_t**2, corr * s_t * s_r], [corr * s_t * s_r, s_r**2]], np.float32)


CASES = [
    ((1.0, 1.2), _cov(0.3, 0.2, 0.0)),
    ((0.05, 0.8), _cov(0.6, 0.3, 0.5)),  # straddles the seam
    ((6.2, 1.5), _cov(1.2, 0.4, -0.7)),  # wide, correlated, near 2π
]


def test_integrates_to_one():
    mu = np.array([c[0] for c in CASES], np.float32)
    cov = np.stack([c[1] for c in CASES])
    d = SemiWrappedNormal(jnp.array(mu), covariance_matrix=jnp.array(cov))  # batch of the three cases
    n_t, n_r = 721, 801
    theta = (np.arange(n_t) + 0.5) * TWO_PI / n_t
    u = np.linspace(-9, 9, n_r)  # ρ = μρ + u σρ per case
    s_r = np.sqrt(cov[:, 1, 1])
    tt, uu = np.meshgrid(theta, u, indexing="ij")
    rho = mu[:, 1] + uu[..., None] * s_r  # (n_t, n_r, 3)
    value = np.stack([np.broadcast_to(tt[..., None], rho.shape), rho], -1).astype(np.float32)
    p = np.exp(np.asarray(d.log_prob(jnp.asarray(value)), np.float64))
    total = p.sum((0, 1)) * (TWO_PI / n_t) * (u[1] - u[0]) * s_r
    np.testing.assert_allclose(total, 1.0, atol=2e-3)


def test_batch_shapes_and_broadcasting():
    loc = jnp.zeros((4, 3, 2)) + jnp.array([1.0, 1.0])
    cov = jnp.broadcast_to(jnp.eye(2) * 0.1, (3, 2, 2))

    @jax.jit
    def run(key):
        d = SemiWrappedNormal(loc, covariance_matrix=cov)
        d2 = SemiWrappedNormal(jnp.array([0.0, 1.0]), scale_tril=jnp.linalg.cholesky(cov))
        return d.log_prob(jnp.zeros((5, 1, 1, 2))), d.sample(key, (7,)), d2.covariance_matrix

    lp, s, c2 = run(KEY(0))
    d = SemiWrappedNormal(loc, covariance_matrix=cov)
    assert d.batch_shape == (4, 3) and d.event_shape == (2,)
    assert SemiWrappedNormal(jnp.array([0.0, 1.0]), covariance_matrix=cov).batch_shape == (3,)
    assert lp.shape == (5, 4, 3) and s.shape == (7, 4, 3, 2)
    assert SemiWrappedNormal.infer_shapes((4, 3, 2), (3, 2, 2)) == ((4, 3), (2,))
    np.testing.assert_allclose(c2, cov, rtol=1e-6)
    with pytest.raises(ValueError):
        SemiWrappedNormal(jnp.zeros(2))


def test_matches_explicit_sum_of_normals():
    from scipy.stats import multivariate_normal

    mu, cov = np.array([0.2, 1.0]), _cov(0.8, 0.3, 0.4)
    d = SemiWrappedNormal(jnp.array(mu, jnp.float32), covariance_matrix=jnp.array(cov), windings=2)
    x = np.array([[6.0, 1.1], [0.1, 0.7], [3.3, 1.0]])
    want = sum(multivariate_normal(mu, cov).pdf(x + [TWO_PI * k, 0.0]) for k in range(-4, 5))
    np.testing.assert_allclose(np.exp(d.log_prob(jnp.array(x, jnp.float32))), want, rtol=2e-4)


def test_sample_moments():
    mu, cov = np.array([6.1, 1.3]), _cov(0.25, 0.15, 0.6)
    d = SemiWrappedNormal(jnp.array(mu, jnp.float32), covariance_matrix=jnp.array(cov))
    n = 200_000
    x = np.asarray(d.sample(KEY(1), (n,)), np.float64)
    assert x[:, 0].min() >= 0 and x[:, 0].max() < TWO_PI
    dt = np.asarray(wrap_angle(x[:, 0] - mu[0]))
    emp = np.cov(np.stack([dt, x[:, 1] - mu[1]]))
    se = 5 * np.sqrt(np.diag(cov) / n)
    assert abs(dt.mean()) < se[0] and abs(x[:, 1].mean() - mu[1]) < se[1]
    np.testing.assert_allclose(emp, cov, atol=5 * cov.max() * np.sqrt(2 / n))


def test_theta_periodic():
    d = SemiWrappedNormal(jnp.array([0.3, 1.0]), covariance_matrix=jnp.array(_cov(0.5, 0.2, 0.3)))
    v = jnp.array([[0.1, 1.0], [3.0, 0.9], [6.0, 1.2]])
    lp = d.log_prob(v)
    for shift in (TWO_PI, -TWO_PI, 2 * TWO_PI):
        np.testing.assert_allclose(d.log_prob(v + jnp.array([shift, 0.0])), lp, atol=1e-4)


def test_wrap_helpers():
    x = jnp.array([-1e-9, -np.pi, np.pi, 7.0, -7.0])
    w = wrap_positive(x)
    assert bool(((w >= 0) & (w < TWO_PI)).all())
    a = wrap_angle(x)
    assert bool(((a >= -np.pi) & (a < np.pi)).all())


def test_swgmm_mask_and_normalisation():
    w = jnp.array([[0.7, 0.3, 0.0], [0.0, 0.0, 0.0]])
    means = jnp.array([[[0.1, 1.0], [3.0, 0.5], [jnp.nan, jnp.nan]], [[0.0, 0.0]] * 3])
    covs = jnp.stack([jnp.eye(2) * 0.05] * 2 + [jnp.full((2, 2), jnp.nan)])
    covs = jnp.stack([covs, covs])
    mask = jnp.array([[True, True, False], [False, False, False]])
    v = jnp.array([0.4, 0.8])

    @jax.jit
    def run(w, key):  # one compile for everything below
        mix = swgmm(w, means, covs, mask)
        grad = jax.grad(lambda ww: swgmm(ww, means, covs, mask).log_prob(v)[0])(w)
        return mix.log_prob(v), mix.sample(key, (1000,)), grad

    lp, s, g = run(w, KEY(0))
    assert swgmm(w, means, covs, mask).batch_shape == (2,)
    assert lp.shape == (2,) and s.shape == (1000, 2, 2)
    assert np.isfinite(np.asarray(lp)).all() and np.isfinite(np.asarray(s)).all() and np.isfinite(np.asarray(g)).all()
    # the masked slot of row 0 is never drawn: every θ sample near 0.1 or 3.0
    near = np.minimum(np.abs(wrap_angle(s[:, 0, 0] - 0.1)), np.abs(wrap_angle(s[:, 0, 0] - 3.0)))
    assert float(near.max()) < 1.5
    # row 0 equals the explicit weighted sum of its two valid components
    from scipy.stats import multivariate_normal

    m0, c0, x = np.asarray(means[0]), np.asarray(covs[0]), np.asarray(v)
    dens = [sum(multivariate_normal(m0[j], c0[j]).pdf(x + [TWO_PI * k, 0]) for k in (-1, 0, 1)) for j in (0, 1)]
    np.testing.assert_allclose(lp[0], np.log(0.7 * dens[0] + 0.3 * dens[1]), rtol=1e-5)


def test_jit_pytree():
    d = SemiWrappedNormal(jnp.array([1.0, 1.0]), covariance_matrix=jnp.eye(2) * 0.1, windings=2)
    f = jax.jit(lambda dist, v: dist.log_prob(v))
    np.testing.assert_allclose(f(d, jnp.array([1.0, 1.0])), d.log_prob(jnp.array([1.0, 1.0])), rtol=1e-6)


# ------------------------------------------------------------------------------------------------ windings
def _direct_sum64(x, mu, cov, n_windings=21):
    """log Σ_k N((θ + 2πk, ρ); μ, Σ) over k = −10..10 (21 windings), float64, no re-centring."""
    from scipy.stats import multivariate_normal

    half = n_windings // 2
    dens = multivariate_normal(mu, cov).pdf
    return np.log(sum(dens(x + np.array([TWO_PI * k, 0.0])) for k in range(-half, half + 1)))


#: the published ATC map (atc-20121024-cliff.csv), location 1143: σθ = 4.7 rad, corr 0.98 with ρ
ATC_1143 = (np.array([1.375, 1.687]), np.array([[22.098, 0.5082], [0.5082, 0.0121]]))


def test_strongly_correlated_component_matches_a_direct_sum_of_21_windings():
    """The conditional mean of θ given ρ moves by Σθρ/Σρρ·Δρ = 13 rad here: a sum around μθ finds no mass (−31.16
    with W = 1); the density, centred on the conditional mean, gives the direct sum's −3.632."""
    mu, cov = ATC_1143
    x = np.array([1.921, 2.003])
    want = _direct_sum64(x, mu, cov)
    assert want == pytest.approx(-3.632, abs=5e-4)
    for windings in (None, 1, 2):
        d = SemiWrappedNormal(jnp.array(mu, jnp.float32), covariance_matrix=jnp.array(cov, jnp.float32),
                              windings=windings)
        assert float(d.log_prob(jnp.array(x, jnp.float32))) == pytest.approx(want, abs=2e-5)


@pytest.mark.parametrize("sd_t, sd_r, corr", [(0.3, 0.2, 0.5), (1.5, 0.3, -0.9), (2.5, 0.2, 0.0), (4.0, 0.2, 0.3),
                                              (4.7, 0.11, 0.98)])
def test_exact_density_matches_direct_sum_everywhere(sd_t, sd_r, corr):
    """windings=None is exact to float32 for every spread: narrow (winding sum) and wide (Fourier series) alike."""
    rng = np.random.default_rng(0)
    mu, cov = np.array([5.9, 1.2]), _cov(sd_t, sd_r, corr).astype(np.float64)
    x = np.stack([rng.uniform(0, TWO_PI, 64), mu[1] + sd_r * rng.normal(0, 2.5, 64)], -1)
    want = np.array([_direct_sum64(xi, mu, cov, 41) for xi in x])
    d = SemiWrappedNormal(jnp.array(mu, jnp.float32), covariance_matrix=jnp.array(cov, jnp.float32))
    got = np.asarray(d.log_prob(jnp.asarray(x, jnp.float32)), np.float64)
    np.testing.assert_allclose(got, want, rtol=2e-6, atol=2e-5)


def test_windings_needed():
    from bayes_cliff.maps.distributions import windings_needed

    assert windings_needed(0.5) == 1 and windings_needed(2.0) == 2 and windings_needed(3.5) == 3
