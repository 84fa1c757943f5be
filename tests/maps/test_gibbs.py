"""The blocked Gibbs posterior: exact conjugate cases, wider than conditional draws where components overlap,
the seam, reproducibility, bad cells, the collapsed component moves (prior kept, same posterior as the data
augmentation, Jacobian)."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from bayes_cliff.angles import wrap_pi
from bayes_cliff.maps.cells import RaggedCells
from bayes_cliff.maps.em import fit_em
from bayes_cliff.maps.gibbs import gamma, gibbs_draws, inverse_wishart
from bayes_cliff.maps.laplace import conjugate_draws, fit_laplace
from tests.maps.conftest import PRIORS


def _cells(vals, people=None):
    counts = np.array([len(v) for v in vals])
    c = len(vals)
    return RaggedCells(centres=np.c_[np.arange(float(c)), np.zeros(c)], values=np.concatenate(vals).astype(np.float32),
                       offsets=np.r_[0, np.cumsum(counts)], counts=counts, observation_ratio=np.ones(c),
                       motion_ratio=np.ones(c), resolution=1.0, radius=1.0, people=people)


def _draw(rng, mean, cov, n):
    x = rng.multivariate_normal(mean, cov, n)
    x[:, 0] = np.mod(x[:, 0], 2 * np.pi)
    return x


@pytest.fixture(scope="module")
def known(svi_problem):
    """Gibbs on the shared six-cell problem (two separated components, one across the seam; one component)."""
    cells, init, truth, _ = svi_problem
    return gibbs_draws(cells, init, PRIORS, jax.random.key(0), num_draws=300, burn_in=50, thin=1, progress=False), truth


def test_gamma_and_inverse_wishart_have_their_moments():
    for a in (0.3, 2.0, 40.0):
        g, fallback = gamma(jax.random.key(1), jnp.full((40_000,), a))
        g = np.asarray(g, np.float64)
        assert int(fallback) == 0 and (g > 0).all()
        assert g.mean() == pytest.approx(a, rel=0.03) and g.var() == pytest.approx(a, rel=0.08)
    lam = jnp.asarray([[0.5, 0.1], [0.1, 0.2]])
    cov, _ = inverse_wishart(jax.random.key(2), jnp.full((40_000,), 12.0), jnp.broadcast_to(lam, (40_000, 2, 2)))
    np.testing.assert_allclose(np.asarray(cov, np.float64).mean(0), np.asarray(lam) / (12.0 - 3.0), rtol=0.04)


def test_separated_components_and_the_seam_are_recovered(known):
    (w, means, covs, active, info), (tw, tm, tc, tmask) = known
    np.testing.assert_array_equal(active, tmask)
    assert info.n_gamma_fallback == 0 and np.isfinite(means).all() and np.isfinite(covs).all()
    assert (means[..., 0] >= 0).all() and (means[..., 0] < 2 * np.pi).all()
    n = np.array([40, 160, 640, 40, 160, 640])[:, None] * tw
    for c, k in zip(*np.nonzero(tmask), strict=True):
        d = wrap_pi(means[:, c, k, 0] - tm[c, k, 0])  # slot 0 of cells 0-2 sits across 0/2π (θ = 0.05)
        sd_exact = np.sqrt(tc[c, k, 0, 0] / n[c, k])
        assert np.std(d) == pytest.approx(sd_exact, rel=0.35)  # not a spread over the circle at the seam
        assert abs(np.mean(d)) < 4 * sd_exact
        assert abs(means[:, c, k, 1].mean() - tm[c, k, 1]) < 4 * np.sqrt(tc[c, k, 1, 1] / n[c, k])
        assert w[:, c, k].mean() == pytest.approx(tw[c, k], abs=0.1)


def test_same_key_same_draws(svi_problem, known):
    cells, init, _, _ = svi_problem
    a = gibbs_draws(cells, init, PRIORS, jax.random.key(0), num_draws=300, burn_in=50, thin=1, progress=False)
    b = gibbs_draws(cells, init, PRIORS, jax.random.key(5), num_draws=300, burn_in=50, thin=1, progress=False)
    for x, y, z in zip(a[:3], known[0][:3], b[:3], strict=True):
        np.testing.assert_array_equal(x, y)
        assert not np.array_equal(x, z)


@pytest.mark.slow
def test_one_component_matches_the_exact_conjugate_posterior_also_tempered():
    """One component: given all rows in it, the chain's (μ, Σ) is the conjugate posterior; s = 1/4 (people
    counted) as conjugate_draws tempers it."""
    rng = np.random.default_rng(0)
    cells = _cells([_draw(rng, [0.1, 1.2], [[0.09, 0.01], [0.01, 0.04]], 24),
                    _draw(rng, [3.0, 1.0], [[0.04, 0.0], [0.0, 0.04]], 200)])
    pri = dataclasses.replace(PRIORS, n_components=1)
    em = fit_em(cells, pri, jax.random.key(0), progress=False)
    n_k = np.asarray(em.weights) * np.asarray(cells.counts)[:, None]
    for s in (np.ones(2), np.full(2, 0.25)):
        w, m, c, _, _ = gibbs_draws(cells, em, pri, jax.random.key(1), scale=s, num_draws=3000, burn_in=20, thin=1,
                                    progress=False)
        mc, cc = conjugate_draws(np.asarray(em.means), np.asarray(em.covs), n_k, s, pri, jax.random.key(2), 6000)
        assert np.allclose(w, 1.0)
        centre = np.asarray(em.means[..., 0])
        for a, b in ((wrap_pi(m[..., 0] - centre), wrap_pi(mc[..., 0] - centre)), (m[..., 1], mc[..., 1])):
            np.testing.assert_allclose(a.std(0), b.std(0), rtol=0.12)
            np.testing.assert_allclose(a.mean(0), b.mean(0), atol=float(0.15 * b.std(0).max()))
        for a, b in ((c[..., 0, 0], cc[..., 0, 0]), (c[..., 1, 1], cc[..., 1, 1])):  # heavy tails: quartiles
            np.testing.assert_allclose(np.percentile(a, [25, 50, 75], 0), np.percentile(b, [25, 50, 75], 0),
                                       rtol=0.08)


@pytest.mark.slow
def test_overlapping_components_are_wider_than_the_conditional_draws():
    """Two components 0.8 rad apart (σθ 0.25): which observation belongs where is uncertain, so the means spread
    more than at EM's responsibilities held fixed (the conjugate draws; about 2× here)."""
    rng = np.random.default_rng(4)
    cov = [[0.0625, 0.0], [0.0, 0.04]]
    x = np.r_[_draw(rng, [2.0, 1.2], cov, 100), _draw(rng, [2.8, 1.1], cov, 100)]
    cells = _cells([x])
    pri = dataclasses.replace(PRIORS, n_components=2)
    em = fit_em(cells, pri, jax.random.key(0), progress=False)
    assert int(np.asarray(em.mask).sum()) == 2
    _, m, _, _, _ = gibbs_draws(cells, em, pri, jax.random.key(1), num_draws=1000, burn_in=100, thin=2, progress=False)
    n_k = np.asarray(em.weights) * 200
    mc, _ = conjugate_draws(np.asarray(em.means), np.asarray(em.covs), n_k, np.ones(1), pri, jax.random.key(2), 4000)
    sd_g = np.std(wrap_pi(m[..., 0] - np.asarray(em.means[..., 0])), 0)
    sd_c = np.std(wrap_pi(mc[..., 0] - np.asarray(em.means[..., 0])), 0)
    assert (sd_g > 1.3 * sd_c).all()


