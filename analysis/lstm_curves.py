"""LSTM training: how every LSTM of the data-efficiency sweep ended, and its training curves for the smallest and
the largest N.

For every (N, draw) of the sweep (the cached LSTMs of :func:`analysis.common.train_lstm`, trained if missing):
steps run, the step and value of the best validation loss, what ended training (the validation ``patience`` or
the step ``budget``) and the learning-rate cuts. Figure: training and validation loss against steps for the
smallest and the largest N (draw 0). Everything here is validation data (held-out ``_train`` tracks), never test.

    python -m analysis.lstm_curves [--quick] [--out paper/build]
"""

from __future__ import annotations

import sys

import pandas as pd

from analysis import common
from analysis.runner import Context, StageResult

TITLE = "LSTM training: early stopping on validation at every training-set size"


def records(ctx: Context) -> pd.DataFrame:
    """One row per (N, draw): tracks, steps, best step, best validation loss, stop reason, learning-rate cuts."""
    s = ctx.settings
    rows = []
    for n in s.sizes:
        for r in range(s.repetitions):
            info = common.train_lstm(ctx, n, r).info
            rows.append({"N": int(n), "draw": r, "train_tracks": info.get("train_tracks"),
                         "val_tracks": info.get("val_tracks"), "steps": info.get("steps"),
                         "best_step": info.get("best_step"), "best_val_loss": info.get("best_val_loss"),
                         "stop_reason": info.get("stop_reason", "patience" if info.get("stopped_early") else "budget"),
                         "lr_cuts": len(info.get("lr_cuts", [])),
                         "final_lr": info.get("final_learning_rate", float("nan"))})
    return pd.DataFrame(rows)


def per_n(table: pd.DataFrame) -> pd.DataFrame:
    """Per N: mean ± std over draws of the best step and the best validation loss, and how many ended by budget."""
    rows = []
    for n, g in table.groupby("N", sort=True):
        sd = len(g) > 1
        rows.append({"N": int(n), "draws": len(g),
                     "best step": common.pm(g["best_step"].mean(), g["best_step"].std() if sd else float("nan"), 0),
                     "steps run": common.pm(g["steps"].mean(), g["steps"].std() if sd else float("nan"), 0),
                     "best validation loss": common.pm(g["best_val_loss"].mean(),
                                                       g["best_val_loss"].std() if sd else float("nan"), 3),
                     "ended by budget": f"{int((g['stop_reason'] == 'budget').sum())}/{len(g)}"})
    return pd.DataFrame(rows)


def figure(ctx: Context) -> str:
    from bayes_cliff.plot.training import training_curves
    from bayes_cliff.prediction.lstm import curves_table

    common.style()
    s = ctx.settings
    tables = {}
    for n in sorted({min(s.sizes), max(s.sizes)}):
        info = common.train_lstm(ctx, n, 0).info
        tables[f"N = {n} (draw 0): {info.get('stop_reason', '?')} at step {info.get('steps')}"] = curves_table(info)
    return common.save_figure(training_curves(tables), ctx, "lstm_curves")


def run(ctx: Context) -> StageResult:
    s = ctx.settings
    lstm_s = s.lstm_settings()
    table = records(ctx)
    summary = per_n(table)
    fig = figure(ctx)
    budget = int((table["stop_reason"] == "budget").sum())
    text = (
        f"Every LSTM of the sweep ({len(table)} trainings: {len(s.sizes)} sizes x {s.repetitions} draws) is trained "
        f"with one rule: Adam, lr {lstm_s.learning_rate:g} ({lstm_s.lr_schedule} schedule: x{lstm_s.lr_factor:g} after "
        f"{lstm_s.lr_patience} checks without improvement, not below {lstm_s.min_learning_rate:g}), batch "
        f"{lstm_s.batch_size}, a validation check every {lstm_s.eval_every} steps on {100 * lstm_s.val_fraction:g}% "
        f"held-out training tracks, smoothed (EMA {lstm_s.val_smoothing:g}, improvement = "
        f"{100 * lstm_s.min_improvement:g}% relative); training stops after {lstm_s.patience} checks without "
        f"improvement and keeps the best weights; {lstm_s.max_steps} steps is only a safety budget. {budget} of "
        f"{len(table)} trainings were ended by the budget rather than by validation."
    )
    return StageResult(
        name="lstm_curves", title=TITLE, text=text,
        tables={"lstm_training": summary, "lstm_training_runs": table},
        figures=[(fig, "LSTM training and validation loss against steps for the smallest and largest N (draw 0); "
                       "star: the kept weights; dotted: learning-rate cuts")],
        claims=[{"claim": "every LSTM of the sweep is trained until validation stops improving",
                 "paper": "(not stated)", "this_run": f"{len(table) - budget}/{len(table)} ended by patience",
                 "holds": budget == 0}],
        numbers={"runs": table.to_dict(orient="records")},
        inline=("lstm_training",),
    )


def main(argv: list[str] | None = None) -> int:
    common.script_main(run, __doc__.splitlines()[0], argv)
    return 0


if __name__ == "__main__":
    sys.exit(main())
