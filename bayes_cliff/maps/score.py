"""Scoring a CLiFF map on held-out observations: log-likelihoods [nats per observation] that cannot hide anything.

A map that covers less must not score better, so :func:`score` reports both the mean over the *covered*
observations (``loglik_mean``, the contract's name) and a *penalised* mean over all of them, where an observation
no map location covers is scored under the broad :func:`fallback_logpdf` (the same for every map); plus the median
and the count of observations below :data:`LOW_NATS`, which show the few catastrophic scores a mean averages away.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from bayes_cliff.maps.cells import MIN_SPEED, clean_observations
from bayes_cliff.maps.cliffmap import CliffMap

#: an observation scoring below this [nats] is counted in ``n_below_minus20``
LOW_NATS = -20.0
#: sd [m/s] of the half-normal speed density of :func:`fallback_logpdf`
FALLBACK_SPEED_SD = 2.0


def fallback_logpdf(rho, speed_sd: float = FALLBACK_SPEED_SD):
    """The broad density an uncovered observation is scored under [log 1/(rad·m/s)]: heading uniform on the circle,
    speed half-normal with sd ``speed_sd`` [m/s] (at 1.2 m/s: −2.94 nats; a fitted map typically scores −1.3)."""
    rho = np.asarray(rho, np.float64)
    return -np.log(2 * np.pi) + np.log(2.0) - 0.5 * np.log(2 * np.pi * speed_sd**2) - 0.5 * (rho / speed_sd) ** 2


def _logliks(cmap: CliffMap, x, y, theta, rho, radius: float, chunk: int):
    """log p of each observation under its nearest location within ``radius`` (NaN where none) and the covered mask."""
    tree = cKDTree(np.asarray(cmap.centres, np.float64))
    dist, idx = tree.query(np.stack([x, y], -1), k=1, distance_upper_bound=radius * (1 + 1e-9))
    covered = np.isfinite(dist)
    out = np.full(len(x), np.nan)
    at = np.flatnonzero(covered)
    for lo in range(0, len(at), chunk):
        sl = at[lo: lo + chunk]
        out[sl] = np.asarray(cmap.log_prob(theta[sl], rho[sl], idx[sl]), np.float64)
    return out, covered, np.where(covered, idx, -1)


def score(cmap: CliffMap, trajectories, *, radius: float | None = None, min_speed: float = MIN_SPEED,
          chunk: int = 65536, fallback_speed_sd: float = FALLBACK_SPEED_SD, return_logliks: bool = False):
    """Log-likelihood of held-out observations under a map.

    Held-out observations are the moving samples (speed >= ``min_speed`` [m/s]; the map models only those).
    An observation is *covered* when a map location lies within ``radius`` [m] (default: the map's radius);
    it is scored under the nearest such location's mixture. A posterior map scores the posterior predictive
    (log of the density averaged over draws), prior-only slots (``CliffMap.prior_only``) included: their mass is
    the posterior's allowance for flows the training data did not show.

    :returns: a dict: ``loglik_mean`` [nats per covered observation, density per (rad · m/s)], ``n_obs`` (covered
        observations), ``covered_share`` (n_obs / moving observations), ``n_total`` (moving observations),
        ``loglik_mean_penalised`` (mean over all moving observations, an uncovered one scored under
        :func:`fallback_logpdf` with ``fallback_speed_sd``), ``loglik_median`` (covered), ``n_below_minus20``
        (covered observations below :data:`LOW_NATS` nats). With ``return_logliks`` also ``logliks`` (n_total,)
        (NaN where uncovered) and ``location`` (n_total,) (−1 where uncovered).
    """
    obs = trajectories.observations() if hasattr(trajectories, "observations") else trajectories
    x, y, theta, rho = clean_observations(obs["x"], obs["y"], obs["heading"], obs["speed"], source="score")
    moving = rho >= min_speed
    x, y, theta, rho = x[moving], y[moving], theta[moving], rho[moving]
    n_total = len(x)
    radius = float(cmap.radius if radius is None else radius)
    if n_total == 0 or cmap.n_locations == 0:
        pen = float(fallback_logpdf(rho, fallback_speed_sd).mean()) if n_total else float("nan")
        out = {"loglik_mean": float("nan"), "n_obs": 0, "covered_share": 0.0, "n_total": n_total,
               "loglik_mean_penalised": pen, "loglik_median": float("nan"), "n_below_minus20": 0}
        if return_logliks:
            out.update(logliks=np.full(n_total, np.nan), location=np.full(n_total, -1))
        return out
    ll, covered, loc = _logliks(cmap, x, y, theta, rho, radius, chunk)
    n_obs = int(covered.sum())
    cov_ll = ll[covered]
    penalised = np.where(covered, ll, fallback_logpdf(rho, fallback_speed_sd))
    out = {
        "loglik_mean": float(cov_ll.mean()) if n_obs else float("nan"),
        "n_obs": n_obs,
        "covered_share": n_obs / n_total,
        "n_total": n_total,
        "loglik_mean_penalised": float(penalised.mean()),
        "loglik_median": float(np.median(cov_ll)) if n_obs else float("nan"),
        "n_below_minus20": int((cov_ll < LOW_NATS).sum()),
    }
    if return_logliks:
        out.update(logliks=ll, location=loc)
    return out
