"""Between the NumPyro model's site values and CLiFF maps: start values from a point map, posterior maps and
ArviZ ``DataTree`` s from draws.

* :func:`init_values`: site values and heading references from a point map (EM's MAP), where SVI and NUTS start;
* :func:`posterior_map_from_sites`: a posterior :class:`~bayes_cliff.maps.cliffmap.CliffMap` from site draws;
* :func:`posterior_datatree`: a posterior map as an ArviZ ``xarray.DataTree`` (``az.summary`` works on it).

Headings are circular. ArviZ's summaries are linear, so every heading variable handed to ArviZ (``theta`` in
:func:`posterior_datatree`, ``mu_theta`` in :func:`bayes_cliff.maps.nuts.fit_nuts`) is *centred* by
:func:`centre_angles`: unwrapped to lie within ±π of its own circular mean, per (cell, component). Means, sd,
intervals, ESS and R-hat of a centred angle are then the circular ones whenever the posterior is narrower than
the circle (always, for a component that has data); ``numpy.mod(value, 2π)`` brings a statistic back to [0, 2π).
"""

from __future__ import annotations

import warnings

import jax.numpy as jnp
import numpy as np

from bayes_cliff.angles import TWO_PI, wrap_pi, wrap_positive
from bayes_cliff.errors import DataWarning
from bayes_cliff.maps.cliffmap import COV_FLOOR, CliffMap, repair_covariances
from bayes_cliff.maps.io import to_dataset
from bayes_cliff.maps.model import LATENT_SITES, cov_to_precision_tril, site_values_to_params
from bayes_cliff.maps.priors import Priors


def centre_angles(theta, sample_axes=(0, 1)):
    """Unwrap angles [rad] to within ±π of their circular mean over ``sample_axes`` (numpy, same shape)."""
    theta = np.asarray(theta, np.float64)
    mean = np.arctan2(np.sin(theta).mean(sample_axes, keepdims=True), np.cos(theta).mean(sample_axes, keepdims=True))
    return mean + wrap_pi(theta - mean)


# ----------------------------------------------------------------------------- point map -> site values
def _pad_components(a: np.ndarray, k: int, fill) -> np.ndarray:
    """Pad axis 1 (components) of a (C, K0, ...) array to k slots with ``fill``."""
    if a.shape[1] >= k:
        return a[:, :k]
    pad = np.broadcast_to(np.asarray(fill, a.dtype), (a.shape[0], k - a.shape[1]) + a.shape[2:])
    return np.concatenate([a, pad], axis=1)


def init_values(init: CliffMap, counts, priors: Priors) -> tuple[dict, jnp.ndarray, np.ndarray]:
    """Model site values, heading references ``theta_ref`` (C, K) [rad] and used slots (C, K) from a point map.

    A posterior map is taken at its posterior mean. Active slots start at the map's parameters with
    ``theta_ref`` = its heading (so ``mu_theta_offset`` = 0). Pruned or missing slots start as empty components:
    weight α / (N_c + K α) (their posterior mean weight), speed ``speed_mean``, covariance
    diag(theta_sd², rho_sd²), heading spread around the circle.
    """
    k = priors.n_components
    point = init.posterior_mean()
    w = _pad_components(np.asarray(point.weights, np.float64), k, 0.0)
    m = _pad_components(np.asarray(point.means, np.float64), k, 0.0)
    c = _pad_components(np.asarray(point.covs, np.float64), k, np.eye(2))
    active = _pad_components(np.asarray(point.mask, bool), k, False) & (w > 0)
    n_c = np.asarray(counts, np.float64)[:, None]
    empty_w = priors.dirichlet_alpha / (n_c + k * priors.dirichlet_alpha)
    w = np.where(active, w, empty_w)
    w = w / w.sum(1, keepdims=True)
    best = np.argmax(np.where(active, w, -1.0), axis=1)
    theta_best = m[np.arange(len(m)), best, 0]
    spread = theta_best[:, None] + TWO_PI * np.arange(k)[None, :] / k
    theta_ref = np.where(active, m[..., 0], spread)
    rho = np.where(active, np.maximum(m[..., 1], 1e-2), priors.speed_mean)
    prior_cov = np.diag([priors.theta_sd**2, priors.rho_sd**2])
    c, _ = repair_covariances(np.where(active[..., None, None], c, prior_cov), floor=COV_FLOOR)
    sites = {
        "weights": jnp.asarray(w, jnp.float32),
        "mu_theta_offset": jnp.zeros((k, len(w)), jnp.float32),
        "mu_rho": jnp.asarray(rho.T, jnp.float32),
        "precision_tril": jnp.swapaxes(cov_to_precision_tril(jnp.asarray(c, jnp.float32)), 0, 1),
    }
    return sites, jnp.asarray(wrap_positive(theta_ref), jnp.float32), active