@pytest.mark.slow
def test_bad_cells_through_fit_laplace_give_finite_draws():
    """One observation, identical observations, all headings equal with spread speeds, and a location without any
    component, through the default posterior map (people counted: s < 1, the exact power-posterior step): finite
    draws, prior-only slots as for the other options."""
    vals = [np.array([[2.0, 1.0]]), np.tile([[1.0, 1.2]], (20, 1)), np.c_[np.full(30, 4.0), np.linspace(0.5, 2, 30)],
            np.array([[4.0, 0.8], [4.1, 0.9]])]
    cells = _cells(vals, people=np.array([1, 2, 3, 1]))
    pri = dataclasses.replace(PRIORS, n_components=2)
    em = fit_em(cells, pri, jax.random.key(0), progress=False)
    em = dataclasses.replace(em, mask=em.mask.at[3].set(False), weights=em.weights.at[3].set(0.0))
    post, info = fit_laplace(cells, em, pri, jax.random.key(1), num_draws=40, progress=False, return_info=True)
    assert info.gibbs is not None  # the default posterior map is the Gibbs one
    for a in (post.weights, post.means, post.covs):
        assert np.isfinite(np.asarray(a)).all()
    assert np.asarray(jnp.linalg.eigvalsh(post.covs[post.mask])).min() > 0
    assert info.gibbs.n_gamma_fallback == 0 and post.n_draws == 40
    np.testing.assert_array_equal(np.asarray(post.prior_only), ~np.asarray(em.mask))
    assert not np.asarray(post.fitted().mask)[:, 3].any()
    lp = np.asarray(post.log_prob(np.array([2.0, 1.0, 4.0, 4.0]), np.array([1.0, 1.2, 1.0, 0.8]), np.arange(4)))
    assert np.isfinite(lp).all()


