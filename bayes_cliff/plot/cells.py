"""The single-cell figure: one location's SWGMM as a density over (θ, ρ), as a heat image or painted on the
(θ, ρ) cylinder in 3-D, with that location's observations on top.

A posterior map is drawn as its posterior predictive density (the mean density over draws): the mass of its
prior-only slots (``CliffMap.prior_only``, flows no observation showed) is in that density and its share is in the
title, but only the fitted components get a cross (:meth:`~bayes_cliff.maps.cliffmap.CliffMap.posterior_mean`).
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from bayes_cliff.angles import TWO_PI, wrap_positive
from bayes_cliff.plot import style


def _cell_data(data, location_index):
    """(N, 2) observations (θ, ρ) from an array or from cells (``CellObservations``/``RaggedCells``)."""
    if data is None:
        return None
    if hasattr(data, "ragged"):
        return np.asarray(data.ragged().cell(int(location_index)), np.float64)
    data = np.asarray(data, np.float64)
    if data.ndim != 2 or data.shape[1] != 2:
        raise ValueError(f"data must be (N, 2) observations (theta, rho), got shape {data.shape}")
    return data


def cell_density(cmap, location_index: int, theta, rho, *, max_draws: int = 50):
    """Density p(θ, ρ) [1/(rad·m/s)] of one location on the grid ``theta`` × ``rho`` (arrays, same shape).

    For a posterior map: the posterior predictive density (mean of the densities of up to ``max_draws`` draws).
    """
    import jax.numpy as jnp

    theta = np.asarray(theta, np.float32)
    rho = np.asarray(rho, np.float32)
    idx = np.full(theta.shape, int(location_index))
    if cmap.n_draws is None:
        return np.exp(np.asarray(cmap.log_prob(jnp.asarray(theta), jnp.asarray(rho), idx), np.float64))
    draws = np.linspace(0, cmap.n_draws - 1, min(max_draws, cmap.n_draws)).round().astype(int)
    total = np.zeros(theta.shape)
    for d in draws:
        total += np.exp(np.asarray(cmap.draw(int(d)).log_prob(jnp.asarray(theta), jnp.asarray(rho), idx), np.float64))
    return total / len(draws)


def prior_only_share(cmap, location_index: int) -> float:
    """Posterior mean weight of location ``location_index``'s prior-only slots (0 for a map without any)."""
    if getattr(cmap, "prior_only", None) is None:
        return 0.0
    po = np.asarray(cmap.prior_only[int(location_index)], bool)
    w = np.asarray(cmap.mixture_draws()[0][:, int(location_index)], np.float64)
    return float(w[:, po].sum(-1).mean()) if po.any() else 0.0


class CellPicture(NamedTuple):
    """What both kinds of the cell figure draw: the density grid, the components and the observations."""

    theta: np.ndarray  # (n_t,) heading grid [rad], 0..2π
    rho: np.ndarray  # (n_r,) speed grid [m/s]
    density: np.ndarray  # (n_r, n_t) [1/(rad·m/s)]
    norm: object  # √ colour norm of the density
    means: np.ndarray  # (K, 2) component means (θ, ρ)
    weights: np.ndarray  # (K,)
    obs: np.ndarray | None  # (N, 2) observations shown (subsampled, ρ <= rho_max)
    point_size: float
    point_alpha: float
    title: str


def _picture(cmap, i: int, obs, rho_max, resolution, max_points) -> CellPicture:
    """The density of location ``i`` on a grid up to ``rho_max`` (default: above the data and components)."""
    import matplotlib as mpl

    point = cmap.posterior_mean()
    mask = np.asarray(point.mask[i], bool)
    mu = np.asarray(point.means[i], np.float64)[mask]
    sd_r = np.sqrt(np.asarray(point.covs[i], np.float64)[mask, 1, 1])
    w = np.asarray(point.weights[i], np.float64)[mask]
    if rho_max is None:
        top = [np.max(mu[:, 1] + 3.5 * sd_r)] if mask.any() else [2.0]
        if obs is not None and len(obs):
            top.append(np.percentile(obs[:, 1], 99.5) * 1.1)
        rho_max = float(max(top + [0.5]))
    n_t, n_r = resolution
    theta, rho = np.linspace(0, TWO_PI, n_t), np.linspace(0, rho_max, n_r)
    dens = cell_density(cmap, i, *np.meshgrid(theta, rho))
    x, y = np.asarray(point.centres[i], np.float64)
    title = f"location {i} at ({x:.1f}, {y:.1f}) m" + (f", {len(obs)} observations" if obs is not None else "")
    share = prior_only_share(cmap, i)
    if share > 0:
        title += f", prior-only mass {share:.2f}"
    norm = mpl.colors.PowerNorm(0.5, 0, dens.max() if dens.max() > 0 else 1.0)  # √: wide components stay visible
    if obs is not None and len(obs) > max_points:  # an even subsample keeps the picture readable
        obs = obs[np.linspace(0, len(obs) - 1, max_points).round().astype(int)]
    if obs is not None:
        obs = obs[obs[:, 1] <= rho_max]
    point_alpha = 0.7 if obs is None or len(obs) < 100 else float(np.clip(12 / np.sqrt(len(obs)), 0.12, 0.7))
    point_size = 4.0 if obs is None else float(np.clip(1500 / max(len(obs), 1), 3, 16))
    return CellPicture(theta, rho, dens, norm, mu, w, obs, point_size, point_alpha, title)


