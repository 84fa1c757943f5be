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


# ----------------------------------------------------------------------------- prior-only slots
def prior_only_map():
    """4 draws, 2 locations, 3 slots: location 0 has one fitted component (θ = 0.5) and two prior-only slots
    (headings spread over the circle, weight 0.1 each); location 1 two fitted (θ = 3, 4) and one prior-only."""
    from bayes_cliff.maps.cliffmap import CliffMap

    d = 4
    theta = np.zeros((d, 2, 3))
    theta[:, 0] = np.c_[np.full(d, 0.5), np.linspace(0, 4.5, d), np.linspace(2, 5, d)]
    theta[:, 1] = np.c_[np.full(d, 3.0), np.full(d, 4.0), np.linspace(0.5, 2, d)]
    means = np.stack([theta, np.full((d, 2, 3), 1.2)], -1)
    w = np.broadcast_to(np.array([[0.8, 0.1, 0.1], [0.5, 0.4, 0.1]]), (d, 2, 3))
    f32 = lambda a: jnp.asarray(a, jnp.float32)  # noqa: E731
    return CliffMap(centres=f32([[0.0, 0.0], [1.0, 0.0]]), weights=f32(w), means=f32(means),
                    covs=f32(np.broadcast_to(np.diag([0.05, 0.02]), (d, 2, 3, 2, 2))), mask=jnp.ones((d, 2, 3), bool),
                    observation_ratio=f32([1.0, 0.5]), motion_ratio=f32([1.0, 1.0]),
                    counts=jnp.asarray([3, 40], jnp.int32), n_draws=d,
                    prior_only=jnp.asarray([[False, True, True], [False, False, True]]))


def test_prior_only_slots_are_mass_in_the_density_not_components():
    from bayes_cliff.maps.distributions import swgmm

    post = prior_only_map()
    assert post.n_active_components() == 3
    pm = post.posterior_mean()
    np.testing.assert_array_equal(np.asarray(pm.mask), [[True, False, False], [True, True, False]])
    np.testing.assert_allclose(np.asarray(pm.weights), [[1, 0, 0], [5 / 9, 4 / 9, 0]], rtol=1e-6)
    assert pm.prior_only is None and len(post.to_table()) == 3
    fit = post.fitted()
    assert fit.is_posterior and not np.asarray(fit.mask)[:, 0, 1:].any()
    np.testing.assert_allclose(np.asarray(fit.weights).sum(-1), 1.0, rtol=1e-6)
    # the density keeps all three slots: log of the mean over draws of the full mixture (by hand)
    theta, rho, loc = np.array([3.0, 0.5, 1.0]), np.array([1.2, 1.2, 1.2]), np.array([0, 0, 1])
    w, m, c, k = (np.asarray(a) for a in post.mixture_draws())
    dens = np.mean([np.exp(np.asarray(swgmm(w[d][loc], m[d][loc], c[d][loc], k[d][loc]).log_prob(
        jnp.asarray(np.c_[theta, rho], jnp.float32)), np.float64)) for d in range(4)], 0)
    got = np.asarray(post.log_prob(theta, rho, loc), np.float64)
    np.testing.assert_allclose(got, np.log(dens), rtol=1e-5)
    assert got[0] > np.asarray(fit.log_prob(theta, rho, loc))[0] + 5  # far from the one flow: prior-only mass
    # take / draw keep the flags with their slots
    np.testing.assert_array_equal(np.asarray(post.take([1]).prior_only), [[False, False, True]])
    one = post.draw(0)
    assert not one.is_posterior and one.prior_only is not None and one.posterior_mean().n_active_components() == 3
    with pytest.raises(ValueError, match="prior_only"):
        dataclasses.replace(post, prior_only=jnp.zeros((2, 2), bool))


def test_prior_only_slots_survive_netcdf_and_reach_the_datatree(tmp_path):
    from bayes_cliff.maps.io import read, write

    post = prior_only_map()
    write(post, tmp_path / "post.nc")
    back = read(tmp_path / "post.nc")
    np.testing.assert_array_equal(np.asarray(back.prior_only), np.asarray(post.prior_only))
    theta, rho, loc = np.array([3.0, 0.5]), np.array([1.2, 1.0]), np.array([0, 1])
    np.testing.assert_allclose(np.asarray(back.log_prob(theta, rho, loc)), np.asarray(post.log_prob(theta, rho, loc)),
                               rtol=1e-6)
    dt = posterior_datatree(post)
    np.testing.assert_array_equal(dt["constant_data"]["prior_only"].values, np.asarray(post.prior_only))
    write(post, tmp_path / "post.csv")  # the CSV is the posterior mean: fitted components only
    assert len(read(tmp_path / "post.csv").to_table()) == 3


def test_rollouts_follow_the_fitted_flows_only():
    """``prepare_map`` lays out the fitted components: a prior-only slot never becomes a flow to follow."""
    from bayes_cliff.prediction.rollout import prepare_map

    post = prior_only_map()
    a, b = prepare_map(post, 1.0), prepare_map(post.fitted(), 1.0)
    np.testing.assert_array_equal(np.asarray(a.weights), np.asarray(b.weights))
    assert float(np.asarray(a.weights)[:, 0, 1:].max()) == 0.0
