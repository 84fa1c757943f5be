"""The one look of every figure: the palette of methods / observed / truth, the heading colour map, the figure
saver (atomic) and the small Axes helpers the figures share.

Every figure of ``bayes_cliff.plot`` and of ``analysis/`` takes its colours from :data:`COLORS` and writes through
:func:`save_figure`. Nothing here changes process-wide state (the matplotlib backend is the CLI's business).
"""

from __future__ import annotations

import os

import numpy as np

#: colours of the methods and of the tracks in every figure (the paper's: CLiFF-LHMP blue, LSTM orange)
COLORS = {
    "cliff": "#1f6fb4",  # CLiFF-LHMP samples
    "lstm": "#f28e1c",  # LSTM baseline
    "cvm": "#404040",  # constant velocity (drawn dashed)
    "observed": "#2ca02c",  # observed part of a track
    "truth": "#d62728",  # ground-truth future of a track
    "posterior": "#6a3d9a",  # posterior (SVI / NUTS) maps
    "point": "#1f6fb4",  # point (EM) maps
    "observations": "#1f77b4",  # velocity observations on a light density
    "observations_on_dark": "#9ad0ff",  # velocity observations on a dark density
}

#: names of the methods in legends and tables
LABELS = {"cliff": "CLiFF-LHMP", "lstm": "LSTM", "cvm": "CVM"}

#: compass headings [rad] and their letters (E = 0, N = π/2)
COMPASS = ((0.0, "E"), (np.pi / 2, "N"), (np.pi, "W"), (1.5 * np.pi, "S"))

#: resolution of saved figures [dots per inch]
DPI = 150


def heading_colormap(saturation: float = 0.85, value: float = 0.82):
    """A cyclic hue wheel for headings (E red, N yellow-green, W cyan, S violet) with no white or black in it,
    so every heading stays visible over a light floor plan (``twilight`` fades to white at 0 rad)."""
    from matplotlib.colors import ListedColormap, hsv_to_rgb

    h = np.linspace(0, 1, 256, endpoint=False)
    rgb = hsv_to_rgb(np.stack([h, np.full_like(h, saturation), np.full_like(h, value)], -1))
    return ListedColormap(rgb, name="heading")


def colormap(name):
    """A matplotlib colour map from a name (``None`` or ``"heading"``: :func:`heading_colormap`) or itself."""
    import matplotlib as mpl

    if name is None or name == "heading":
        return heading_colormap()
    return mpl.colormaps[name] if isinstance(name, str) else name


def figure_axes(ax=None, figsize=(9, 5.5), **subplot_kw):
    """``(figure, ax)``: the given Axes and its figure, or a new figure with one Axes of ``figsize`` [inch]."""
    if ax is not None:
        return ax.figure, ax
    import matplotlib.pyplot as plt

    return plt.subplots(figsize=figsize, subplot_kw=subplot_kw or None)


def metric_axes(ax, xlabel: str = "x [m]", ylabel: str = "y [m]") -> None:
    """Equal aspect and metre labels: the frame of every floor-plan figure."""
    ax.set_aspect("equal")
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)


def save_figure(fig, path: str | os.PathLike, *, dpi: int = DPI, close: bool = True) -> None:
    """Write ``fig`` to ``path`` atomically (the format from the suffix; PNG without a known one; tight bounding
    box; ``dpi`` dots per inch); close it unless ``close=False``."""
    from pathlib import Path

    from bayes_cliff.atomic import atomic_path

    fmt = Path(path).suffix.lstrip(".").lower()
    if fmt not in fig.canvas.get_supported_filetypes():  # no suffix or an unknown one: PNG
        fmt = "png"
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=dpi, bbox_inches="tight", format=fmt)
    if close:
        import matplotlib.pyplot as plt

        plt.close(fig)
