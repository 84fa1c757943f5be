"""Qualitative examples (the paper's Fig. 6): a few test tracks with their observed part (green), the ground truth
(red), the CLiFF-LHMP samples (blue) and the LSTM prediction (orange), over the ATC background.

The map and the LSTM are those of the largest training set of the sweep (first draw). Tracks are chosen by a
fixed rule, not by how well a method does: among the moving test tracks that reach the full horizon and turn by
45..135 degrees between the end of the observation and the horizon (where a constant-velocity guess fails and
the map has something to say; U-turns excluded), the longest walks, no two starting within 15 m of each other.

    python -m analysis.qualitative [--quick] [--out paper/build]
"""

from __future__ import annotations

import sys

import numpy as np
import pandas as pd

from analysis import common
from analysis.runner import Context, StageResult

TITLE = "Qualitative examples"


def pick_tracks(test, observe: int, horizon: float, k: int) -> list[int]:
    """``k`` ids of moving test tracks reaching ``horizon`` after the observation, turning by 45..135 degrees,
    longest path first, starts at least 15 m apart."""
    rows = []
    moving = set(test.moving().person_ids.tolist())
    for pid, f in test:
        if pid not in moving:
            continue
        t = f["t"].to_numpy()
        if len(t) <= observe + 2 or t[-1] - t[observe] < horizon:
            continue
        end = np.searchsorted(t, t[observe] + horizon)
        end = min(end, len(t) - 1)
        xy = f[["x", "y"]].to_numpy()
        d0 = xy[observe] - xy[max(observe - 2, 0)]
        d1 = xy[end] - xy[max(end - 2, 0)]
        net = xy[end] - xy[observe]
        turn = abs(np.angle(np.exp(1j * (np.arctan2(d1[1], d1[0]) - np.arctan2(d0[1], d0[0])))))
        length = float(np.hypot(*np.diff(xy[observe : end + 1], axis=0).T).sum())
        rows.append((int(pid), turn, length, xy[observe], np.hypot(*net)))
    ok = [r for r in rows if np.radians(45) <= r[1] <= np.radians(135) and r[4] > 10.0]
    rows = sorted(ok, key=lambda r: -r[2])
    picked, starts = [], []
    for pid, _, _, start, _ in rows:
        if any(np.hypot(*(start - s)) < 15.0 for s in starts):
            continue
        picked.append(pid)
        starts.append(start)
        if len(picked) == k:
            break
    return picked


def _reference_stops(pred, pid) -> np.ndarray:
    """(k, 2) [m] last live positions of the samples of ``pid`` that stop before the prediction's last step."""
    c = pred.ds.sel(person=pid)
    alive = c["alive"].values
    steps = pred.ds.attrs.get("n_steps")  # per person: the steps the protocol predicts
    where = np.flatnonzero(pred.ds["person"].values == pid)
    n_steps = int(steps[where[0]]) if steps is not None and len(where) else alive.shape[1]
    out = []
    for j in range(alive.shape[0]):
        live = np.flatnonzero(alive[j])
        if len(live) and live[-1] < n_steps - 1:
            out.append((c["x"].values[j, live[-1]], c["y"].values[j, live[-1]]))
    return np.asarray(out, float).reshape(-1, 2)


