"""The map figure: one arrow per mixture component at its location (direction = mean heading, length ∝ mean
speed, colour = heading on a cyclic colour map with a compass key, opacity = weight), over a background.

A posterior map (with a draw axis) is drawn from its posterior mean, i.e. its fitted components only: slots drawn
from their prior (``CliffMap.prior_only``) carry predictive mass but no flow, and get no arrow. Safe under the Agg
backend.
"""

from __future__ import annotations

import numpy as np

from bayes_cliff.angles import TWO_PI, wrap_positive
from bayes_cliff.plot import style
from bayes_cliff.plot.background import draw_background


def heading_key(ax, *, cmap="heading", bounds=(0.85, 0.02, 0.14, 0.14)):
    """A small colour wheel (compass: E = 0, N = π/2) inset in ``ax``: the key of the heading colours.

    ``bounds``: (x, y, width, height) in axes fractions (the wheel stays round inside them).
    """
    key = ax.inset_axes(bounds, projection="polar")
    theta = np.linspace(0, TWO_PI, 181)
    r = np.linspace(0.55, 1.0, 2)
    tt, _ = np.meshgrid(theta, r)
    key.pcolormesh(theta, r, tt[:-1, :-1], cmap=style.colormap(cmap), vmin=0, vmax=TWO_PI, shading="flat")
    key.set_yticks([])
    key.set_xticks([a for a, _ in style.COMPASS], [s for _, s in style.COMPASS], fontsize=7)
    key.tick_params(pad=-3)
    key.grid(False)
    key.set_ylim(0, 1)
    key.spines["polar"].set_visible(False)
    key.text(0, 0, "heading", ha="center", va="center", fontsize=6)
    key.patch.set_facecolor((1, 1, 1, 0.75))
    return key


def _arrows(ax, point, show, scale, colormap) -> None:
    """One quiver arrow per shown (location, slot), heavy components on top."""
    loc, slot = np.nonzero(show)
    if not len(loc):
        return
    centres = np.asarray(point.centres, np.float64)
    w = np.asarray(point.weights, np.float64)[loc, slot]
    theta = np.asarray(point.means[..., 0], np.float64)[loc, slot]
    rho = np.asarray(point.means[..., 1], np.float64)[loc, slot]
    res = float(point.resolution)
    u, v = scale * rho * np.cos(theta), scale * rho * np.sin(theta)
    colours = style.colormap(colormap)(wrap_positive(theta) / TWO_PI)
    colours[:, 3] = 0.25 + 0.75 * np.clip(w, 0, 1)
    order = np.argsort(w)
    ax.quiver(centres[loc[order], 0], centres[loc[order], 1], u[order], v[order], color=colours[order],
              angles="xy", scale_units="xy", scale=1.0, units="xy", width=0.11 * res, headwidth=3.5,
              headlength=4.0, headaxislength=3.5, zorder=3)


def map(  # noqa: A001 - the public name is bayes_cliff.plot.map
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

    :param cmap: a :class:`~bayes_cliff.maps.cliffmap.CliffMap` (a posterior map is drawn from its posterior mean;
        prior-only slots are not drawn).
    :param background: ``bayes_cliff.data.readers.Background`` (image, extent [m]) or ``None``.
    :param min_weight: components lighter than this are not drawn.
    :param scale: arrow length per speed [m per m/s]; default: 0.9 grid spacings for the 95th-percentile speed.
    :param colormap: cyclic colour map for the heading: ``"heading"``
        (:func:`~bayes_cliff.plot.style.heading_colormap`), ``"twilight"``, ...
    :param key: draw the heading colour wheel.
    :param extent: (xmin, xmax, ymin, ymax) [m] to show; default: the map's locations (plus a margin).
    :returns: the Axes.
    """
    _, ax = style.figure_axes(ax)
    point = cmap.posterior_mean()
    centres = np.asarray(point.centres, np.float64)
    rho = np.asarray(point.means[..., 1], np.float64)
    show = np.asarray(point.mask, bool) & (np.asarray(point.weights, np.float64) >= min_weight)
    draw_background(ax, background)
    res = float(point.resolution)
    if scale is None:
        ref = np.percentile(rho[show], 95) if show.any() else 1.0
        scale = 0.9 * res / max(ref, 1e-6)
    _arrows(ax, point, show, scale, colormap)
    if extent is None and len(centres):
        pad = 2 * res
        extent = (centres[:, 0].min() - pad, centres[:, 0].max() + pad, centres[:, 1].min() - pad,
                  centres[:, 1].max() + pad)
    if extent is None and background is not None:
        extent = tuple(background[1])
    if extent is not None:
        ax.set_xlim(extent[0], extent[1])
        ax.set_ylim(extent[2], extent[3])
    style.metric_axes(ax)
    what = "posterior mean, " if cmap.n_draws is not None else ""
    ax.set_title(title if title is not None else
                 f"CLiFF map: {point.n_locations} locations, {int(show.sum())} components ({what}arrow ∝ speed, "
                 f"opacity ∝ weight)", fontsize=10)
    if key:
        heading_key(ax, cmap=colormap)
    return ax
