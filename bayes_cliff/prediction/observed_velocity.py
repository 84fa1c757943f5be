"""The observed velocity a rollout starts from: Gaussian-weighted speed and circular-mean heading.

Over the last ``N`` observed points (oldest first), point ``i`` (0-based) gets the weight
``g_j ∝ exp(-j² / (2 σ²))`` with ``j = N - i`` (so the newest point has ``j = 1``, the largest weight),
σ = 1.5 points, weights normalised to sum to 1. Speed [m/s] is ``Σ g · speed``; heading [rad, in [0, 2π)]
is the weighted circular mean ``atan2(Σ g sin θ, Σ g cos θ)``. This is what the published CLiFF-LHMP code
does with the dataset's own speed and heading columns.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from bayes_cliff.angles import TWO_PI, _xp, circular_mean

#: width of the Gaussian weighting [observed points]
SIGMA = 1.5


def gaussian_weights(n: int, sigma: float = SIGMA) -> np.ndarray:
    """(n,) float64 weights, oldest point first, newest (index n-1) largest; they sum to 1."""
    if n < 1:
        raise ValueError(f"need at least one observed point, got {n}")
    j = np.arange(n, 0, -1, dtype=np.float64)  # n, n-1, ..., 1
    g = np.exp(-(j**2) / (2.0 * sigma**2))
    return g / g.sum()


def observed_velocity(speed, heading, sigma: float = SIGMA):
    """Start velocity from observed ``speed`` [m/s] and ``heading`` [rad], shaped (..., N), oldest first.

    Returns ``(speed (...) [m/s], heading (...) [rad, in [0, 2π)])``: numpy float64 for numpy inputs (the
    reference computes in float64), JAX arrays for JAX inputs (usable under ``jit``/``vmap``).
    """
    xp = _xp(speed, heading)
    speed, heading = xp.asarray(speed), xp.asarray(heading)
    g = gaussian_weights(speed.shape[-1], sigma)
    g = g if xp is np else jnp.asarray(g, speed.dtype)
    return xp.sum(g * speed, axis=-1), circular_mean(xp.mod(heading, TWO_PI), g)
