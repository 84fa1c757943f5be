"""The Laplace posterior map: recovers known posteriors, keeps the point map's labels, survives bad cells."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from bayes_cliff.maps.cells import RaggedCells
from bayes_cliff.maps.laplace import effective_counts, fit_laplace, from_unconstrained, to_unconstrained
from bayes_cliff.maps.posterior import centre_angles
from tests.maps.conftest import PRIORS


@pytest.fixture(scope="module")
def laplace_fit(svi_problem):
    cells, init, _, _ = svi_problem
    return fit_laplace(cells, init, PRIORS, jax.random.key(0), num_draws=400, newton_steps=2, covariance="conjugate",
                       progress=False, return_info=True)


def test_round_trip_of_the_parametrisation(svi_problem):
    _, init, _, _ = svi_problem
    u, ref, active, free = to_unconstrained(init)
    w, mt, mr, cov = from_unconstrained(u, ref, active)
    act = np.asarray(init.mask)
    np.testing.assert_allclose(np.asarray(w)[act], np.asarray(init.weights)[act], rtol=1e-5)
    np.testing.assert_allclose(np.asarray(mr)[act], np.asarray(init.means[..., 1])[act], rtol=1e-6)
    np.testing.assert_allclose(np.asarray(cov)[act], np.asarray(init.covs)[act], rtol=1e-4, atol=1e-7)
    assert int(np.asarray(free).sum()) == 6 * act.sum() - act.shape[0]  # one gauge weight per cell


@pytest.mark.slow
def test_one_component_cells_match_the_conjugate_posterior(laplace_fit, svi_problem):
    post, info = laplace_fit
    cells, _, truth, _ = svi_problem
    assert post.n_draws == 400 and info.n_point_cells == 0
    for c in (4, 5):  # one component, 160 and 640 observations: sd of μ ≈ sqrt(Σ / n)
        x = cells.cell(c).astype(np.float64)
        th = centre_angles(np.asarray(post.means[:, c, 0, 0]), (0,))
        rho = np.asarray(post.means[:, c, 0, 1])
        s_t = np.std(centre_angles(x[:, 0], (0,)), ddof=1) / np.sqrt(len(x))
        s_r = np.std(x[:, 1], ddof=1) / np.sqrt(len(x))
        assert np.std(th) == pytest.approx(s_t, rel=0.2)
        assert np.std(rho) == pytest.approx(s_r, rel=0.2)
        assert abs(np.angle(np.exp(1j * (th.mean() - truth[1][c, 0, 0])))) < 4 * s_t


def test_labels_and_mask_are_the_point_maps(laplace_fit, svi_problem):
    post, _ = laplace_fit
    _, init, _, _ = svi_problem
    np.testing.assert_array_equal(np.asarray(post.fitted().mask[0]), np.asarray(init.mask))
    # by default the point map's empty slots are in the mask, flagged prior-only (mass, not components)
    np.testing.assert_array_equal(np.asarray(post.prior_only), ~np.asarray(init.mask))
    assert np.asarray(post.mask).all() and post.n_active_components() == init.n_active_components()
    d = np.angle(np.exp(1j * (np.asarray(post.means[..., 0]) - np.asarray(init.means[..., 0])[None])))
    act = np.asarray(init.mask)
    assert np.abs(d[:, act]).max() < 1.5  # every draw near its own component (the two are 3 rad apart)
    assert np.isfinite(np.asarray(post.covs)).all() and np.isfinite(np.asarray(post.means)).all()


@pytest.mark.slow
def test_bad_cells_give_finite_draws():
    """Identical observations, one observation, equal headings with spread speeds: finite draws, no crash."""
    vals = [np.tile([[1.0, 1.2]], (20, 1)), np.array([[2.0, 1.0]]),
            np.c_[np.full(30, 4.0), np.linspace(0.5, 2.0, 30)]]
    counts = np.array([len(v) for v in vals])
    cells = RaggedCells(centres=np.c_[np.arange(3.0), np.zeros(3)], values=np.concatenate(vals).astype(np.float32),
                        offsets=np.r_[0, np.cumsum(counts)], counts=counts, observation_ratio=np.ones(3),
                        motion_ratio=np.ones(3), resolution=1.0, radius=1.0)
    priors = dataclasses.replace(PRIORS, n_components=2)
    from bayes_cliff.maps.em import fit_em

    em = fit_em(cells, priors, jax.random.key(0), progress=False)
    post, info = fit_laplace(cells, em, priors, jax.random.key(1), num_draws=50, covariance="conjugate",
                             progress=False, return_info=True)
    for a in (post.weights, post.means, post.covs):
        assert np.isfinite(np.asarray(a)).all()
    assert np.asarray(jnp.linalg.eigvalsh(post.covs[post.mask])).min() > 0


def test_student_t_matches_the_exact_marginal_of_a_sparse_component():
    """One component, 6 observations, flat μ prior and Σ ~ IW(ν, Ψ): μ's marginal is a t with covariance
    Λ/(n(ν + n − 5)), Λ = Ψ + scatter; the plain normal at the joint mode is narrower by √((ν+n+3)/(ν+n−5))."""
    x = np.array([[1.0, 1.1], [1.3, 1.3], [0.8, 1.0], [1.2, 1.25], [0.9, 1.15], [1.1, 0.95]])
    cells = RaggedCells(centres=np.zeros((1, 2)), values=x.astype(np.float32), offsets=np.array([0, 6]),
                        counts=np.array([6]), observation_ratio=np.ones(1), motion_ratio=np.ones(1), resolution=1.0,
                        radius=1.0)
    priors = dataclasses.replace(PRIORS, n_components=1, speed_sd=100.0)  # μρ prior ≈ flat, like μθ's
    from bayes_cliff.maps.em import fit_em

    em = fit_em(cells, priors, jax.random.key(0), progress=False)
    n, nu = len(x), priors.cov_df
    lam = np.asarray(priors.psi()) + (x - x.mean(0)).T @ (x - x.mean(0))
    exact = np.sqrt(np.diag(lam) / (n * (nu + n - 5)))
    for student_t, factor in ((True, 1.0), (False, np.sqrt((nu + n - 5) / (nu + n + 3)))):
        post = fit_laplace(cells, em, priors, jax.random.key(2), num_draws=6000, student_t=student_t,
                           covariance="laplace", progress=False)
        sd = np.array([centre_angles(np.asarray(post.means[:, 0, 0, 0]), (0,)).std(),
                       np.asarray(post.means[:, 0, 0, 1]).std()])
        np.testing.assert_allclose(sd, factor * exact, rtol=0.1)


def _two_people(copies: int = 1):
    """One cell, 2 people × 10 rows (each person a straight path: headings and speeds close within a person),
    each row repeated ``copies`` times; ``people`` = 2."""
    rng = np.random.default_rng(4)
    x = np.concatenate([np.c_[1.0 + 0.05 * rng.standard_normal(10), 1.2 + 0.05 * rng.standard_normal(10)],
                        np.c_[1.6 + 0.05 * rng.standard_normal(10), 1.0 + 0.05 * rng.standard_normal(10)]])
    x = np.repeat(x, copies, axis=0)
    return RaggedCells(centres=np.zeros((1, 2)), values=x.astype(np.float32), offsets=np.array([0, len(x)]),
                       counts=np.array([len(x)]), observation_ratio=np.ones(1), motion_ratio=np.ones(1),
                       resolution=1.0, radius=1.0, people=np.array([2]))


def test_effective_counts_count_people_not_rows():
    cells = _two_people()
    n_eff, s = effective_counts(cells, 1.0)
    assert n_eff.tolist() == [2.0] and s.tolist() == [0.1]
    assert effective_counts(cells, 0.5)[0].tolist() == [1.0]
    assert effective_counts(cells, None)[0].tolist() == [20.0]  # independent rows
    assert effective_counts(cells._replace(people=None), 1.0)[0].tolist() == [20.0]  # no people count: rows


@pytest.mark.filterwarnings("ignore:Laplace.*clipped")  # a t with few degrees of freedom: a few μρ draws <= 0
def test_two_people_widen_like_two_observations_and_duplicates_change_nothing():
    """2 people × 10 rows with per_person = 1: μ's marginal is the t of n_eff = 2 observations with scatter
    S·(2/20) (Σ ~ IW(ν + n_eff − 1, Ψ + s S), covariance Λ/(n_eff(ν + n_eff − 4))), not that of 20; repeating
    every row (people unchanged) leaves the posterior draws unchanged."""
    priors = dataclasses.replace(PRIORS, n_components=1, speed_sd=100.0)  # μρ prior ≈ flat, like μθ's
    from bayes_cliff.maps.em import fit_em

    draws = []
    for copies in (1, 3):
        cells = _two_people(copies)
        em = fit_em(cells, priors, jax.random.key(0), progress=False)
        post = fit_laplace(cells, em, priors, jax.random.key(2), num_draws=6000, per_person=1.0,
                           covariance="conjugate", progress=False)
        draws.append((centre_angles(np.asarray(post.means[:, 0, 0, 0]), (0,)), np.asarray(post.means[:, 0, 0, 1]),
                      np.asarray(post.covs[:, 0, 0])))
    for a, b in zip(draws[0], draws[1], strict=True):
        np.testing.assert_allclose(a, b, rtol=2e-3, atol=2e-4)
    x = _two_people().values.astype(np.float64)
    scatter = (x - x.mean(0)).T @ (x - x.mean(0))
    nu, n_eff = priors.cov_df, 2.0
    lam = np.asarray(priors.psi()) + scatter * n_eff / len(x)
    exact = np.sqrt(np.diag(lam) / (n_eff * (nu + n_eff - 4)))
    sd = np.array([draws[0][0].std(), draws[0][1].std()])
    np.testing.assert_allclose(sd, exact, rtol=0.1)
    as_if_20 = np.sqrt(np.diag(np.asarray(priors.psi()) + scatter) / (20 * (nu + 20 - 4)))
    assert (sd > 2.5 * as_if_20).all()
    # the covariance's posterior is back near the prior's spread: E[Σ] = Λ/(ν + n_eff − 4)
    np.testing.assert_allclose(np.mean(draws[0][2], 0).diagonal(), np.diag(lam) / (nu + n_eff - 4), rtol=0.15)


@pytest.mark.slow
def test_empty_slots_keep_the_prior_mass_that_few_people_leave():
    """Empty slots: posterior weight ≈ (K − K_c) α / (n_eff + K α), prior headings (uniform), finite draws."""
    priors = dataclasses.replace(PRIORS, n_components=3, speed_sd=100.0)
    from bayes_cliff.maps.em import fit_em

    cells = _two_people()
    em = fit_em(cells, dataclasses.replace(priors, n_components=1), jax.random.key(0), progress=False)
    em = dataclasses.replace(em, weights=jnp.pad(em.weights, ((0, 0), (0, 2))),
                             means=jnp.pad(em.means, ((0, 0), (0, 2), (0, 0))),
                             covs=jnp.concatenate([em.covs, jnp.tile(jnp.eye(2), (1, 2, 1, 1))], 1),
                             mask=jnp.pad(em.mask, ((0, 0), (0, 2))))
    post = fit_laplace(cells, em, priors, jax.random.key(3), num_draws=4000, per_person=1.0, empty_slots=True,
                       covariance="conjugate", progress=False)
    assert np.asarray(post.mask).all()
    np.testing.assert_array_equal(np.asarray(post.prior_only), [[False, True, True]])  # flagged, not fitted
    assert post.n_active_components() == 1 and np.asarray(post.posterior_mean().mask).tolist() == [[True, False, False]]
    w = np.asarray(post.weights)
    want = 2 * priors.dirichlet_alpha / (2.0 + 3 * priors.dirichlet_alpha)  # n_eff = 2 people
    assert w[:, 0, 1:].sum(-1).mean() == pytest.approx(want, rel=0.05)
    np.testing.assert_allclose(w.sum(-1), 1.0, rtol=1e-5)
    th = np.asarray(post.means[:, 0, 1, 0])
    assert abs(np.mean(np.exp(1j * th))) < 0.05  # uniform on the circle
    for a in (post.weights, post.means, post.covs):
        assert np.isfinite(np.asarray(a)).all()


@pytest.mark.slow
def test_cells_with_every_slot_empty_or_one_observation_write_no_nan(tmp_path):
    """Bad cells with empty slots on: one observation, three identical ones, and a location the point map left
    without any component (every slot from the prior). Draws are finite, the NetCDF file has no NaN, the empty
    location has no fitted component (but prior mass: a finite density)."""
    from bayes_cliff.maps.em import fit_em
    from bayes_cliff.maps.io import read, write

    vals = [np.array([[2.0, 1.0]]), np.tile([[1.0, 1.2]], (3, 1)), np.array([[4.0, 0.8], [4.1, 0.9]])]
    counts = np.array([len(v) for v in vals])
    cells = RaggedCells(centres=np.c_[np.arange(3.0), np.zeros(3)], values=np.concatenate(vals).astype(np.float32),
                        offsets=np.r_[0, np.cumsum(counts)], counts=counts, observation_ratio=np.ones(3),
                        motion_ratio=np.ones(3), resolution=1.0, radius=1.0, people=np.array([1, 1, 2]))
    priors = dataclasses.replace(PRIORS, n_components=3)
    em = fit_em(cells, priors, jax.random.key(0), progress=False)
    em = dataclasses.replace(em, mask=em.mask.at[2].set(False), weights=em.weights.at[2].set(0.0))
    post = fit_laplace(cells, em, priors, jax.random.key(1), num_draws=30, empty_slots=True, covariance="conjugate",
                       progress=False)  # the Gibbs default on bad cells: tests/maps/test_gibbs.py
    for a in (post.weights, post.means, post.covs):
        assert np.isfinite(np.asarray(a)).all()
    assert np.asarray(post.prior_only)[2].all() and not np.asarray(post.fitted().mask)[:, 2].any()
    write(post, tmp_path / "bad.nc")
    back = read(tmp_path / "bad.nc")
    for a in (back.weights, back.means, back.covs):
        assert np.isfinite(np.asarray(a)).all()
    lp = np.asarray(back.log_prob(np.array([2.0, 1.0, 0.3]), np.array([1.0, 1.2, 1.5]), np.arange(3)))
    assert np.isfinite(lp).all()
