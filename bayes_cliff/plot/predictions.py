"""The predictions figure: per person the observed part, the ground truth and each method's samples, coloured by
:data:`bayes_cliff.plot.style.COLORS` (CVM dashed), over a background."""

from __future__ import annotations

import glob
import os
from pathlib import Path

import numpy as np

from bayes_cliff.plot import style
from bayes_cliff.plot.background import draw_background

#: line style of each method's samples (CLiFF-LHMP: many thin samples; CVM dashed)
LINES = {"cliff": dict(lw=0.6, alpha=0.35), "cvm": dict(lw=1.2, ls="--", alpha=0.9), "lstm": dict(lw=1.4, alpha=0.9)}


def find_background(explicit: str | None, data_path: str | None):
    """``read_background(explicit)``, else a known background image beside the data (or None)."""
    from bayes_cliff.data.background import KNOWN_BACKGROUNDS, read_background

    if explicit:
        return read_background(explicit)
    if not data_path:
        return None
    files = glob.glob(os.path.expanduser(str(data_path)))
    folder = Path(files[0]).parent if files else Path(str(data_path)).parent
    for name in KNOWN_BACKGROUNDS:
        if (folder / name).is_file():
            return read_background(folder / name)
    return None


def _pick_people(pred, n: int) -> np.ndarray:
    """Up to ``n`` person ids with the longest alive predictions (deterministic)."""
    alive = pred.ds["alive"].values.sum(-1).max(-1)
    order = np.argsort(-alive, kind="stable")
    return pred.ds["person"].values[order[:n]]


def _person(ax, trajectories, pid: int, given: dict, observe: int) -> list[np.ndarray]:
    """Draw one person: observed points up to the start, the true track up to the last predicted time, each alive
    sample of each method; returns the points drawn (for the limits)."""
    f = trajectories.person(pid)
    t, x, y = f["t"].to_numpy(), f["x"].to_numpy(), f["y"].to_numpy()
    t_end = max(float(p.ds["t"].sel(person=pid).values.max()) for p in given.values()
                if pid in p.ds["person"].values)
    ax.plot(x[: observe + 1], y[: observe + 1], "-o", color=style.COLORS["observed"], ms=2.5, lw=1.6, zorder=4)
    fut = (t >= t[min(observe, len(t) - 1)]) & (t <= t_end)
    ax.plot(x[fut], y[fut], "-", color=style.COLORS["truth"], lw=1.6, zorder=3)
    shown = fut | (np.arange(len(t)) <= observe)
    pts = [np.c_[x[shown], y[shown]]]
    for name, p in given.items():
        if pid not in p.ds["person"].values:
            continue
        sub = p.ds.sel(person=pid)
        xs, ys, al = sub["x"].values, sub["y"].values, sub["alive"].values
        for s in range(xs.shape[0]):
            if int(al[s].sum()) < 2:
                continue
            ax.plot(xs[s][al[s]], ys[s][al[s]], color=style.COLORS[name], zorder=2, **LINES[name])
            pts.append(np.c_[xs[s][al[s]], ys[s][al[s]]])
    return pts


def _legend(ax, given) -> None:
    from matplotlib.lines import Line2D

    handles = [Line2D([], [], color=style.COLORS["observed"], marker="o", ms=3, label="observed"),
               Line2D([], [], color=style.COLORS["truth"], label="ground truth")]
    labels = {"cliff": "CLiFF-LHMP samples", "lstm": "LSTM", "cvm": "CVM"}
    handles += [Line2D([], [], color=style.COLORS[k], ls=LINES[k].get("ls", "-"), label=labels[k]) for k in given]
    ax.legend(handles=handles, loc="best", fontsize=8, framealpha=0.85)


def plot_predictions(trajectories, cliff=None, *, lstm=None, cvm=None, background=None, people=None,
                     n_people: int = 6, ax=None, title: str | None = None):
    """Draw predictions of a few people over ``background`` (a readers.Background); returns the figure.

    ``cliff``, ``lstm``, ``cvm``: :class:`~bayes_cliff.prediction.predictions.Predictions` (any may be None).
    ``people``: ids to draw (default: the ``n_people`` with the longest alive predictions of the first given).
    Each person: observed points up to the start, the true track from the start to the last predicted time, each
    alive sample; units m.
    """
    given = {k: v for k, v in (("cliff", cliff), ("lstm", lstm), ("cvm", cvm)) if v is not None}
    if not given:
        raise ValueError("plot_predictions: give at least one of cliff, lstm, cvm")
    first = next(iter(given.values()))
    people = [int(p) for p in (_pick_people(first, n_people) if people is None else people)]
    if ax is None:
        import matplotlib.pyplot as plt

        fig, ax = plt.subplots(figsize=(9, 6), layout="constrained")
    fig = ax.figure
    draw_background(ax, background)
    observe = int(first.ds.attrs.get("observe", 0))
    pts = [p for pid in people for p in _person(ax, trajectories, pid, given, observe)]
    _legend(ax, given)
    if pts:
        allp = np.concatenate(pts)
        lo, hi = allp.min(0), allp.max(0)
        pad = 0.08 * max(hi - lo) + 1.0
        ax.set_xlim(lo[0] - pad, hi[0] + pad)
        ax.set_ylim(lo[1] - pad, hi[1] + pad)
    style.metric_axes(ax)
    a = first.ds.attrs
    ax.set_title(title or f"{len(people)} people, {a.get('mode', '')} mode, dt {a.get('dt', 0):g} s, "
                 f"horizon {a.get('horizon', 0):g} s")
    return fig