# ----------------------------------------------------------------------------- site draws -> posterior map
def posterior_map_from_sites(latents: dict, theta_ref, cells, init: CliffMap, *, min_weight: float = 0.0,
                             min_count: float = 1.0, slots=None) -> CliffMap:
    """Assemble a posterior :class:`CliffMap` from latent site draws (leading draw axis).

    ``cells``: the fitted cells (``RaggedCells`` / ``CellObservations``: centres, counts, ratios); ``init``: the
    point map the fit started from (resolution, radius). ``slots`` (C, K): the used slots of a restricted fit
    (they are the mask); otherwise slots are kept by ``min_count`` / ``min_weight`` on the posterior mean
    weights (see :func:`bayes_cliff.maps.svi.fit_svi`).
    """
    p = site_values_to_params({k: jnp.asarray(latents[k]) for k in LATENT_SITES}, theta_ref)
    w = np.asarray(p["weights"], np.float64)
    n_draws = w.shape[0]
    mean_w = w.mean(0)
    n_obs = np.asarray(cells.counts, np.float64)[:, None]
    active = (mean_w >= min_weight) & (mean_w * n_obs >= min_count) if slots is None else np.asarray(slots, bool)
    active[np.arange(len(active)), np.argmax(mean_w, 1)] = True
    w = np.where(active, w, 0.0)
    w = w / w.sum(-1, keepdims=True)
    covs, n_bad = repair_covariances(np.asarray(p["covs"]), np.broadcast_to(active, w.shape))
    if n_bad:
        warnings.warn(f"{n_bad} posterior covariance draw(s) were not positive definite after float32 rounding; "
                      f"repaired (eigenvalues floored at {COV_FLOOR:g})", DataWarning,
                      stacklevel=3)
    means = np.asarray(p["means"], np.float64)
    means[..., 0] = np.where(means[..., 0] >= TWO_PI, 0.0, means[..., 0])
    f32 = lambda a: jnp.asarray(a, jnp.float32)  # noqa: E731
    return CliffMap(
        centres=f32(cells.centres),
        weights=f32(w),
        means=f32(means),
        covs=f32(covs),
        mask=jnp.asarray(np.broadcast_to(active, (n_draws, *active.shape))),
        observation_ratio=f32(cells.observation_ratio),
        motion_ratio=f32(cells.motion_ratio),
        counts=jnp.asarray(np.asarray(cells.counts), jnp.int32),
        resolution=init.resolution,
        radius=init.radius,
        n_draws=n_draws,
    )


# ----------------------------------------------------------------------------- posterior map -> ArviZ
def posterior_datatree(posterior_map: CliffMap):
    """A posterior map as an ArviZ ``xarray.DataTree``.

    Group ``posterior``: ``weight``, ``theta`` (centred, see the module docstring) [rad], ``rho`` [m/s],
    ``cov`` (var, var2 over (θ, ρ)), dims (chain = 1, draw, cell, component[, var, var2]) with coords x, y [m]
    per cell. Group ``constant_data``: ``active`` (cell, component), ``observation_ratio``, ``motion_ratio``,
    ``count``, and ``prior_only`` (cell, component) where the map has prior-only slots (their draws are prior
    draws: summaries of the fitted components are ``active & ~prior_only``, or use ``posterior_map.fitted()``).
    ``arviz.summary(dt)`` gives circular-correct statistics of the headings.
    """
    import xarray as xr

    if not posterior_map.is_posterior:
        raise ValueError("posterior_datatree() needs a posterior map (with a draw axis)")
    ds = to_dataset(posterior_map)
    ds = ds.assign_coords(cell=np.arange(posterior_map.n_locations), component=np.arange(posterior_map.n_components))
    ds["theta"] = ds["theta"].copy(data=centre_angles(ds["theta"].values))
    ds["theta"].attrs.update(units="rad", circular="centred on its circular mean; mod 2pi for [0, 2pi)")
    ds["rho"].attrs.update(units="m/s")
    post = ds[["weight", "theta", "rho", "cov"]]
    const = xr.Dataset(
        {"active": ds["active"].isel(chain=0, draw=0, drop=True), "observation_ratio": ds["observation_ratio"],
         "motion_ratio": ds["motion_ratio"], "count": ds["count"]},
    )
    if "prior_only" in ds:
        const["prior_only"] = ds["prior_only"]
    return xr.DataTree.from_dict({"posterior": post, "constant_data": const}, name="posterior_map")


def cells_for_map(cells, cmap: CliffMap):
    """The cells of ``cells`` (``RaggedCells`` / ``CellObservations``) at the map's locations, in the map's order:
    each location takes the gathered cell whose centre is nearest, within a quarter of the map's resolution.

    Raises ``ValueError`` naming how many locations have no cell (the grid settings differ from the fit's)."""
    from scipy.spatial import cKDTree

    from bayes_cliff.maps.cells import as_ragged

    cells = as_ragged(cells, "cells_for_map")
    if cells.n_cells == 0:
        raise ValueError("no gathered cell to match the map's locations with")
    d, i = cKDTree(np.asarray(cells.centres, np.float64)).query(np.asarray(cmap.centres, np.float64))
    missing = int((d > 0.25 * cmap.resolution).sum())
    if missing:
        raise ValueError(f"{missing} of the map's {cmap.n_locations} locations have no gathered cell within "
                         f"{0.25 * cmap.resolution:g} m (grid settings differ from the fit's)")
    return cells.take(i)
