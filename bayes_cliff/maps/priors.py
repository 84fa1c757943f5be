"""Priors of the per-cell SWGMM model (the ``[priors]`` table of a ``models/*.toml``).

Per cell c, with K component slots:

* weights  w_c ~ Dirichlet(α·1_K); α < 1 is sparse, so unneeded components switch off
  (their MAP weight reaches 0 and EM prunes them).
* heading mean μθ ~ Uniform[0, 2π) (flat on the circle).
* speed mean μρ ~ Normal(speed_mean, speed_sd) [m/s], a weak pull towards walking speed.
* covariance Σ ~ InverseWishart(ν = cov_df, Ψ = (ν − 3)·diag(theta_sd², rho_sd²)), so that E[Σ] =
  diag(theta_sd², rho_sd²) [rad², (m/s)²]. Conjugate, so the EM M-step is closed form; in the NumPyro
  model the precision Σ⁻¹ ~ Wishart(ν, Ψ⁻¹).

Defaults are documented in ``models/default.toml``.
"""

from __future__ import annotations

from dataclasses import dataclass

from bayes_cliff.errors import SettingsError


@dataclass(frozen=True)
class Priors:
    n_components: int = 3  #: K, component slots per cell
    dirichlet_alpha: float = 0.5  #: α of the symmetric Dirichlet over weights (< 1: sparse)
    speed_mean: float = 1.2  #: prior mean of μρ [m/s]
    speed_sd: float = 1.0  #: prior sd of μρ [m/s]
    cov_df: float = 5.0  #: ν, inverse-Wishart degrees of freedom (> 3 so that E[Σ] exists)
    theta_sd: float = 0.3  #: prior typical heading spread [rad]
    rho_sd: float = 0.2  #: prior typical speed spread [m/s]

    def check(self) -> Priors:
        """``self``, or :class:`~bayes_cliff.errors.SettingsError` naming the first value out of range."""
        if self.n_components < 1:
            raise SettingsError(f"[priors] n_components must be >= 1 (got {self.n_components})")
        if not self.dirichlet_alpha > 0:
            raise SettingsError(f"[priors] dirichlet_alpha must be > 0 (got {self.dirichlet_alpha})")
        if not (self.speed_sd > 0 and self.theta_sd > 0 and self.rho_sd > 0):
            raise SettingsError("[priors] speed_sd, theta_sd and rho_sd must be > 0")
        if not self.cov_df > 3:
            raise SettingsError(f"[priors] cov_df must be > 3 so that the prior mean of Σ exists (got {self.cov_df})")
        return self

    def psi(self):
        """Inverse-Wishart scale matrix Ψ (2×2 nested list, (θ, ρ))."""
        s = self.cov_df - 3.0
        return [[s * self.theta_sd**2, 0.0], [0.0, s * self.rho_sd**2]]
