"""The predictions figure: observed part green, truth red, CLiFF samples blue, LSTM orange, CVM black dashed."""

from __future__ import annotations

import glob
import os
from pathlib import Path

import numpy as np

COLOURS = {"observed": "tab:green", "truth": "tab:red", "cliff": "tab:blue", "lstm": "tab:orange", "cvm": "black"}


def find_background(explicit: str | None, data_path: str | None):
    """``read_background(explicit)``, else a known background image beside the data (or None)."""
    from bayes_cliff.data.readers import KNOWN_BACKGROUNDS, read_background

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


def plot_predictions(trajectories, cliff=None, *, lstm=None, cvm=None, background=None, people=None,
                     n_people: int = 6, ax=None, title: str | None = None):
    """Draw predictions of a few people over ``background`` (a readers.Background); returns the figure.

    ``cliff``, ``lstm``, ``cvm``: :class:`~bayes_cliff.predict.predictions.Predictions` (any may be None). ``people``:
    ids to draw (default: the ``n_people`` with the longest alive CLiFF predictions). Each person: observed
    points up to the start (green), the true track from the start to the last predicted time (red), each alive
    sample (blue, thin); units m.
    """
    import matplotlib.pyplot as plt

    given = {k: v for k, v in (("cliff", cliff), ("lstm", lstm), ("cvm", cvm)) if v is not None}
    if not given:
        raise ValueError("plot_predictions: give at least one of cliff, lstm, cvm")
    first = next(iter(given.values()))
    if people is None:
        people = _pick_people(first, n_people)
    people = [int(p) for p in people]
    if ax is None:
        fig, ax = plt.subplots(figsize=(9, 6), layout="constrained")
    else:
        fig = ax.figure
    if background is not None:
        img = background.image
        ax.imshow(img, extent=background.extent, origin="upper", cmap="gray" if img.ndim == 2 else None,
                  zorder=0, alpha=0.9)
    observe = int(first.ds.attrs.get("observe", 0))
    pts = []
    for pid in people:
        f = trajectories.person(pid)
        t, x, y = f["t"].to_numpy(), f["x"].to_numpy(), f["y"].to_numpy()
        t_end = max(float(p.ds["t"].sel(person=pid).values.max()) for p in given.values()
                    if pid in p.ds["person"].values)
        ax.plot(x[: observe + 1], y[: observe + 1], "-o", color=COLOURS["observed"], ms=2.5, lw=1.6, zorder=4)
        fut = (t >= t[min(observe, len(t) - 1)]) & (t <= t_end)
        ax.plot(x[fut], y[fut], "-", color=COLOURS["truth"], lw=1.6, zorder=3)
        pts.append(np.c_[x[fut | (np.arange(len(t)) <= observe)], y[fut | (np.arange(len(t)) <= observe)]])
        for name, p in given.items():
            if pid not in p.ds["person"].values:
                continue
            sub = p.ds.sel(person=pid)
            xs, ys, al = sub["x"].values, sub["y"].values, sub["alive"].values
            for s in range(xs.shape[0]):
                n = int(al[s].sum())
                if n < 2:
                    continue
                style = dict(color=COLOURS[name], zorder=2)
                if name == "cliff":
                    style.update(lw=0.6, alpha=0.35)
                elif name == "cvm":
                    style.update(lw=1.2, ls="--", alpha=0.9)
                else:
                    style.update(lw=1.4, alpha=0.9)
                ax.plot(xs[s][al[s]], ys[s][al[s]], **style)
                pts.append(np.c_[xs[s][al[s]], ys[s][al[s]]])
    handles = [plt.Line2D([], [], color=COLOURS["observed"], marker="o", ms=3, label="observed"),
               plt.Line2D([], [], color=COLOURS["truth"], label="ground truth")]
    labels = {"cliff": "CLiFF-LHMP samples", "lstm": "LSTM", "cvm": "CVM"}
    handles += [plt.Line2D([], [], color=COLOURS[k], ls="--" if k == "cvm" else "-", label=labels[k]) for k in given]
    ax.legend(handles=handles, loc="best", fontsize=8, framealpha=0.85)
    if pts:
        allp = np.concatenate(pts)
        lo, hi = allp.min(0), allp.max(0)
        pad = 0.08 * max(hi - lo) + 1.0
        ax.set_xlim(lo[0] - pad, hi[0] + pad)
        ax.set_ylim(lo[1] - pad, hi[1] + pad)
    ax.set_aspect("equal")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    a = first.ds.attrs
    ax.set_title(title or f"{len(people)} people, {a.get('mode', '')} mode, dt {a.get('dt', 0):g} s, "
                 f"horizon {a.get('horizon', 0):g} s")
    return fig
