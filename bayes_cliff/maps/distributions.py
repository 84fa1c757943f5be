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


#: σ_{θ|ρ} [rad] up to which :func:`wrapped_normal_logpdf` sums windings; above it, a Fourier series
WIDE_SIGMA = 2.0
#: windings summed on each side (σ ≤ WIDE_SIGMA) and Fourier terms (σ > WIDE_SIGMA) of the exact wrapped normal
EXACT_WINDINGS, EXACT_FOURIER = 2, 3


def conditional_shift(d_theta, d_rho, cov_tr, cov_rr):
    """θ residual [rad] re-centred on the conditional mean of θ given ρ: s + wrap(dθ − s), s = Σθρ/Σρρ·dρ.

    It equals dθ modulo 2π, so it only picks which 2π copies of θ a winding sum starts from: the copies around
    the conditional mean, where the mass is, however far (several 2π) a strong θ–ρ correlation moves that mean.
    """
    s = cov_tr / cov_rr * d_rho
    return s + wrap_pi(d_theta - s)


def wrapped_normal_logpdf(r, sigma, windings: int | None = None):
    r"""log of the wrapped normal density Σ_k N(r + 2πk; 0, σ²) [1/rad], any real r, elementwise.

    ``windings=W``: the terms k = −W..W around wrap(r) ∈ [−π, π). ``None`` (exact, the default everywhere): for
    σ ≤ :data:`WIDE_SIGMA` the terms k = −2..2, for wider σ the dual (Jacobi theta) series
    (1/2π)(1 + 2 Σ_{n=1}^{3} e^{−n²σ²/2} cos(n r)). Truncation error, relative: terms |k| ≥ 3 sit at ≥ 5π from
    the centre, ≤ 2·exp(−12π²/σ²) ≤ 3e-13 for σ ≤ 2; Fourier terms n ≥ 4 are ≤ 2·e^{−8σ²}/0.7 ≤ 4e-14 for σ > 2.
    Both are far below float32 resolution: no σ needs more. (Plain W = 1 loses 2Φ(−3π/σ): 5e-5 at σ = 2.)
    """
    r = jnp.where((r >= -jnp.pi) & (r < jnp.pi), r, wrap_pi(r))  # in range: untouched (no π round trip)
    if windings is not None:
        return _winding_sum(r, sigma, int(windings))
    narrow = sigma <= WIDE_SIGMA
    s_sum = jnp.where(narrow, sigma, 1.0)  # each branch sees only safe values (no NaN in the unused gradient)
    s_fou = jnp.where(narrow, 2.0 * WIDE_SIGMA, sigma)
    q = jnp.exp(-0.5 * s_fou * s_fou)
    series = sum(2.0 * q ** (n * n) * jnp.cos(n * r) for n in range(1, EXACT_FOURIER + 1))
    fourier = jnp.log1p(series) - _LOG_2PI
    return jnp.where(narrow, _winding_sum(r, s_sum, EXACT_WINDINGS), fourier)


def _winding_sum(r, sigma, windings: int):
    def term(k):
        z = (r + TWO_PI * k) / sigma
        return -0.5 * z * z

    out = term(0)
    for k in range(1, windings + 1):
        out = jnp.logaddexp(out, jnp.logaddexp(term(k), term(-k)))
    return out - jnp.log(sigma) - 0.5 * _LOG_2PI


def windings_needed(sigma_c, rel_tol: float = 1e-7) -> int:
    """Smallest W whose winding sum k = −W..W (around the conditional mean) loses < ``rel_tol`` of the density
    for every conditional heading sd in ``sigma_c`` [rad] (host numpy): 2 Σ_{m≥W} exp(−((2m+1)² − 1)π²/(2σ²))."""
    s2 = float(np.max(np.asarray(sigma_c, np.float64), initial=1e-3)) ** 2
    for w in range(64):
        m = np.arange(w, w + 64)
        if 2.0 * np.exp(-((2 * m + 1) ** 2 - 1) * np.pi**2 / (2 * s2)).sum() < rel_tol:
            return w
    return 64