def test_the_weight_move_jacobian_is_exact():
    """w_k ← w_k e^η / Z, the others / Z (Z = 1 + w_k (e^η − 1)) has Jacobian e^η / Z^K on the simplex (K = 3 by
    finite differences in the free coordinates (w_1, w_2))."""
    w, eta = np.array([0.2, 0.5, 0.3]), 0.7

    def move(f):
        ww = np.r_[f, 1.0 - f.sum()]
        out = ww.copy()
        out[0] *= np.exp(eta)
        return (out / (1.0 + ww[0] * np.expm1(eta)))[:2]

    h = 1e-6
    jac = np.stack([(move(w[:2] + h * e) - move(w[:2] - h * e)) / (2 * h) for e in np.eye(2)], -1)
    assert np.linalg.det(jac) == pytest.approx(np.exp(eta) / (1.0 + 0.2 * np.expm1(eta)) ** 3, rel=1e-6)


def _move_chain(cells, em, pri, s, n_draws, per_draw, key):
    """(weights, means, covs) every ``per_draw`` collapsed component moves alone (no data augmentation)."""
    from bayes_cliff.maps import gibbs
    from bayes_cliff.maps.cells import pack_rows

    point = em.posterior_mean()
    active = np.asarray(point.mask, bool)
    pk = pack_rows(cells, 64)
    steps = gibbs.move_steps(point.weights, point.covs, cells.counts, np.maximum(s, 1.0 / cells.counts), active)
    data = gibbs.Data(jnp.asarray(pk.values), jnp.asarray(pk.mask), jnp.asarray(pk.row_cell),
                      jnp.asarray(s, jnp.float32), jnp.asarray(active), jnp.asarray(steps))
    st = gibbs._start(point, active)
    st = st._replace(loglik=gibbs.log_likelihood(st, data, 1))

    def step(x, k):
        x = jax.lax.fori_loop(0, per_draw, lambda i, y: gibbs.component_move(y, data, jax.random.fold_in(k, i), pri,
                                                                              1), x)
        return x, (x.weights, x.means, x.covs)

    out = jax.jit(lambda st, keys: jax.lax.scan(step, st, keys)[1])(st, jax.random.split(key, n_draws))
    return tuple(np.asarray(a, np.float64) for a in out)


def _two_components():
    rng = np.random.default_rng(7)
    x = np.r_[_draw(rng, [1.0, 1.0], [[2.25, 0.0], [0.0, 0.09]], 30),  # broad: σθ 1.5 rad
              _draw(rng, [4.0, 1.3], [[0.04, 0.0], [0.0, 0.02]], 20)]
    cells = _cells([x], people=np.array([25]))
    pri = dataclasses.replace(PRIORS, n_components=2)
    return cells, pri, fit_em(cells, pri, jax.random.key(0), progress=False)


