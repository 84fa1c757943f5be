"""Figures of CLiFF maps and tracks (matplotlib; every function returns the Figure or Axes it drew on).

* :func:`map` — one arrow per mixture component at its location: direction = mean heading, length ∝ mean
  speed, colour = heading on a cyclic colour map (with a compass key), opacity = weight; over a background.
* :func:`cell` — one location's SWGMM as a density over (θ, ρ) (a heat image, or painted on the (θ, ρ)
  cylinder in 3-D) with that location's observations on top.
* :func:`trajectories` — tracks as lines over a background.

Posterior maps (with a draw axis) are drawn from their posterior mean (:func:`map`) or their posterior
predictive density, the mean density over draws (:func:`cell`). Safe under the Agg backend.
"""

from __future__ import annotations

import numpy as np

from bayes_cliff.angles import TWO_PI, wrap_positive

_COMPASS = ((0.0, "E"), (np.pi / 2, "N"), (np.pi, "W"), (1.5 * np.pi, "S"))


def heading_colormap(saturation: float = 0.85, value: float = 0.82):
    """A cyclic hue wheel for headings (E red, N yellow-green, W cyan, S violet) with no white or black in it,
    so every heading stays visible over a light floor plan (``twilight`` fades to white at 0 rad)."""
    from matplotlib.colors import ListedColormap, hsv_to_rgb

    h = np.linspace(0, 1, 256, endpoint=False)
    rgb = hsv_to_rgb(np.stack([h, np.full_like(h, saturation), np.full_like(h, value)], -1))
    return ListedColormap(rgb, name="heading")


def _colormap(name):
    import matplotlib as mpl

    if name is None or name == "heading":
        return heading_colormap()
    return mpl.colormaps[name] if isinstance(name, str) else name


def _plt():
    import matplotlib.pyplot as plt

    return plt


def _axes(ax, figsize=(9, 5.5), **kw):
    if ax is not None:
        return ax.figure, ax
    fig, ax = _plt().subplots(figsize=figsize, subplot_kw=kw or None)
    return fig, ax


def draw_background(ax, background, *, alpha: float = 0.55, grey: bool = True):
    """Draw a ``Background(image, extent)`` (or an ``(image, extent)`` pair) under everything on ``ax``."""
    if background is None:
        return None
    image, extent = background
    image = np.asarray(image)
    if grey and image.ndim == 3:  # keep the colours for the data: a grey floor plan
        rgb = image[..., :3].astype(np.float64)
        image = rgb @ np.array([0.299, 0.587, 0.114])
    kw = {"cmap": "gray"} if image.ndim == 2 else {}
    return ax.imshow(image, extent=tuple(extent), origin="upper", alpha=alpha, zorder=0, interpolation="antialiased",
                     **kw)


def heading_key(ax, *, cmap="heading", bounds=(0.85, 0.02, 0.14, 0.14)):
    """A small colour wheel (compass: E = 0, N = π/2) inset in ``ax``: the key of the heading colours.

    ``bounds``: (x, y, width, height) in axes fractions (the wheel stays round inside them).
    """
    key = ax.inset_axes(bounds, projection="polar")
    theta = np.linspace(0, TWO_PI, 181)
    r = np.linspace(0.55, 1.0, 2)
    tt, _ = np.meshgrid(theta, r)
    key.pcolormesh(theta, r, tt[:-1, :-1], cmap=_colormap(cmap), vmin=0, vmax=TWO_PI, shading="flat")
    key.set_yticks([])
    key.set_xticks([a for a, _ in _COMPASS], [s for _, s in _COMPASS], fontsize=7)
    key.tick_params(pad=-3)
    key.grid(False)
    key.set_ylim(0, 1)
    key.spines["polar"].set_visible(False)
    key.text(0, 0, "heading", ha="center", va="center", fontsize=6)
    key.patch.set_facecolor((1, 1, 1, 0.75))
    return key


