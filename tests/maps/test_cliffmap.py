"""CliffMap: one rule for point vs posterior maps (``n_draws``), sampling and densities of both, posterior helpers."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from bayes_cliff.maps import cliffmap as cm
from bayes_cliff.maps.io import read_csv
from tests.conftest import FIXTURES

MAPS = FIXTURES / "maps"
TWO_PI = 2 * np.pi


def _stack(m: cm.CliffMap, means) -> cm.CliffMap:
    """A posterior map whose draws share ``m``'s weights and covariances and have the given means (D, L, K, 2)."""
    d = len(means)
    return dataclasses.replace(m, weights=jnp.stack([m.weights] * d), means=jnp.stack(means),
                               covs=jnp.stack([m.covs] * d), mask=jnp.stack([m.mask] * d), n_draws=d)


def _narrow(theta_per_draw, n_locations=3):
    """A posterior map, one component per location, draw d heading theta_per_draw[d] + location/10, tiny spread."""
    d = len(theta_per_draw)
    theta = np.asarray(theta_per_draw)[:, None] + 0.1 * np.arange(n_locations)[None, :]
    means = np.stack([theta, np.full((d, n_locations), 1.0)], -1)[:, :, None]  # (D, L, 1, 2)
    f32 = lambda a: jnp.asarray(a, jnp.float32)  # noqa: E731
    return cm.CliffMap(
        centres=f32(np.stack([np.arange(n_locations), np.zeros(n_locations)], -1)),
        weights=jnp.ones((d, n_locations, 1)), means=f32(means),
        covs=f32(np.tile(np.diag([1e-6, 1e-6]), (d, n_locations, 1, 1, 1))), mask=jnp.ones((d, n_locations, 1), bool),
        observation_ratio=jnp.ones(n_locations), motion_ratio=jnp.ones(n_locations),
        counts=jnp.ones(n_locations, jnp.int32), n_draws=d,
    )


def test_the_type_says_point_or_posterior_and_the_arrays_must_agree():
    m = read_csv(MAPS / "two_locations.csv")
    assert m.n_draws is None and not m.is_posterior
    post = _stack(m, [m.means] * 2)
    assert post.n_draws == 2 and post.is_posterior
    with pytest.raises(ValueError, match="n_draws"):  # a draw axis the type does not declare
        dataclasses.replace(m, weights=post.weights, means=post.means, covs=post.covs, mask=post.mask)
    with pytest.raises(ValueError, match="n_draws"):  # a declared draw axis the arrays lack
        dataclasses.replace(m, n_draws=2)
    with pytest.raises(ValueError, match="n_draws"):  # the wrong number of draws
        dataclasses.replace(post, n_draws=3)
    w, means, covs, mask = m.mixture_draws()
    assert w.shape == (1, 2, 2) and means.shape == (1, 2, 2, 2) and covs.shape == (1, 2, 2, 2, 2)
    assert post.mixture_draws()[0].shape == (2, 2, 2) and mask.dtype == bool


def test_draw_posterior_mean_and_take_give_the_right_kind():
    m = read_csv(MAPS / "two_locations.csv")
    post = _stack(m, [m.means, m.means + 0.01])
    assert not post.draw(1).is_posterior and not post.posterior_mean().is_posterior
    np.testing.assert_array_equal(np.asarray(post.draw(1).means), np.asarray(m.means + 0.01))
    assert m.posterior_mean() is m
    sub = post.take([1])
    assert sub.n_draws == 2 and sub.weights.shape == (2, 1, 2) and sub.n_locations == 1
    np.testing.assert_array_equal(np.asarray(m.take([1, 0]).centres), [[1, 0], [0, 0]])
    with pytest.raises(ValueError):
        m.draw(0)


def test_posterior_mean_is_circular_across_the_seam():
    m = read_csv(MAPS / "two_locations.csv")
    post = _stack(m, [m.means.at[0, 0, 0].set(0.1), m.means.at[0, 0, 0].set(TWO_PI - 0.1)])
    theta = float(post.posterior_mean().means[0, 0, 0])
    assert min(theta, TWO_PI - theta) < 1e-5  # the mean of 0.1 and -0.1 is 0, not π