class SemiWrappedNormal(Distribution):
    r"""Bivariate normal over (θ, ρ) whose θ axis is wrapped on the circle.

    .. math::
        p(\theta, \rho) = \sum_{k} \mathcal N\big((\theta + 2\pi k, \rho);\ \mu, \Sigma\big)
        = \mathcal N(\rho; \mu_\rho, \Sigma_{\rho\rho})\,
          \mathrm{WN}\big(\theta - \mu_\theta - \beta(\rho - \mu_\rho);\ \sigma_{\theta|\rho}\big),
        \quad \beta = \Sigma_{\theta\rho}/\Sigma_{\rho\rho},\ \sigma^2_{\theta|\rho} = |\Sigma|/\Sigma_{\rho\rho}

    The winding sum is taken around the *conditional* mean of θ given ρ (a strong θ–ρ correlation can move it by
    several 2π, where a sum around μθ finds no mass), so only σθ|ρ decides how many windings are needed.
    ``windings=None`` (default) is exact to float32 for every σ (:func:`wrapped_normal_logpdf`); an integer W sums
    k = −W..W. Sampling draws the normal and wraps θ into [0, 2π). ``log_prob`` is 2π-periodic in θ.

    :param loc: (..., 2) mean (μθ [rad], μρ [m/s]).
    :param covariance_matrix: (..., 2, 2) covariance over (θ, ρ) [rad², rad·m/s, (m/s)²].
    :param scale_tril: (..., 2, 2) its lower Cholesky factor (give one of the two).
    :param windings: None (exact, see above) or W, the number of 2π shifts summed on each side.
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

    def __init__(self, loc, covariance_matrix=None, scale_tril=None, windings: int | None = None, *,
                 validate_args=None):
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
        self.windings = None if windings is None else int(windings)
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
        s_rr = b * b + c * c  # Σρρ
        beta = a * b / s_rr  # Σθρ / Σρρ
        sigma_c = a * c / jnp.sqrt(s_rr)  # sd of θ given ρ
        log_rho = -0.5 * d_rho * d_rho / s_rr - 0.5 * jnp.log(s_rr) - 0.5 * _LOG_2PI
        return log_rho + wrapped_normal_logpdf(d_theta - beta * d_rho, sigma_c, self.windings)

    @property
    def mean(self):
        """Mean of the unwrapped normal (μθ, μρ); θ's circular mean direction is μθ."""
        return self.loc

    @property
    def variance(self):
        """Diagonal of Σ (of the unwrapped normal)."""
        return jnp.sum(self.scale_tril**2, axis=-1)

    @classmethod
    def infer_shapes(cls, loc=(2,), covariance_matrix=None, scale_tril=None, windings=None):
        matrix = covariance_matrix if covariance_matrix is not None else scale_tril
        batch_shape = loc[:-1] if matrix is None else lax.broadcast_shapes(loc[:-1], matrix[:-2])
        return batch_shape, (2,)


def swgmm(weights, means, covs, mask=None, windings: int | None = None) -> MixtureSameFamily:
    """A semi-wrapped Gaussian mixture (batch ``...``, K components, event (θ, ρ)).

    :param weights: (..., K) mixture weights (renormalised over the valid slots).
    :param means: (..., K, 2) component means (θ [rad], ρ [m/s]).
    :param covs: (..., K, 2, 2) component covariances, positive definite on valid slots.
    :param mask: (..., K) bool, valid slots; masked slots get weight 0 (logit :data:`MASKED_LOGIT`) and a dummy identity
        covariance, so they never produce NaN. A row with no valid slot falls back to equal weights over its
        (dummy-safe) slots rather than NaN.
    :param windings: None (exact for every σ, see :func:`wrapped_normal_logpdf`) or a fixed W.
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
