"""The Laplace posterior map: recovers known posteriors, keeps the point map's labels, survives bad cells."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from bayes_cliff.maps.cells import RaggedCells
from bayes_cliff.maps.laplace import fit_laplace, from_unconstrained, to_unconstrained
from bayes_cliff.maps.posterior import centre_angles
from tests.maps.conftest import PRIORS


@pytest.fixture(scope="module")
def laplace_fit(svi_problem):
    cells, init, _, _ = svi_problem
    return fit_laplace(cells, init, PRIORS, jax.random.key(0), num_draws=400, newton_steps=2, progress=False,
                       return_info=True)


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
    np.testing.assert_array_equal(np.asarray(post.mask[0]), np.asarray(init.mask))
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
    post, info = fit_laplace(cells, em, priors, jax.random.key(1), num_draws=50, progress=False, return_info=True)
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
        post = fit_laplace(cells, em, priors, jax.random.key(2), num_draws=6000, student_t=student_t, progress=False)
        sd = np.array([centre_angles(np.asarray(post.means[:, 0, 0, 0]), (0,)).std(),
                       np.asarray(post.means[:, 0, 0, 1]).std()])
        np.testing.assert_allclose(sd, factor * exact, rtol=0.1)