def run(ctx: Context) -> StageResult:
    import bayes_cliff as bc

    s = ctx.settings
    n = max(s.sizes)
    test = ctx.data.test
    ids = pick_tracks(test, s.observe, s.horizon, s.qualitative_tracks)
    if not ids:
        return StageResult(name="qualitative", title=TITLE, text="No test track reaches the horizon: no examples.")
    sub = test.select(ids)
    cmap = common.fit_map(ctx, n, 0)
    model = common.train_lstm(ctx, n, 0)
    cliff = bc.predict(cmap, sub, method="cliff", key=common.key(s.seed, "qualitative"), **common.predict_kwargs(ctx))
    ref = bc.predict(cmap, sub, method="cliff", key=common.key(s.seed, "qualitative"),
                     **{**common.predict_kwargs(ctx), "mode": "reference"})
    lstm = bc.predict(model, sub, method="lstm", **common.predict_kwargs(ctx))
    plt = common.style()
    bg = ctx.data.background
    n_pan = len(ids)
    cols = 1 if n_pan == 1 else 2
    rows_ = int(np.ceil(n_pan / cols))
    aspect = 0.72  # every panel shows a window of this height / width around its track
    fig, axes = plt.subplots(rows_, cols, figsize=(6.4 * cols, 6.4 * aspect * rows_ + 0.8), squeeze=False)
    summary = []
    for ax, pid in zip(axes.ravel(), ids, strict=False):
        common.draw_background(ax, bg, alpha=0.55)
        f = sub.person(pid)
        xy = f[["x", "y"]].to_numpy()
        t = f["t"].to_numpy()
        t0 = t[s.observe]
        fut = (t >= t0) & (t <= t0 + s.horizon)
        c = cliff.ds.sel(person=pid)
        for j in range(c.sizes["sample"]):
            a = c["alive"].values[j]
            ax.plot(c["x"].values[j][a], c["y"].values[j][a], color=common.COLORS["cliff"], lw=0.8, alpha=0.35,
                    zorder=2, label="CLiFF-LHMP samples" if j == 0 else None)
        stops = _reference_stops(ref, pid)
        if len(stops):
            ax.plot(stops[:, 0], stops[:, 1], "x", color="#0b2f57", ms=6, mew=1.6, zorder=5,
                    label="reference rollout stops")
        ll = lstm.ds.sel(person=pid)
        ax.plot(ll["x"].values[0], ll["y"].values[0], color=common.COLORS["lstm"], lw=2.2, zorder=3, label="LSTM")
        ax.plot(xy[fut, 0], xy[fut, 1], color=common.COLORS["truth"], lw=2.2, zorder=4, label="ground truth")
        ax.plot(xy[: s.observe + 1, 0], xy[: s.observe + 1, 1], color=common.COLORS["observed"], lw=3.5, zorder=5,
                label="observed")
        ax.plot(*xy[s.observe], "o", color=common.COLORS["observed"], ms=5, zorder=6)
        pad = 12.0
        pts = np.concatenate([xy[: s.observe + 1], xy[fut], np.c_[ll["x"].values[0], ll["y"].values[0]],
                              np.c_[c["x"].values[c["alive"].values], c["y"].values[c["alive"].values]]])
        lo, hi = pts.min(0) - pad, pts.max(0) + pad
        centre, span = (lo + hi) / 2, hi - lo
        w = max(span[0], span[1] / aspect)
        ax.set_xlim(centre[0] - w / 2, centre[0] + w / 2)
        ax.set_ylim(centre[1] - w * aspect / 2, centre[1] + w * aspect / 2)
        ax.set_aspect("equal", adjustable="box")
        ax.set_title(f"person {pid}")
        ax.set_xlabel("x [m]")
        ax.set_ylabel("y [m]")
        r = ref.ds.sel(person=pid)
        summary.append({"person": pid, "track_s": float(t[-1] - t[0]), "alive_samples_at_end":
                        int(c["alive"].values[:, -1].sum()), "reference_alive_at_end":
                        int(r["alive"].values[:, -1].sum()), "reference_stopped": len(stops),
                        "samples": int(c.sizes["sample"])})
    for ax in axes.ravel()[n_pan:]:
        ax.set_visible(False)
    axes.ravel()[0].legend(loc="best", fontsize=8, frameon=True, framealpha=0.85)
    fig.suptitle(f"Predictions up to {s.horizon:g} s (map and LSTM from {n} training tracks)", fontsize=11)
    fig.tight_layout()
    path = common.save_figure(fig, ctx, "qualitative")
    text = (f"{len(ids)} test tracks chosen by a fixed rule (they turn by 45-135° within {s.horizon:g} s after the "
            f"observation; longest walks first; starts >= 15 m apart); {s.samples} CLiFF-LHMP samples each "
            f"(the {s.mode} mode), the LSTM's single prediction, and x where a rollout of the reference mode "
            "(same map, same key) stops before the horizon because the map has no location within r_s: "
            f"{int(sum(r['reference_stopped'] for r in summary))} of {s.samples * len(ids)} reference rollouts "
            "stop in these panels (table qualitative_tracks).")
    return StageResult(name="qualitative", title=TITLE, text=text,
                       tables={"qualitative_tracks": pd.DataFrame(summary)},
                       figures=[(path, "Observed (green), ground truth (red), CLiFF-LHMP samples (blue), "
                                       "LSTM (orange), x: where a reference-mode rollout stops")])


def main(argv: list[str] | None = None) -> int:
    common.script_main(run, __doc__.splitlines()[0], argv)
    return 0


if __name__ == "__main__":
    sys.exit(main())
