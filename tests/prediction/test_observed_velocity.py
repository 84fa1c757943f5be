"""Observed velocity: Gaussian weights (newest point largest), weighted speed, weighted circular-mean heading."""

from __future__ import annotations

import math

import jax.numpy as jnp
import numpy as np

from bayes_cliff.angles import circular_mean
from bayes_cliff.prediction.observed_velocity import gaussian_weights, observed_velocity


def test_weights_as_the_reference_computes_them():
    # reference: g_t = N(t; 0, 1.5) for t = 1..N, normalised, then flipped so that the newest point gets g_1
    n, sigma = 8, 1.5
    g = [1 / (sigma * math.sqrt(2 * math.pi)) * math.exp(-(t**2) / (2 * sigma**2)) for t in range(1, n + 1)]
    expected = np.flip(np.array(g) / sum(g))
    w = gaussian_weights(n)
    np.testing.assert_allclose(w, expected, rtol=1e-12)
    assert w.argmax() == n - 1 and np.all(np.diff(w) > 0)
    assert math.isclose(w.sum(), 1.0)
    # three points: exp(-9/4.5), exp(-4/4.5), exp(-1/4.5), normalised
    e = np.exp(-np.array([9.0, 4.0, 1.0]) / 4.5)
    np.testing.assert_allclose(gaussian_weights(3), e / e.sum())


def test_speed_is_the_weighted_mean():
    speed = np.array([0.0, 1.0, 2.0])
    heading = np.zeros(3)
    s, h = observed_velocity(speed, heading)
    np.testing.assert_allclose(s, (gaussian_weights(3) * speed).sum())
    assert h == 0.0


def test_heading_is_circular_across_the_seam():
    # headings just either side of pi: the circular mean is near pi, a linear mean would be near 0
    heading = np.array([np.pi - 0.1, -np.pi + 0.1, np.pi - 0.05, -np.pi + 0.05])
    _, h = observed_velocity(np.ones(4), heading)
    assert abs(h - np.pi) < 0.06
    assert 0.0 <= h < 2 * np.pi


def test_heading_weighted_toward_the_newest_point():
    _, h = observed_velocity(np.ones(2), np.array([0.0, np.pi / 2]))
    g = gaussian_weights(2)
    assert math.isclose(h, math.atan2(g[1], g[0]), rel_tol=1e-12)
    assert h > np.pi / 4


def test_numpy_keeps_float64_and_jax_batches():
    rng = np.random.default_rng(0)
    speed, heading = rng.uniform(0, 2, (5, 8)), rng.uniform(-np.pi, np.pi, (5, 8))
    s64, h64 = observed_velocity(speed, heading)
    assert s64.dtype == np.float64 and s64.shape == (5,)
    s32, h32 = observed_velocity(jnp.asarray(speed, jnp.float32), jnp.asarray(heading, jnp.float32))
    np.testing.assert_allclose(np.asarray(s32), s64, rtol=1e-5)
    d = np.angle(np.exp(1j * (np.asarray(h32) - h64)))
    assert np.abs(d).max() < 1e-5
    assert math.isclose(float(circular_mean(np.array([0.1, 6.2]), np.array([0.5, 0.5]))),
                        (0.1 + 6.2 - 2 * np.pi) / 2 % (2 * np.pi), rel_tol=1e-9)
