"""Angles, one convention for the whole package.

Headings θ are in radians, counter-clockwise from the +x axis, stored in **[0, 2π)** (:func:`wrap_positive`).
Differences between headings are in **[−π, π)** (:func:`wrap_pi`). Every function takes NumPy or JAX arrays and
returns the same kind: NumPy inputs are computed in float64 on the host, JAX inputs stay JAX arrays (usable under
``jit``/``vmap``), so the same helper serves readers, EM, the rollout and the plots.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

#: one full turn [rad]
TWO_PI = 2.0 * np.pi


def _xp(*arrays):
    """numpy for host inputs (numpy arrays, Python numbers), jax.numpy otherwise."""
    return np if all(isinstance(a, np.ndarray | np.generic | float | int) for a in arrays) else jnp


def wrap_pi(a):
    """Angles [rad] wrapped into [−π, π). NumPy inputs: values already in range come back bit-identical."""
    xp = _xp(a)
    if xp is np:
        a = np.asarray(a, dtype=np.float64)
        w = np.mod(a + np.pi, TWO_PI) - np.pi
        w = np.where(w >= np.pi, w - TWO_PI, w)
        return np.where((a >= -np.pi) & (a < np.pi), a, w)
    return jnp.mod(a + jnp.pi, TWO_PI) - jnp.pi


def wrap_positive(a):
    """Headings [rad] wrapped into [0, 2π), safe against float32 round-off.

    JAX: float32 ``mod`` can round up to exactly 2π for tiny negative inputs and returns a negative denormal as it
    is (which XLA compares as 0); both become 0. NumPy (float64 out): values just below 2π (e.g. 2π − 1e-15) that
    would round to float32 2π (6.2831855 > 2π) once stored become 0, so a heading stays in range in any dtype.
    """
    if _xp(a) is np:
        theta = np.mod(np.asarray(a, np.float64), TWO_PI)
        return np.where(theta.astype(np.float32) >= TWO_PI, 0.0, theta)
    out = jnp.mod(a, TWO_PI)
    return jnp.where((out >= TWO_PI) | (out <= 0), 0.0, out)


def circular_mean(theta, weights=None, axis: int = -1):
    """(Weighted) circular mean [rad, in [0, 2π)] of angles ``theta`` [rad] along ``axis``."""
    xp = _xp(theta) if weights is None else _xp(theta, weights)
    w = 1.0 if weights is None else weights
    s = xp.sum(w * xp.sin(theta), axis=axis)
    c = xp.sum(w * xp.cos(theta), axis=axis)
    return xp.mod(xp.arctan2(s, c), TWO_PI)

