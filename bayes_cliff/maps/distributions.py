"""The semi-wrapped normal over (heading θ, speed ρ) and its mixture (SWGMM), NumPyro style.

Units: θ in rad (circular, period 2π), ρ in m/s; densities are per (rad · m/s).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax
from numpyro.distributions import Categorical, Distribution, MixtureSameFamily, constraints
from numpyro.distributions.util import lazy_property, promote_shapes, validate_sample

from bayes_cliff.angles import TWO_PI, wrap_pi, wrap_positive

_LOG_2PI = float(np.log(TWO_PI))
#: logit of a masked mixture slot: weight exp(-1e30) = 0, but finite (passes NumPyro's validation, no NaN)
MASKED_LOGIT = -1e30


def cholesky_2x2(cov):
    """Lower Cholesky factor of (..., 2, 2) covariances, closed form, safe against float32 round-off.

    A positive-definite matrix whose condition number nears 1/eps (e.g. a θ variance of 20 rad² beside a speed
    variance of 1e-6 (m/s)², both correlated) can come out of float32 arithmetic with ``Σρρ − Σθρ²/Σθθ`` a
    round-off below 0, where ``jnp.linalg.cholesky`` gives NaN. Here a Schur complement within 16·eps·Σρρ of 0
    is set to 16·eps·Σρρ (a change below float32 resolution); a clearly indefinite matrix still gives NaN.
    """
    cov = jnp.asarray(cov)
    if not jnp.issubdtype(cov.dtype, jnp.floating):
        cov = cov.astype(jnp.float32)
    tt, rr = cov[..., 0, 0], cov[..., 1, 1]
    tr = 0.5 * (cov[..., 0, 1] + cov[..., 1, 0])
    a = jnp.sqrt(tt)
    b = tr / a
    schur = rr - b * b
    tol = 16.0 * jnp.finfo(cov.dtype).eps * jnp.abs(rr)
    schur = jnp.where(jnp.abs(schur) <= tol, tol, schur)
    c = jnp.sqrt(schur)
    zero = jnp.zeros_like(a)
    return jnp.stack([jnp.stack([a, zero], -1), jnp.stack([b, c], -1)], -2)


class SemiWrappedNormal(Distribution):
    r"""Bivariate normal over (θ, ρ) whose θ axis is wrapped on the circle.

    .. math::
        p(\theta, \rho) = \sum_{k=-W}^{W} \mathcal N\big((\delta_\theta + 2\pi k, \rho);\ (0, \mu_\rho), \Sigma\big),
        \quad \delta_\theta = \operatorname{wrap}_{[-\pi,\pi)}(\theta - \mu_\theta)

    ``W = windings`` (default 1: three terms, exact to float32 for σθ up to about 1.5 rad). Sampling draws the
    normal and wraps θ into [0, 2π). ``log_prob`` is 2π-periodic in θ, so any real θ may be given.

    :param loc: (..., 2) mean (μθ [rad], μρ [m/s]).
    :param covariance_matrix: (..., 2, 2) covariance over (θ, ρ) [rad², rad·m/s, (m/s)²].
    :param scale_tril: (..., 2, 2) its lower Cholesky factor (give one of the two).
    :param windings: W, the number of 2π shifts summed on each side.
    """

    arg_constraints = {
        "loc": constraints.real_vector,
        "covariance_matrix": constraints.positive_definite,
        "scale_tril": constraints.lower_cholesky,
    }
    support = constraints.real_vector
    reparametrized_params = ["loc", "covariance_matrix", "scale_tril"]
    pytree_data_fields = ("loc", "scale_tril")
    pytree_aux_fields = ("windings",)

    def __init__(self, loc, covariance_matrix=None, scale_tril=None, windings: int = 1, *, validate_args=None):
        if (covariance_matrix is None) == (scale_tril is None):
            raise ValueError("give exactly one of covariance_matrix and scale_tril")
        loc = jnp.asarray(loc)
        if loc.shape[-1:] != (2,):
            raise ValueError(f"loc must end in an axis of size 2 (θ, ρ), got shape {loc.shape}")
        if covariance_matrix is not None:
            scale_tril = cholesky_2x2(covariance_matrix)
        scale_tril = jnp.asarray(scale_tril)
        loc, scale_tril = promote_shapes(loc[..., None], scale_tril)
        batch_shape = lax.broadcast_shapes(jnp.shape(loc)[:-2], jnp.shape(scale_tril)[:-2])
        self.loc = jnp.broadcast_to(loc[..., 0], batch_shape + (2,))
        self.scale_tril = jnp.broadcast_to(scale_tril, batch_shape + (2, 2))
        self.windings = int(windings)
        super().__init__(batch_shape=batch_shape, event_shape=(2,), validate_args=validate_args)

    @lazy_property
    def covariance_matrix(self):
        return self.scale_tril @ jnp.swapaxes(self.scale_tril, -1, -2)

    def sample(self, key, sample_shape=()):
        eps = jax.random.normal(key, sample_shape + self.batch_shape + (2,))
        x = self.loc + jnp.einsum("...ij,...j->...i", self.scale_tril, eps)
        return jnp.stack([wrap_positive(x[..., 0]), x[..., 1]], axis=-1)

    @validate_sample
    def log_prob(self, value):
        d = jnp.asarray(value) - self.loc
        d_theta, d_rho = wrap_pi(d[..., 0]), d[..., 1]
        a, b, c = self.scale_tril[..., 0, 0], self.scale_tril[..., 1, 0], self.scale_tril[..., 1, 1]
        norm = -jnp.log(a) - jnp.log(c) - _LOG_2PI  # -½ log|Σ| - log 2π

        def term(k):
            z1 = (d_theta + TWO_PI * k) / a
            z2 = (d_rho - b * z1) / c
            return -0.5 * (z1 * z1 + z2 * z2)

        out = term(0)
        for k in range(1, self.windings + 1):
            out = jnp.logaddexp(out, jnp.logaddexp(term(k), term(-k)))
        return out + norm

    @property
    def mean(self):
        """Mean of the unwrapped normal (μθ, μρ); θ's circular mean direction is μθ."""
        return self.loc

    @property
    def variance(self):
        """Diagonal of Σ (of the unwrapped normal)."""
        return jnp.sum(self.scale_tril**2, axis=-1)

    @classmethod
    def infer_shapes(cls, loc=(2,), covariance_matrix=None, scale_tril=None, windings=1):
        matrix = covariance_matrix if covariance_matrix is not None else scale_tril
        batch_shape = loc[:-1] if matrix is None else lax.broadcast_shapes(loc[:-1], matrix[:-2])
        return batch_shape, (2,)


