"""How much ADE a calibrated cloud costs: the default predictor's samples widened around their own centroid.

On the ATC validation split of docs/prediction-modes.md (the EM map of 80 % of the ``_train`` people, seed 0; the
other 20 % ≥ 60 s predicted, nothing from ``_test``), every sample's deviation from its person's cloud centroid
at each step is scaled by ``k_along`` along the direction from the start to the centroid and by ``k_across``
across it. The centre and the cloud's shape stay and only its spread grows, so the ADE this costs for a given
90 % radius coverage is the scale of what a wider rollout with the same centre pays (a cloud reshaped otherwise
may pay somewhat less). Not a predictor: a measurement, complete protocol, 20 samples.

    python -m analysis.spread_bound [--seed 1] [--out benchmarks/results/spread_bound.csv] [--figure F.png]
"""

from __future__ import annotations

import argparse
import sys

import jax
import numpy as np
import pandas as pd

import bayes_cliff as bc
from bayes_cliff.atomic import atomic_path
from bayes_cliff.data.paths import shared_data_dir
from bayes_cliff.evaluation.metrics import evaluate
from bayes_cliff.prediction.predictions import Predictions

#: (k_along, k_across) scalings measured
SCALES = ((1.0, 1.0), (1.15, 1.0), (1.3, 1.0), (1.6, 1.0), (1.0, 1.3), (1.0, 1.6), (1.2, 1.2), (1.3, 1.3))
HORIZONS = (10.0, 30.0, 60.0)


def validation_split(seed: int = 0):
    """(map-fitting tracks, validation tracks ≥ 60 s) of the ATC ``_train`` files: 1/5 of the people by
    ``numpy.random.default_rng(seed)``, as in docs/prediction-modes.md."""
    train = bc.read(str(shared_data_dir() / "atc" / "atc-1024-*_train.csv"), format="atc-1hz")
    ids = np.sort(train.person_ids)
    val_ids = np.random.default_rng(seed).choice(ids, size=len(ids) // 5, replace=False)
    return train.select(np.setdiff1d(ids, val_ids)), train.select(val_ids).min_duration(60)


def widened(pred: Predictions, k_along: float, k_across: float) -> Predictions:
    """``pred`` with each sample's deviation from its cloud's centroid (per person and step) scaled by
    ``k_along`` along the start → centroid direction and ``k_across`` across it."""
    ds = pred.ds
    x, y = ds.x.values.astype(np.float64), ds.y.values.astype(np.float64)
    cx, cy = x.mean(1, keepdims=True), y.mean(1, keepdims=True)
    ux, uy = cx - x[:, :1, :1], cy - y[:, :1, :1]
    norm = np.hypot(ux, uy)
    safe = np.maximum(norm, 1e-12)
    ux, uy = np.where(norm > 0, ux / safe, 1.0), np.where(norm > 0, uy / safe, 0.0)
    along, across = (x - cx) * ux + (y - cy) * uy, -(x - cx) * uy + (y - cy) * ux
    nx = cx + k_along * along * ux - k_across * across * uy
    ny = cy + k_along * along * uy + k_across * across * ux
    return Predictions.from_arrays(ds.person.values, ds.t.values, nx, ny, ds.alive.values, pred.method,
                                   dict(ds.attrs))


def measure(seed: int = 1) -> pd.DataFrame:
    """One row per scaling: ADE, cover90, cover50 and energy at 10 / 30 / 60 s (default mode, ``seed``)."""
    fit_tracks, val = validation_split()
    cmap = bc.fit(fit_tracks, key=jax.random.key(0), progress=False)
    pred = bc.predict(cmap, val, preset="atc-paper", key=jax.random.key(seed))
    rows = []
    for ka, kc in SCALES:
        t = evaluate(widened(pred, ka, kc), val, horizons=list(HORIZONS), protocol="complete").set_index("horizon_s")
        row = {"k_along": ka, "k_across": kc, "seed": seed, "n_people_60": int(t.loc[60.0, "n_people"])}
        for h in HORIZONS:
            r = t.loc[h]
            row.update({f"ade{h:g}": r.ade_mean, f"cover90_{h:g}": r.cover90, f"cover50_{h:g}": r.cover50,
                        f"energy{h:g}": r.energy})
        rows.append(row)
    return pd.DataFrame(rows)


def figure(table: pd.DataFrame, path: str) -> None:
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 3, figsize=(11, 3.4), constrained_layout=True)
    for ax, h in zip(axes, HORIZONS, strict=True):
        for label, sel in (("along", table.k_across == 1.0), ("across", table.k_along == 1.0),
                           ("both", table.k_along == table.k_across)):
            part = table[sel].sort_values(f"ade{h:g}")
            ax.plot(part[f"ade{h:g}"], part[f"cover90_{h:g}"], "o-", label=f"widened {label}")
        ax.axhspan(0.80, 0.97, color="0.9", zorder=0, label="target 0.80-0.97")
        ax.set(xlabel=f"ADE@{h:g} s [m]", ylabel="90 % radius coverage", title=f"{h:g} s")
    axes[0].legend(fontsize=8)
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=120, format="png")
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seed", type=int, default=1, help="rollout key (the map is always key 0)")
    ap.add_argument("--out", help="CSV of the table")
    ap.add_argument("--figure", help="PNG of coverage against ADE")
    a = ap.parse_args(argv)
    table = measure(a.seed)
    pd.set_option("display.width", 200)
    print(table.round(3).to_string(index=False))
    if a.out:
        with atomic_path(a.out) as tmp:
            table.to_csv(tmp, index=False)
    if a.figure:
        figure(table, a.figure)
    return 0


if __name__ == "__main__":
    sys.exit(main())
