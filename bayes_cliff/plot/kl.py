"""The KL figure: KL divergence per cell (from :func:`bayes_cliff.maps.kl.kl_divergence`) as coloured squares
over a background; cells that only one map covers are hatched grey."""

from __future__ import annotations

import numpy as np

from bayes_cliff.plot import style
from bayes_cliff.plot.background import draw_background


def cell_squares(ax, x, y, values, resolution: float, *, cmap="viridis", norm=None, zorder: int = 2):
    """Grid cells centred at (x, y) [m] as squares of side ``resolution`` [m] coloured by ``values``
    (a PatchCollection added to ``ax``; returned for a colorbar)."""
    from matplotlib.collections import PatchCollection
    from matplotlib.patches import Rectangle

    h = resolution / 2
    rects = [Rectangle((xi - h, yi - h), resolution, resolution) for xi, yi in zip(x, y, strict=True)]
    pc = PatchCollection(rects, cmap=cmap, norm=norm, zorder=zorder, linewidths=0, edgecolor="none")
    pc.set_array(np.asarray(values, np.float64))
    ax.add_collection(pc)
    return pc


def heatmap(ds, variable: str = "kl_pq", background=None, ax=None, resolution: float | None = None,
            vmax: float | None = None, title: str | None = None):
    """KL per cell [nats] as coloured squares (warmer = larger, clipped at ``vmax``, default the 98th percentile)
    over the background; cells covered by one map only are hatched grey. Returns the Axes."""
    from matplotlib.collections import PatchCollection
    from matplotlib.patches import Rectangle

    _, ax = style.figure_axes(ax, figsize=(10, 5))
    draw_background(ax, background, fit=True)
    x, y = ds["x"].values, ds["y"].values
    if resolution is None:
        ux = np.unique(np.round(x, 6))
        resolution = float(np.diff(ux).min()) if len(ux) > 1 else 1.0
    h = resolution / 2
    both = ds["coverage"].values == "both"
    vals = ds[variable].values[both]
    vmax = vmax if vmax is not None else (float(np.nanpercentile(vals, 98)) if vals.size else 1.0)
    pc = cell_squares(ax, x[both], y[both], vals, resolution, cmap="YlOrRd")
    pc.set_clim(0, max(vmax, 1e-9))
    other = [Rectangle((xi - h, yi - h), resolution, resolution) for xi, yi in zip(x[~both], y[~both], strict=True)]
    if other:
        ax.add_collection(PatchCollection(other, facecolor="none", edgecolor="0.5", hatch="///", lw=0.3, zorder=2))
    ax.figure.colorbar(pc, ax=ax, label=f"{variable} [nats]", shrink=0.8)
    if background is None and len(x):
        ax.set_xlim(x.min() - 1, x.max() + 1)
        ax.set_ylim(y.min() - 1, y.max() + 1)
    style.metric_axes(ax)
    mean = np.nanmean(vals) if vals.size else float("nan")
    ax.set_title(title or f"{variable}: mean {mean:.3f} nats over {both.sum()} shared cells")
    return ax
