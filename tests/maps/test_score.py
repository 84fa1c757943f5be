"""score(): held-out log-likelihood of a point map and the posterior predictive of a posterior map (same rule)."""

from __future__ import annotations

import dataclasses

import jax.numpy as jnp
import numpy as np
import pytest

from bayes_cliff.maps.io import read_csv
from bayes_cliff.maps.score import score
from tests.conftest import FIXTURES


def _observations():
    """Moving samples near the two locations of two_locations.csv (0, 0) and (1, 0), and one far away."""
    return {"x": np.array([0.1, -0.2, 1.1, 0.9, 30.0]), "y": np.array([0.0, 0.1, -0.1, 0.2, 0.0]),
            "heading": np.array([0.3, 3.0, 1.0, -0.5, 1.0]), "speed": np.array([1.0, 0.9, 1.3, 1.1, 1.0])}


def test_score_of_a_point_map_is_the_mean_log_density_of_covered_observations():
    m = read_csv(FIXTURES / "maps" / "two_locations.csv")
    obs = _observations()
    res = score(m, obs, radius=0.5)
    lp = np.asarray(m.log_prob(obs["heading"][:4] % (2 * np.pi), obs["speed"][:4], np.array([0, 0, 1, 1])))
    assert res["n_obs"] == 4 and res["n_total"] == 5 and res["covered_share"] == pytest.approx(0.8)
    assert res["loglik_mean"] == pytest.approx(lp.mean(), rel=1e-6)


def test_score_of_a_posterior_map_is_its_posterior_predictive():
    m = read_csv(FIXTURES / "maps" / "two_locations.csv")
    shifted = [m.means, m.means.at[..., 0].add(0.4), m.means.at[..., 1].add(0.3)]
    post = dataclasses.replace(m, weights=jnp.stack([m.weights] * 3), means=jnp.stack(shifted),
                               covs=jnp.stack([m.covs] * 3), mask=jnp.stack([m.mask] * 3), n_draws=3)
    obs = _observations()
    res = score(post, obs, radius=0.5, chunk=3)  # chunks of 3: the last one short
    theta, rho, loc = obs["heading"][:4] % (2 * np.pi), obs["speed"][:4], np.array([0, 0, 1, 1])
    dens = np.mean([np.exp(np.asarray(post.draw(d).log_prob(theta, rho, loc), np.float64)) for d in range(3)], 0)
    assert res["loglik_mean"] == pytest.approx(np.log(dens).mean(), rel=1e-5)
    same = dataclasses.replace(post, means=jnp.stack([m.means] * 3))
    assert score(same, obs, radius=0.5)["loglik_mean"] == pytest.approx(score(m, obs, radius=0.5)["loglik_mean"],
                                                                          rel=1e-6)


def test_penalised_mean_scores_uncovered_observations_under_the_fallback():
    from scipy.stats import halfnorm

    from bayes_cliff.maps.score import FALLBACK_SPEED_SD, fallback_logpdf

    m = read_csv(FIXTURES / "maps" / "two_locations.csv")
    obs = _observations()
    res = score(m, obs, radius=0.5, return_logliks=True)
    lp = np.asarray(m.log_prob(obs["heading"][:4] % (2 * np.pi), obs["speed"][:4], np.array([0, 0, 1, 1])))
    fb = -np.log(2 * np.pi) + halfnorm(scale=FALLBACK_SPEED_SD).logpdf(1.0)  # the far observation, speed 1 m/s
    assert float(fallback_logpdf(1.0)) == pytest.approx(fb, rel=1e-12)
    assert res["loglik_mean_penalised"] == pytest.approx((lp.sum() + fb) / 5, rel=1e-6)
    assert res["loglik_median"] == pytest.approx(np.median(lp), rel=1e-6)
    assert res["n_below_minus20"] == int((lp < -20).sum())
    assert np.isnan(res["logliks"][4]) and list(res["location"]) == [0, 0, 1, 1, -1]
    # a map covering less cannot look better on the penalised mean than the fallback allows
    smaller = m.take([0])
    part = score(smaller, obs, radius=0.5)
    fb3 = fallback_logpdf(obs["speed"][2:]).sum()
    assert part["n_obs"] == 2 and part["loglik_mean_penalised"] == pytest.approx((lp[:2].sum() + fb3) / 5, rel=1e-6)


def test_netcdf_map_with_an_indefinite_covariance_is_repaired_on_read(tmp_path):
    import warnings

    from bayes_cliff.errors import DataWarning
    from bayes_cliff.maps.io import read, write

    m = read_csv(FIXTURES / "maps" / "two_locations.csv")
    bad = dataclasses.replace(m, covs=m.covs.at[0, 0].set(jnp.array([[0.1, 0.5], [0.5, 0.1]])))
    write(bad, tmp_path / "bad.nc")
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        back = read(tmp_path / "bad.nc")
    assert any(issubclass(w.category, DataWarning) and "positive definite" in str(w.message) for w in caught)
    assert np.linalg.eigvalsh(np.asarray(back.covs, np.float64)).min() > 0
    res = score(back, _observations(), radius=0.5)
    assert np.isfinite(res["loglik_mean"])


def test_prior_only_slots_keep_their_mass_in_the_score():
    """A posterior map's prior-only slots count in its posterior predictive: the score is that of all slots, and
    an observation along no fitted flow scores much better than under the fitted components alone."""
    from tests.maps.test_posterior import prior_only_map

    post = prior_only_map()
    obs = {"x": np.array([0.0, 0.1, 1.0]), "y": np.zeros(3), "heading": np.array([3.0, 0.5, 1.0]),
           "speed": np.full(3, 1.2)}
    res = score(post, obs, radius=0.4, return_logliks=True)
    want = np.asarray(post.log_prob(obs["heading"], obs["speed"], np.array([0, 0, 1])), np.float64)
    np.testing.assert_allclose(res["logliks"], want, rtol=1e-6)
    fitted = score(post.fitted(), obs, radius=0.4, return_logliks=True)["logliks"]
    assert res["logliks"][0] > fitted[0] + 5 and res["logliks"][2] > fitted[2] + 5
    assert res["logliks"][1] == pytest.approx(fitted[1] + np.log(0.8), abs=0.05)  # on the flow: its weight 0.8
