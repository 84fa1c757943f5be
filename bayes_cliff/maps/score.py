"""Scoring a CLiFF map on held-out observations: mean log-likelihood [nats per observation] of the covered ones."""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from bayes_cliff.maps.cells import MIN_SPEED, clean_observations
from bayes_cliff.maps.cliffmap import CliffMap


def score(cmap: CliffMap, trajectories, *, radius: float | None = None, min_speed: float = MIN_SPEED,
          chunk: int = 65536) -> dict[str, float]:
    """Mean log-likelihood of held-out observations under a map.

    Held-out observations are the moving samples (speed >= ``min_speed`` [m/s]; the map models only those).
    An observation is *covered* when a map location lies within ``radius`` [m] (default: the map's radius);
    it is scored under the nearest such location's mixture. A posterior map scores the posterior predictive
    (log of the density averaged over draws).

    :returns: ``loglik_mean`` [nats per covered observation, density per (rad · m/s)], ``n_obs`` (covered
        observations), ``covered_share`` (n_obs / moving observations), ``n_total`` (moving observations).
    """
    obs = trajectories.observations() if hasattr(trajectories, "observations") else trajectories
    x, y, theta, rho = clean_observations(obs["x"], obs["y"], obs["heading"], obs["speed"], source="score")
    moving = rho >= min_speed
    x, y, theta, rho = x[moving], y[moving], theta[moving], rho[moving]
    n_total = len(x)
    radius = float(cmap.radius if radius is None else radius)
    if n_total == 0 or cmap.n_locations == 0:
        return {"loglik_mean": float("nan"), "n_obs": 0, "covered_share": 0.0, "n_total": n_total}
    tree = cKDTree(np.asarray(cmap.centres, np.float64))
    dist, idx = tree.query(np.stack([x, y], -1), k=1, distance_upper_bound=radius * (1 + 1e-9))
    covered = np.isfinite(dist)
    idx = idx[covered]
    theta, rho = theta[covered], rho[covered]
    total = 0.0
    for lo in range(0, len(idx), chunk):
        sl = slice(lo, lo + chunk)
        total += float(np.asarray(cmap.log_prob(theta[sl], rho[sl], idx[sl]), np.float64).sum())
    n_obs = int(covered.sum())
    return {
        "loglik_mean": total / n_obs if n_obs else float("nan"),
        "n_obs": n_obs,
        "covered_share": n_obs / n_total,
        "n_total": n_total,
    }