@pytest.mark.slow
def test_collapsed_moves_alone_sample_the_prior_without_data():
    """s = 0: the moves alone must leave the prior invariant: Dirichlet(0.5, 0.5) weights (mean 1/2, variance 1/8),
    Σ ~ IW(ν, Ψ) (quartiles of Σθθ, Σρρ; correlation centred on 0)."""
    from bayes_cliff.maps.gibbs import inverse_wishart

    cells, pri, em = _two_components()
    w, _, c = (a[300:, 0] for a in _move_chain(cells, em, pri, np.zeros(1), 3000, 50, jax.random.key(3)))
    np.testing.assert_allclose(w.mean(0), 0.5, atol=0.05)
    np.testing.assert_allclose(w.var(0), 0.125, rtol=0.15)
    iw, _ = inverse_wishart(jax.random.key(5), jnp.full((50_000,), pri.cov_df),
                            jnp.broadcast_to(jnp.asarray(pri.psi()), (50_000, 2, 2)))
    iw = np.asarray(iw, np.float64)
    for i in (0, 1):
        ref = np.percentile(iw[:, i, i], [25, 50, 75])
        for k in (0, 1):
            np.testing.assert_allclose(np.percentile(c[:, k, i, i], [25, 50, 75]), ref, rtol=0.15)
    assert np.abs(np.median(c[..., 0, 1] / np.sqrt(c[..., 0, 0] * c[..., 1, 1]), 0)).max() < 0.1


@pytest.mark.slow
def test_collapsed_moves_alone_sample_the_same_power_posterior_as_the_data_augmentation():
    """A broad component (σθ 1.5 rad) beside a narrow one, s = 1/2: a chain of collapsed component moves only
    (z and j summed out) and the data-augmentation chain with and without the moves give the same posterior means
    and sds of the weights and means (three exact kernels of one target)."""
    cells, pri, em = _two_components()
    assert int(np.asarray(em.mask).sum()) == 2
    s = np.array([0.5])
    runs = [gibbs_draws(cells, em, pri, jax.random.key(k), scale=s, num_draws=1500, burn_in=200, thin=8, moves=m,
                        relabel=False, progress=False)[:3] for k, m in ((1, 0), (2, 1))]
    runs.append(tuple(a[200:] for a in _move_chain(cells, em, pri, s, 1700, 20, jax.random.key(3))))
    centre = np.asarray(em.posterior_mean().means[..., 0])
    summ = [(w[:, 0].mean(0), wrap_pi(m[..., 0] - centre)[:, 0], m[:, 0, :, 1]) for w, m, _ in runs]
    ref_w, ref_t, ref_r = summ[0]
    for w, t, r in summ[1:]:
        np.testing.assert_allclose(w, ref_w, atol=0.05)
        np.testing.assert_allclose(t.std(0), ref_t.std(0), rtol=0.25)
        np.testing.assert_allclose(r.std(0), ref_r.std(0), rtol=0.25)
        np.testing.assert_allclose(t.mean(0), ref_t.mean(0), atol=float(0.3 * ref_t.std(0).max()))
        np.testing.assert_allclose(r.mean(0), ref_r.mean(0), atol=float(0.3 * ref_r.std(0).max()))
    assert ref_t.std(0).max() > 0.2  # the broad component's μθ is spread (not a concentrated case)


@pytest.mark.parametrize("power", ["exact", "composite"])
def test_moves_run_with_either_power_and_are_counted(power):
    """``moves=1`` with the exact target counts its acceptance; the composite target takes no moves (NaN)."""
    rng = np.random.default_rng(1)
    cells = _cells([_draw(rng, [1.0, 1.0], [[0.1, 0.0], [0.0, 0.04]], 40)], people=np.array([10]))
    pri = dataclasses.replace(PRIORS, n_components=2)
    em = fit_em(cells, pri, jax.random.key(0), progress=False)
    w, m, c, _, info = gibbs_draws(cells, em, pri, jax.random.key(1), scale=np.array([0.25]), num_draws=20,
                                   power=power, moves=1, progress=False)
    assert np.isfinite(w).all() and np.isfinite(m).all() and np.isfinite(c).all()
    assert (0.0 < info.move_acceptance < 1.0) if power == "exact" else np.isnan(info.move_acceptance)
