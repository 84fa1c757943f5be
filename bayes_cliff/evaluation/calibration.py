"""Calibration of probabilistic forecasts: levels of the truth in the forecast, coverage, calibration error.

The idea: for each forecast, the *level* u of the truth is the share of the forecast's probability mass that is
"more central" than the truth (closer to the mode, for a highest-density region; closer to the mean, for a
radius region). The truth lies inside the forecast's x% region exactly when u <= x, so the *coverage* at level x
is the share of forecasts with u <= x, and a calibrated forecaster has coverage(x) = x for every x (u is uniform).
The *calibration error* is the mean of |coverage(x) − x| over the levels. A forecast that is too narrow puts the
truth in the tail: u near 1, coverage below the diagonal.

Two places use it:

- predicted positions (:func:`sample_levels`, :func:`coverage_levels`): the forecast is a cloud of rollouts, its
  density a leave-one-out Gaussian KDE (diagonal Scott bandwidth, floored) or its distance to the sample mean;
- velocities of a map (:func:`predictive_logpdf`, :func:`predictive_samples`, :func:`reference_levels`): the
  forecast is a cell's predictive distribution (a point map, or the mixture over a posterior map's draws); the
  level of a held-out velocity is the share of reference draws from that distribution with a higher density.
"""

from __future__ import annotations

import warnings

import numpy as np
import pandas as pd

#: nominal levels of the coverage curves (10%, 20%, ..., 90%)
LEVELS = np.round(np.arange(0.1, 0.91, 0.1), 2)


# ------------------------------------------------------------------------------------------------ coverage
def coverage(u, levels=LEVELS) -> np.ndarray:
    """Share of levels ``u`` (any shape) at most each of ``levels``: the empirical coverage curve (NaN if no u)."""
    u = np.asarray(u, np.float64).ravel()
    return np.array([np.mean(u <= a) if u.size else np.nan for a in np.asarray(levels)])


def calibration_error(cov, levels=LEVELS) -> float:
    """Mean absolute gap between coverage ``cov`` and the nominal ``levels`` (0: calibrated; NaNs skipped)."""
    return float(np.nanmean(np.abs(np.asarray(cov, np.float64) - np.asarray(levels, np.float64))))


def reference_levels(logp, ref_logp, column) -> np.ndarray:
    """HDR level of each value from reference draws: the share of the draws of its distribution with a higher
    log density.

    Args:
        logp: (M,) log density of each value under its distribution.
        ref_logp: (R, U) log densities of R reference draws from each of U distributions (under their own one).
        column: (M,) index of each value's distribution in ``ref_logp``'s columns.
    """
    ref_logp = np.asarray(ref_logp)
    n_ref = ref_logp.shape[0]
    srt = np.sort(ref_logp, axis=0)  # per distribution, ascending
    above = n_ref - np.array([np.searchsorted(srt[:, j], lp, side="right")
                              for j, lp in zip(np.asarray(column), np.asarray(logp), strict=True)], dtype=np.int64)
    return above / n_ref


# ------------------------------------------------------------------------------------------------ sample clouds
def sample_levels(pts, q, truth, floor: float = 0.1) -> tuple[np.ndarray, np.ndarray]:
    """HDR and radius levels of the truth in each person's sample cloud.

    Args:
        pts: (P, S, 2) sample positions [m]; q: (P, S) which samples count (each person needs at least 2);
        truth: (P, 2) true positions [m]; floor: smallest KDE bandwidth [m].
    Returns ``(hdr_u, radius_u)``, each (P,): ``hdr_u`` = share of counted samples whose leave-one-out KDE density
    (diagonal Scott bandwidth σ_d · n^(-1/6)) exceeds the KDE density at the truth; ``radius_u`` = share of counted
    samples closer to the sample mean than the truth.
    """
    pts, q, truth = np.asarray(pts, np.float64), np.asarray(q, bool), np.asarray(truth, np.float64)
    nk = q.sum(1).astype(float)
    w = q / nk[:, None]
    mean = (w[..., None] * pts).sum(1)
    var = (w[..., None] * (pts - mean[:, None]) ** 2).sum(1) * (nk / (nk - 1))[:, None]
    h = np.maximum(np.sqrt(var) * nk[:, None] ** (-1 / 6), floor)
    z = (pts[:, :, None, :] - pts[:, None, :, :]) / h[:, None, None, :]
    kern = np.exp(-0.5 * (z**2).sum(-1)) * (q[:, :, None] & q[:, None, :])
    np.einsum("pii->pi", kern)[:] = 0.0  # leave one out
    dens_s = kern.sum(2) / (nk[:, None] - 1)
    zt = (truth[:, None, :] - pts) / h[:, None, :]
    dens_t = (np.exp(-0.5 * (zt**2).sum(-1)) * q).sum(1) / nk
    hdr_u = ((dens_s > dens_t[:, None]) & q).sum(1) / nk
    r_s = np.hypot(*(pts - mean[:, None]).transpose(2, 0, 1))
    r_t = np.hypot(*(truth - mean).T)
    radius_u = ((r_s < r_t[:, None]) & q).sum(1) / nk
    return hdr_u, radius_u