def map(  # noqa: A001 - the public name is bayes_cliff.plot.maps.map
    cmap,
    background=None,
    ax=None,
    *,
    min_weight: float = 0.02,
    scale: float | None = None,
    colormap="heading",
    key: bool = True,
    extent=None,
    title: str | None = None,
):
    """Draw a CLiFF map: one arrow per component at its location.

    :param cmap: a :class:`~bayes_cliff.maps.cliffmap.CliffMap` (a posterior map is drawn from its posterior mean).
    :param background: ``bayes_cliff.data.readers.Background`` (image, extent [m]) or ``None``.
    :param min_weight: components lighter than this are not drawn.
    :param scale: arrow length per speed [m per m/s]; default: 0.9 grid spacings for the 95th-percentile speed.
    :param colormap: cyclic colour map for the heading: ``"heading"`` (:func:`heading_colormap`), ``"twilight"``, ...
    :param key: draw the heading colour wheel.
    :param extent: (xmin, xmax, ymin, ymax) [m] to show; default: the map's locations (plus a margin).
    :returns: the Axes.
    """

    fig, ax = _axes(ax)
    point = cmap.posterior_mean()
    centres = np.asarray(point.centres, np.float64)
    w = np.asarray(point.weights, np.float64)
    theta = np.asarray(point.means[..., 0], np.float64)
    rho = np.asarray(point.means[..., 1], np.float64)
    show = np.asarray(point.mask, bool) & (w >= min_weight)
    loc, slot = np.nonzero(show)
    draw_background(ax, background)
    res = float(point.resolution)
    if scale is None:
        ref = np.percentile(rho[show], 95) if show.any() else 1.0
        scale = 0.9 * res / max(ref, 1e-6)
    if len(loc):
        u = scale * rho[loc, slot] * np.cos(theta[loc, slot])
        v = scale * rho[loc, slot] * np.sin(theta[loc, slot])
        colours = _colormap(colormap)(wrap_positive(theta[loc, slot]) / TWO_PI)
        colours[:, 3] = 0.25 + 0.75 * np.clip(w[loc, slot], 0, 1)
        order = np.argsort(w[loc, slot])  # heavy components on top
        ax.quiver(centres[loc[order], 0], centres[loc[order], 1], u[order], v[order], color=colours[order],
                  angles="xy", scale_units="xy", scale=1.0, units="xy", width=0.11 * res, headwidth=3.5,
                  headlength=4.0, headaxislength=3.5, zorder=3)
    if extent is None and len(centres):
        pad = 2 * res
        extent = (centres[:, 0].min() - pad, centres[:, 0].max() + pad, centres[:, 1].min() - pad,
                  centres[:, 1].max() + pad)
    if extent is None and background is not None:
        extent = tuple(background[1])
    if extent is not None:
        ax.set_xlim(extent[0], extent[1])
        ax.set_ylim(extent[2], extent[3])
    ax.set_aspect("equal")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    n_comp = len(loc)
    what = "posterior mean, " if cmap.n_draws is not None else ""
    ax.set_title(title if title is not None else
                 f"CLiFF map: {point.n_locations} locations, {n_comp} components ({what}arrow ∝ speed, "
                 f"opacity ∝ weight)", fontsize=10)
    if key:
        heading_key(ax, cmap=colormap)
    return ax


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
    :param colormap: density colours (default ``magma`` for the heat image, ``magma_r`` on the cylinder).
    :param max_points: at most this many observations are drawn (an even subsample).
    :returns: the Axes (a 3-D Axes for ``"cylinder"``).
    """
    import matplotlib as mpl

    if kind not in ("heat", "cylinder"):
        raise ValueError(f"kind must be 'heat' or 'cylinder', got {kind!r}")
    point = cmap.posterior_mean()
    i = int(location_index)
    obs = _cell_data(data, i)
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
    theta = np.linspace(0, TWO_PI, n_t)
    rho = np.linspace(0, rho_max, n_r)
    tt, rr = np.meshgrid(theta, rho)
    dens = cell_density(cmap, i, tt, rr)
    x, y = np.asarray(point.centres[i], np.float64)
    title = f"location {i} at ({x:.1f}, {y:.1f}) m" + (f", {len(obs)} observations" if obs is not None else "")

    norm = mpl.colors.PowerNorm(0.5, 0, dens.max() if dens.max() > 0 else 1.0)  # √: wide components stay visible
    if obs is not None and len(obs) > max_points:  # an even subsample keeps the picture readable
        obs = obs[np.linspace(0, len(obs) - 1, max_points).round().astype(int)]
    if obs is not None:
        obs = obs[obs[:, 1] <= rho_max]
    point_alpha = 0.7 if obs is None or len(obs) < 100 else float(np.clip(12 / np.sqrt(len(obs)), 0.12, 0.7))
    point_size = 4.0 if obs is None else float(np.clip(1500 / max(len(obs), 1), 3, 16))

    if kind == "heat":
        fig, ax = _axes(ax, figsize=(8, 4.2))
        im = ax.pcolormesh(theta, rho, dens, cmap=colormap or "magma", norm=norm, shading="gouraud", rasterized=True)
        fig.colorbar(im, ax=ax, label="density [1/(rad·m/s)]", pad=0.02)
        if obs is not None and len(obs):
            ax.scatter(wrap_positive(obs[:, 0]), obs[:, 1], s=point_size, c="#9ad0ff", alpha=point_alpha, linewidths=0,
                       label="observations", rasterized=True)
        for (t0, r0), wk in zip(mu, w, strict=True):
            ax.plot(wrap_positive(t0), r0, marker="+", ms=12, mew=2, color="white")
            ax.annotate(f"w = {wk:.2f}", (wrap_positive(t0), r0), xytext=(7, 7), textcoords="offset points",
                        color="white", fontsize=8)
        ax.set_xlim(0, TWO_PI)
        ax.set_ylim(0, rho_max)
        ax.set_xticks([0, np.pi / 2, np.pi, 1.5 * np.pi, TWO_PI], ["0 (E)", "π/2 (N)", "π (W)", "3π/2 (S)", "2π"])
        ax.set_xlabel("heading θ [rad]")
        ax.set_ylabel("speed ρ [m/s]")
        ax.set_title(title, fontsize=10)
        if obs is not None and len(obs):
            ax.legend(loc="upper right", fontsize=8, framealpha=0.3, markerscale=2)
        return ax

    elev, azim = 22.0, -62.0
    if ax is None:
        fig = _plt().figure(figsize=(6.5, 6))
        ax = fig.add_subplot(projection="3d", computed_zorder=False)
    cm3 = colormap or "magma_r"
    colours = mpl.colormaps[cm3](norm(dens))
    ax.plot_surface(np.cos(tt), np.sin(tt), rr, facecolors=colours, rstride=1, cstride=1, linewidth=0,
                    antialiased=False, shade=False, zorder=1)
    if obs is not None and len(obs):
        front = np.cos(obs[:, 0] - np.deg2rad(azim)) > 0.05  # only the side facing the viewer (no see-through)
        o = obs[front]
        ax.scatter(np.cos(o[:, 0]) * 1.01, np.sin(o[:, 0]) * 1.01, o[:, 1], s=point_size, c="#1f77b4",
                   alpha=point_alpha, depthshade=False, zorder=2, label="observations (front side)")
    for a, s in _COMPASS:
        if np.cos(a - np.deg2rad(azim)) > -0.6:  # labels hidden behind the cylinder are left out
            ax.text(1.3 * np.cos(a), 1.3 * np.sin(a), 0, s, ha="center", va="center", fontsize=10, weight="bold",
                    zorder=3)
    ax.set_xticks([])
    ax.set_yticks([])
    ax.set_zlim(0, rho_max)
    ax.set_zlabel("speed ρ [m/s]")
    ax.grid(False)
    for pane in (ax.xaxis.pane, ax.yaxis.pane, ax.zaxis.pane):
        pane.set_alpha(0.0)
    ax.view_init(elev=elev, azim=azim)
    ax.set_box_aspect((1, 1, 1.2))
    ax.set_title(title + "\nheading θ around the cylinder, speed ρ along it", fontsize=10)
    sm = mpl.cm.ScalarMappable(norm=norm, cmap=cm3)
    ax.figure.colorbar(sm, ax=ax, shrink=0.6, pad=0.08, label="density [1/(rad·m/s)]")
    return ax


def trajectories(tr, background=None, ax=None, *, max_tracks: int | None = 500, linewidth: float = 0.7,
                 alpha: float = 0.6, colormap: str = "tab20", title: str | None = None):
    """Draw tracks (a :class:`~bayes_cliff.data.trajectories.Trajectories`) as lines, one colour per person.

    ``max_tracks``: draw at most this many (evenly spread over the people); ``None``: all. Starts are dots.
    """
    import matplotlib as mpl
    from matplotlib.collections import LineCollection

    fig, ax = _axes(ax)
    draw_background(ax, background)
    frame = tr.frame
    pid = frame["person_id"].to_numpy()
    xy = frame[["x", "y"]].to_numpy(np.float64)
    starts = np.flatnonzero(np.r_[True, pid[1:] != pid[:-1]])
    ends = np.r_[starts[1:], len(pid)]
    pick = np.arange(len(starts))
    if max_tracks is not None and len(starts) > max_tracks:
        pick = np.linspace(0, len(starts) - 1, max_tracks).round().astype(int)
    segs = [xy[starts[p]:ends[p]] for p in pick]
    colours = mpl.colormaps[colormap](np.arange(len(pick)) % 20 / 19.0)
    ax.add_collection(LineCollection(segs, colors=colours, linewidths=linewidth, alpha=alpha, zorder=2))
    if len(pick):
        first = np.stack([s[0] for s in segs])
        ax.scatter(first[:, 0], first[:, 1], s=6, c=colours, zorder=3, linewidths=0)
    if len(xy):
        ax.set_xlim(xy[:, 0].min() - 1, xy[:, 0].max() + 1)
        ax.set_ylim(xy[:, 1].min() - 1, xy[:, 1].max() + 1)
    elif background is not None:
        ext = tuple(background[1])
        ax.set_xlim(ext[0], ext[1])
        ax.set_ylim(ext[2], ext[3])
    ax.set_aspect("equal")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    shown = f"{len(pick)} of {len(starts)}" if len(pick) < len(starts) else f"{len(starts)}"
    name = f"{tr.name}: " if getattr(tr, "name", "") else ""
    ax.set_title(title if title is not None else f"{name}{shown} tracks", fontsize=10)
    return ax
