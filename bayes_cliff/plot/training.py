"""The LSTM training figure: training and validation loss against steps (from
:func:`bayes_cliff.prediction.lstm.curves_table`), the kept check marked, learning-rate cuts dotted."""

from __future__ import annotations

import numpy as np

from bayes_cliff.plot.style import COLORS


def training_curves(tables: dict, *, title: str | None = None):
    """Training and validation loss against steps, one panel per entry of ``{label: curves_table}``; the kept
    (best-validation) check is marked and the learning-rate cuts are dotted lines. Returns the figure."""
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(tables), figsize=(4.6 * len(tables), 3.4), squeeze=False)
    for ax, (label, t) in zip(axes[0], tables.items(), strict=True):
        tr = t[t["step"] > 0]
        ax.plot(tr["step"], tr["train_loss"], color=COLORS.get("cvm", "0.5"), lw=1.2, label="training (mean)")
        ax.plot(t["step"], t["val_loss"], color=COLORS.get("lstm", "C1"), lw=1.5, label="validation")
        if t["val_smoothed"].notna().any():
            ax.plot(t["step"], t["val_smoothed"], color=COLORS.get("lstm", "C1"), lw=1, ls="--", label="val. smoothed")
        best = t[t["best"]]
        ax.plot(best["step"], best["val_loss"], "k*", ms=9, label=f"kept (step {int(best['step'].iloc[0])})"
                if len(best) else "kept")
        lr = t["learning_rate"].to_numpy()
        for k in np.flatnonzero(np.diff(lr) < 0):
            ax.axvline(t["step"].iloc[k], color="0.6", lw=0.8, ls=":")
        finite = t[["train_loss", "val_loss"]].iloc[1:].to_numpy()
        finite = finite[np.isfinite(finite)]
        if finite.size:
            ax.set_ylim(0.9 * finite.min(), min(1.15 * np.percentile(finite, 95), finite.max() * 1.05))
        ax.set_xlabel("training step")
        ax.set_ylabel("loss (normalised displacement MSE)")
        ax.set_title(str(label))
        ax.legend(fontsize=8)
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    return fig
