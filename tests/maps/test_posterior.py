"""Between site values and maps: start values from a point map, posterior maps from draws, ArviZ DataTrees."""

from __future__ import annotations

import dataclasses

import arviz as az
import jax.numpy as jnp
import numpy as np
import pytest

from bayes_cliff.maps.io import read_csv
from bayes_cliff.maps.model import site_values_to_params
from bayes_cliff.maps.posterior import centre_angles, init_values, posterior_datatree, posterior_map_from_sites
from tests.conftest import FIXTURES
from tests.maps.conftest import PRIORS

TWO_PI = 2 * np.pi


def test_centre_angles_unwraps_around_the_circular_mean():
    theta = np.array([[0.1, TWO_PI - 0.1, 0.05], [3.0, 3.2, 3.1]]).T  # (draw, cell): cell 0 straddles 0/2π
    c = centre_angles(theta, sample_axes=(0,))
    np.testing.assert_allclose(np.mod(c, TWO_PI), theta, atol=1e-12)
    assert np.ptp(c[:, 0]) < 0.25 and abs(c[:, 0].mean() - 0.05 / 3) < 1e-9
    np.testing.assert_allclose(c[:, 1], theta[:, 1])


def test_init_values_start_at_the_map_and_round_trip_through_the_sites():
    m = read_csv(FIXTURES / "maps" / "two_locations.csv")  # K = 2 in the file, 3 slots in the model
    sites, theta_ref, active = init_values(m, np.array([100, 50]), PRIORS)
    np.testing.assert_array_equal(active, [[True, True, False], [True, False, False]])
    p = site_values_to_params(sites, theta_ref)
    np.testing.assert_allclose(np.asarray(p["means"])[:, :2][active[:, :2]], np.asarray(m.means)[np.asarray(m.mask)],
                               atol=1e-5)
    np.testing.assert_allclose(np.asarray(p["covs"])[:, :2][active[:, :2]], np.asarray(m.covs)[np.asarray(m.mask)],
                               rtol=1e-4, atol=1e-6)
    np.testing.assert_allclose(np.asarray(p["weights"]).sum(1), 1.0, rtol=1e-6)


def test_posterior_map_from_sites_is_a_posterior_map():
    m = read_csv(FIXTURES / "maps" / "two_locations.csv")
    sites, theta_ref, active = init_values(m, np.array([100, 50]), PRIORS)
    draws = {k: jnp.stack([v] * 4) for k, v in sites.items()}
    post = posterior_map_from_sites(draws, theta_ref, m, m, slots=active)
    assert post.is_posterior and post.n_draws == 4 and post.weights.shape == (4, 2, 3)
    np.testing.assert_array_equal(np.asarray(post.mask[0]), active)
    np.testing.assert_allclose(np.asarray(post.posterior_mean().means)[active][:3],
                               np.asarray(m.means)[np.asarray(m.mask)], atol=1e-5)


def test_posterior_datatree_for_arviz(svi_fitted):
    post, _ = svi_fitted
    dt = posterior_datatree(post)
    p = dt["posterior"]
    assert dict(p.sizes) == {"chain": 1, "draw": 400, "cell": 6, "component": 3, "var": 2, "var2": 2}
    summary = az.summary(dt, var_names=["theta", "rho", "weight"], kind="stats")
    assert len(summary) == 3 * 6 * 3 and np.isfinite(summary["mean"].astype(float)).all()
    # the seam: cell 0's first component sits at 0.05 rad; a linear mean of wrapped draws would be near π
    theta0 = float(p["theta"].sel(cell=0, component=0).mean())
    assert abs(np.angle(np.exp(1j * (theta0 - 0.05)))) < 0.1 and abs(theta0 - 0.05) < 0.1
    assert "active" in dt["constant_data"]


def test_cliffmap_to_datatree_is_posterior_datatree():
    m = read_csv(FIXTURES / "maps" / "two_locations.csv")
    rng = np.random.default_rng(0)
    means = jnp.stack([m.means.at[..., 1].add(0.01 * rng.normal()) for _ in range(6)])
    post = dataclasses.replace(m, weights=jnp.stack([m.weights] * 6), means=means,
                               covs=jnp.stack([m.covs] * 6), mask=jnp.stack([m.mask] * 6), n_draws=6)
    dt = post.to_datatree()
    assert {"chain", "draw", "cell", "component"} <= set(dt["posterior"].dims)
    assert dt["posterior"].sizes["draw"] * dt["posterior"].sizes["chain"] == 6
    assert len(az.summary(dt, kind="stats")) > 0
    with pytest.raises(ValueError):
        m.to_datatree()
    with pytest.raises(ValueError):
        posterior_datatree(m)