def _heat(pic: CellPicture, ax, colormap):
    """θ horizontal, ρ vertical: the density as an image, components as white crosses with their weight."""
    fig, ax = style.figure_axes(ax, figsize=(8, 4.2))
    im = ax.pcolormesh(pic.theta, pic.rho, pic.density, cmap=colormap or "magma", norm=pic.norm, shading="gouraud",
                       rasterized=True)
    fig.colorbar(im, ax=ax, label="density [1/(rad·m/s)]", pad=0.02)
    obs = pic.obs
    if obs is not None and len(obs):
        ax.scatter(wrap_positive(obs[:, 0]), obs[:, 1], s=pic.point_size, c=style.COLORS["observations_on_dark"],
                   alpha=pic.point_alpha, linewidths=0, label="observations", rasterized=True)
    for (t0, r0), wk in zip(pic.means, pic.weights, strict=True):
        ax.plot(wrap_positive(t0), r0, marker="+", ms=12, mew=2, color="white")
        ax.annotate(f"w = {wk:.2f}", (wrap_positive(t0), r0), xytext=(7, 7), textcoords="offset points",
                    color="white", fontsize=8)
    ax.set_xlim(0, TWO_PI)
    ax.set_ylim(0, pic.rho[-1])
    ax.set_xticks([0, np.pi / 2, np.pi, 1.5 * np.pi, TWO_PI], ["0 (E)", "π/2 (N)", "π (W)", "3π/2 (S)", "2π"])
    ax.set_xlabel("heading θ [rad]")
    ax.set_ylabel("speed ρ [m/s]")
    ax.set_title(pic.title, fontsize=10)
    if obs is not None and len(obs):
        ax.legend(loc="upper right", fontsize=8, framealpha=0.3, markerscale=2)
    return ax


def _cylinder(pic: CellPicture, ax, colormap, elev: float = 22.0, azim: float = -62.0):
    """The density painted on the (θ, ρ) cylinder (θ around, ρ along), the observations on its front side."""
    import matplotlib as mpl

    if ax is None:
        import matplotlib.pyplot as plt

        ax = plt.figure(figsize=(6.5, 6)).add_subplot(projection="3d", computed_zorder=False)
    cm3 = colormap or "magma_r"
    tt, rr = np.meshgrid(pic.theta, pic.rho)
    ax.plot_surface(np.cos(tt), np.sin(tt), rr, facecolors=mpl.colormaps[cm3](pic.norm(pic.density)), rstride=1,
                    cstride=1, linewidth=0, antialiased=False, shade=False, zorder=1)
    if pic.obs is not None and len(pic.obs):
        o = pic.obs[np.cos(pic.obs[:, 0] - np.deg2rad(azim)) > 0.05]  # only the side facing the viewer
        ax.scatter(np.cos(o[:, 0]) * 1.01, np.sin(o[:, 0]) * 1.01, o[:, 1], s=pic.point_size,
                   c=style.COLORS["observations"], alpha=pic.point_alpha, depthshade=False, zorder=2,
                   label="observations (front side)")
    for a, s in style.COMPASS:
        if np.cos(a - np.deg2rad(azim)) > -0.6:  # labels hidden behind the cylinder are left out
            ax.text(1.3 * np.cos(a), 1.3 * np.sin(a), 0, s, ha="center", va="center", fontsize=10, weight="bold",
                    zorder=3)
    ax.set_xticks([])
    ax.set_yticks([])
    ax.set_zlim(0, pic.rho[-1])
    ax.set_zlabel("speed ρ [m/s]")
    ax.grid(False)
    for pane in (ax.xaxis.pane, ax.yaxis.pane, ax.zaxis.pane):
        pane.set_alpha(0.0)
    ax.view_init(elev=elev, azim=azim)
    ax.set_box_aspect((1, 1, 1.2))
    ax.set_title(pic.title + "\nheading θ around the cylinder, speed ρ along it", fontsize=10)
    sm = mpl.cm.ScalarMappable(norm=pic.norm, cmap=cm3)
    ax.figure.colorbar(sm, ax=ax, shrink=0.6, pad=0.08, label="density [1/(rad·m/s)]")
    return ax


def cell(
    cmap,
    location_index: int,
    data=None,
    kind: str = "heat",
    ax=None,
    *,
    rho_max: float | None = None,
    resolution: tuple[int, int] = (181, 121),
    colormap: str | None = None,
    max_points: int = 3000,
):
    """Draw one location's mixture over (θ, ρ), with its observations.

    :param cmap: a :class:`~bayes_cliff.maps.cliffmap.CliffMap` (posterior maps: the posterior predictive density).
    :param location_index: which location (row of ``cmap.centres``).
    :param data: (N, 2) observations (θ [rad], ρ [m/s]) or the cells the map was fitted on (same indexing).
    :param kind: ``"heat"`` (density image, θ horizontal, ρ vertical) or ``"cylinder"`` (density painted on the
        (θ, ρ) cylinder in 3-D, data as points on it).
    :param rho_max: top of the speed axis [m/s]; default: above the data and the components.
    :param resolution: (headings, speeds) of the density grid.
    :param colormap: density colours (default ``magma`` for the heat image, ``magma_r`` on the cylinder).
    :param max_points: at most this many observations are drawn (an even subsample).
    :returns: the Axes (a 3-D Axes for ``"cylinder"``).
    """
    if kind not in ("heat", "cylinder"):
        raise ValueError(f"kind must be 'heat' or 'cylinder', got {kind!r}")
    i = int(location_index)
    pic = _picture(cmap, i, _cell_data(data, i), rho_max, resolution, max_points)
    return _heat(pic, ax, colormap) if kind == "heat" else _cylinder(pic, ax, colormap)