def radius_cover(pts, q, truth, level: float) -> np.ndarray:
    """(P,) 1.0 where the truth (P, 2) lies within the ``level`` radius of the counted samples ``pts`` (P, S, 2)
    (``q`` (P, S)): the radius around their centroid that holds ``level`` of them (``np.quantile``, linear
    interpolation, of the samples' distances to the centroid; a truth on the circle counts as inside), else 0.0;
    NaN for a person with fewer than 2 counted samples (a point forecast has no radius)."""
    pts, q, truth = np.asarray(pts, np.float64), np.asarray(q, bool), np.asarray(truth, np.float64)
    n = q.sum(1)
    w = q / np.maximum(n, 1)[:, None]
    centre = (w[..., None] * pts).sum(1)
    d = np.where(q, np.hypot(*(pts - centre[:, None]).transpose(2, 0, 1)), np.nan)
    with warnings.catch_warnings():  # all-NaN rows (no counted sample) give NaN, as wanted
        warnings.simplefilter("ignore", RuntimeWarning)
        r = np.nanquantile(d, level, axis=1) if d.shape[1] else np.full(len(d), np.nan)
    inside = (np.hypot(*(truth - centre).T) <= r + 1e-9).astype(np.float64)
    return np.where(n > 1, inside, np.nan)


def coverage_levels(pred, trajectories, min_samples: int = 5, floor: float = 0.1) -> pd.DataFrame:
    """Per (person, step) with at least ``min_samples`` live samples: :func:`sample_levels` of the true position.

    ``pred``: :class:`~bayes_cliff.prediction.predictions.Predictions`; the truth is the track interpolated at the
    predicted times (:func:`bayes_cliff.evaluation.metrics.truth_at`), only where the track and the person's
    predicted steps reach. Columns ``person, step, horizon_s, n_samples, hdr_u, radius_u``.
    """
    from bayes_cliff.evaluation.metrics import predicted_steps, truth_at

    ds = pred.ds
    xs = np.stack([ds["x"].values, ds["y"].values], -1).astype(np.float64)  # (P, S, T, 2)
    alive = ds["alive"].values
    truth, t_last = truth_at(pred, trajectories)
    n_t = xs.shape[2]
    reach = (ds["t"].values <= t_last[:, None]) & (np.arange(n_t)[None, :] < predicted_steps(pred)[:, None])
    rows = []
    for k in range(1, n_t):
        a = alive[:, :, k] & reach[:, k][:, None]
        n = a.sum(1)
        ok = n >= min_samples
        if not ok.any():
            continue
        hdr_u, radius_u = sample_levels(xs[ok, :, k], a[ok], truth[ok, k], floor)
        rows.append(pd.DataFrame({"person": ds["person"].values[ok], "step": k, "horizon_s": k * float(
            ds.attrs.get("dt", 1.0)), "n_samples": n[ok], "hdr_u": hdr_u, "radius_u": radius_u}))
    return pd.concat(rows, ignore_index=True) if rows else pd.DataFrame(
        columns=["person", "step", "horizon_s", "n_samples", "hdr_u", "radius_u"])