def swgmm(weights, means, covs, mask=None, windings: int = 1) -> MixtureSameFamily:
    """A semi-wrapped Gaussian mixture (batch ``...``, K components, event (θ, ρ)).

    :param weights: (..., K) mixture weights (renormalised over the valid slots).
    :param means: (..., K, 2) component means (θ [rad], ρ [m/s]).
    :param covs: (..., K, 2, 2) component covariances, positive definite on valid slots.
    :param mask: (..., K) bool, valid slots; masked slots get weight 0 (logit :data:`MASKED_LOGIT`) and a dummy identity
        covariance, so they never produce NaN. A row with no valid slot falls back to equal weights over its
        (dummy-safe) slots rather than NaN.
    """
    weights = jnp.asarray(weights, jnp.float32)
    means = jnp.asarray(means, jnp.float32)
    covs = jnp.asarray(covs, jnp.float32)
    if mask is None:
        mask = jnp.ones(weights.shape, bool)
    mask = jnp.broadcast_to(jnp.asarray(mask, bool), weights.shape)
    valid = mask & (weights > 0)
    any_valid = valid.any(-1, keepdims=True)
    logits = jnp.where(valid, jnp.log(jnp.where(valid, weights, 1.0)), MASKED_LOGIT)
    logits = jnp.where(any_valid, logits, 0.0)
    eye = jnp.eye(2, dtype=covs.dtype)
    covs = jnp.where(mask[..., None, None], covs, eye)
    means = jnp.where(mask[..., None], means, 0.0)
    return MixtureSameFamily(Categorical(logits=logits), SemiWrappedNormal(means, covs, windings=windings))
