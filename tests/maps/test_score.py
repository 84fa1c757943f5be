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