def test_sampling_a_posterior_map_takes_draw_location_and_component_together():
    """Draw d of location l heads theta_d + l/10: every sample is one of those, never another location's or a
    mix of draws; the draws are picked uniformly; the shape is sample_shape + shape(location_index) + (2,)."""
    thetas = np.array([1.0, 4.0])
    post = _narrow(thetas)
    x = np.asarray(post.sample(jnp.array([2, 0]), jax.random.key(0), (4000,)))
    assert x.shape == (4000, 2, 2)
    for col, loc in enumerate((2, 0)):
        theta = x[:, col, 0]
        dist = np.abs(theta[:, None] - (thetas + 0.1 * loc)[None, :])  # to draw 0's and draw 1's heading here
        assert (dist.min(1) < 0.01).all(), "a sample from another location or from a mix of draws"
        share = (dist.argmin(1) == 1).mean()
        assert abs(share - 0.5) < 4 * np.sqrt(0.25 / len(theta))
    np.testing.assert_allclose(x[..., 1], 1.0, atol=0.01)
    assert post.sample(1, jax.random.key(1)).shape == (2,)
    # a point map: one location's mixture, same shapes
    point = post.draw(0)
    y = np.asarray(point.sample(jnp.array([2, 0]), jax.random.key(0), (50,)))
    assert y.shape == (50, 2, 2)
    np.testing.assert_allclose(y[:, :, 0], np.broadcast_to([1.2, 1.0], (50, 2)), atol=0.01)


def test_log_prob_of_a_posterior_map_is_the_posterior_predictive():
    m = read_csv(MAPS / "two_locations.csv")
    post = _stack(m, [m.means, m.means.at[..., 0].add(0.3), m.means.at[..., 1].add(-0.2)])
    theta, rho, loc = jnp.array([0.2, 3.1, 1.0]), jnp.array([1.0, 0.9, 1.2]), jnp.array([0, 0, 1])
    got = np.asarray(post.log_prob(theta, rho, loc), np.float64)
    each = np.stack([np.asarray(post.draw(d).log_prob(theta, rho, loc), np.float64) for d in range(3)])
    np.testing.assert_allclose(got, np.log(np.exp(each).mean(0)), rtol=1e-5)
    same = _stack(m, [m.means] * 4)  # identical draws: the point map's density
    np.testing.assert_allclose(np.asarray(same.log_prob(theta, rho, loc)), np.asarray(m.log_prob(theta, rho, loc)),
                               rtol=1e-6)


def test_pytree_passes_through_jit_and_vmap():
    m = read_csv(MAPS / "two_locations.csv")
    total = jax.jit(lambda c: c.weights.sum())(m)
    np.testing.assert_allclose(float(total), 2.0, rtol=1e-6)
    leaves = jax.tree_util.tree_leaves(m)
    assert len(leaves) == 8  # resolution, radius and n_draws are static
    post = _stack(m, [m.means, m.means + 0.1])
    axes = dataclasses.replace(post, **{f: 0 for f in ("weights", "means", "covs", "mask")},
                               **{f: None for f in ("centres", "observation_ratio", "motion_ratio", "counts")})
    per_draw = jax.vmap(lambda c: c.means.sum(), in_axes=(axes,))(post)  # inside vmap the leaves are tracers
    np.testing.assert_allclose(np.asarray(per_draw), [float(m.means.sum()), float((m.means + 0.1).sum())], rtol=1e-6)


def test_empty_map():
    e = cm.CliffMap.empty(0.5)
    assert e.n_locations == 0 and e.to_table().empty and not e.is_posterior


def test_repair_covariances_floors_and_counts():
    covs = np.array([[[1.0, 0.0], [0.0, 1.0]], [[1.0, 2.0], [2.0, 1.0]], [[1.0, 0.5], [0.0, 1.0]]])
    fixed, n = cm.repair_covariances(covs)
    assert n == 2  # indefinite, and asymmetric
    assert (np.linalg.eigvalsh(fixed) >= cm.COV_FLOOR * 0.99).all()
    np.testing.assert_array_equal(fixed[0], covs[0])
    assert cm.repair_covariances(covs, mask=np.array([True, False, False]))[1] == 0
