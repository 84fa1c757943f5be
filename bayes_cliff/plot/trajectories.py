"""The tracks figure: tracks as lines (one colour per person, starts as dots) over a background."""

from __future__ import annotations

import numpy as np

from bayes_cliff.plot import style
from bayes_cliff.plot.background import draw_background


def trajectories(tr, background=None, ax=None, *, max_tracks: int | None = 500, linewidth: float = 0.7,
                 alpha: float = 0.6, colormap: str = "tab20", title: str | None = None):
    """Draw tracks (a :class:`~bayes_cliff.data.trajectories.Trajectories`) as lines, one colour per person.

    ``max_tracks``: draw at most this many (evenly spread over the people); ``None``: all. Starts are dots.
    Returns the Axes.
    """
    import matplotlib as mpl
    from matplotlib.collections import LineCollection

    _, ax = style.figure_axes(ax)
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
    style.metric_axes(ax)
    shown = f"{len(pick)} of {len(starts)}" if len(pick) < len(starts) else f"{len(starts)}"
    name = f"{tr.name}: " if getattr(tr, "name", "") else ""
    ax.set_title(title if title is not None else f"{name}{shown} tracks", fontsize=10)
    return ax