# ------------------------------------------------------------------------------------------------ map velocities
def nearest_cell(cmap, x, y, radius: float) -> np.ndarray:
    """Index of the nearest map location of each point (x, y) [m], or -1 when it is farther than ``radius`` [m]."""
    from scipy.spatial import cKDTree

    tree = cKDTree(np.asarray(cmap.centres, np.float64))
    d, i = tree.query(np.c_[x, y])
    return np.where(d <= radius, i, -1)


def draw_params(cmap):
    """(D, L, K, ...) arrays of the mixture parameters (weights, means, covs, mask); a point map is one draw."""
    if cmap.n_draws is None:
        return (cmap.weights[None], cmap.means[None], cmap.covs[None], cmap.mask[None])
    return cmap.weights, cmap.means, cmap.covs, cmap.mask


def predictive_logpdf(cmap, cell: np.ndarray, values: np.ndarray, chunk: int = 8192) -> np.ndarray:
    """(M,) log predictive density [per rad · m/s] of velocities ``values`` (M, 2) (θ [rad], ρ [m/s]) at map
    locations ``cell`` (M,): the cell's mixture for a point map, the mean of the draws' densities for a posterior.

    Evaluated in chunks of ``chunk`` values (the last padded: one compilation).
    """
    import jax
    import jax.numpy as jnp

    from bayes_cliff.maps.distributions import swgmm

    w, m, c, k = draw_params(cmap)
    n_draws = w.shape[0]

    @jax.jit
    def one(cell_idx, v):
        def per_draw(args):
            wd, md, cd, kd = args
            return swgmm(wd[cell_idx], md[cell_idx], cd[cell_idx], kd[cell_idx]).log_prob(v)

        lp = jax.lax.map(per_draw, (w, m, c, k))
        return jax.scipy.special.logsumexp(lp, axis=0) - jnp.log(n_draws)

    out = np.empty(len(cell))
    for start in range(0, len(cell), chunk):
        sl = slice(start, min(start + chunk, len(cell)))
        ci = np.asarray(cell[sl])
        vi = np.asarray(values[sl], np.float32)
        pad = chunk - len(ci)
        if pad:
            ci, vi = np.r_[ci, np.repeat(ci[-1:], pad)], np.r_[vi, np.repeat(vi[-1:], pad, 0)]
        out[sl] = np.asarray(one(jnp.asarray(ci), jnp.asarray(vi)))[: sl.stop - sl.start]
    return out


def predictive_samples(cmap, cells: np.ndarray, n: int, key) -> np.ndarray:
    """(n, C, 2) draws from the predictive distribution of each of the map locations ``cells`` (C,); sample j
    comes from map draw j mod D (a point map: every sample from its one draw)."""
    import jax

    from bayes_cliff.maps.distributions import swgmm

    w, m, c, k = draw_params(cmap)
    n_draws = w.shape[0]
    per = -(-n // n_draws)
    keys = jax.random.split(key, n_draws)
    out = []
    for d in range(n_draws):
        mix = swgmm(w[d][cells], m[d][cells], c[d][cells], k[d][cells])
        out.append(np.asarray(mix.sample(keys[d], (per,))))
    stacked = np.stack(out, 1).reshape(per * n_draws, len(cells), 2)  # order: sample j uses draw j mod D
    return stacked[:n]


def velocity_levels(cmap, cell: np.ndarray, values: np.ndarray, key, n_ref: int = 256):
    """Log predictive density (M,) of held-out velocities ``values`` (M, 2) at locations ``cell`` (M,), and their
    HDR levels (M,) against ``n_ref`` reference draws per location (:func:`reference_levels`)."""
    logp = predictive_logpdf(cmap, cell, values)
    used = np.unique(cell)
    ref = predictive_samples(cmap, used, n_ref, key)  # (n_ref, U, 2)
    ref_cell = np.repeat(used[None, :], n_ref, 0)
    ref_logp = predictive_logpdf(cmap, ref_cell.ravel(), ref.reshape(-1, 2)).reshape(n_ref, len(used))
    return logp, reference_levels(logp, ref_logp, np.searchsorted(used, cell))
