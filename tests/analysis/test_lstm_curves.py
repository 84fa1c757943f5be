"""The LSTM-training stage's per-N summary and the curves figure, from hand-made training records."""

from __future__ import annotations

import pandas as pd

from analysis import lstm_curves
from bayes_cliff.cli.train_lstm import curves_paths
from bayes_cliff.plot.training import training_curves
from bayes_cliff.prediction.lstm import curves_table


def test_per_n_summary_by_hand():
    runs = pd.DataFrame({"N": [100, 100, 1000], "draw": [0, 1, 0], "steps": [1800, 2000, 3300],
                         "best_step": [1200, 1400, 2700], "best_val_loss": [1.2, 1.4, 1.77],
                         "stop_reason": ["patience", "budget", "patience"]})
    out = lstm_curves.per_n(runs).set_index("N")
    assert out.loc[100, "best step"] == "1300 ± 141" and out.loc[100, "ended by budget"] == "1/2"
    assert out.loc[100, "best validation loss"] == "1.300 ± 0.141" and out.loc[1000, "ended by budget"] == "0/1"


def test_curves_table_of_an_old_record_and_the_figure(tmp_path):
    info = {"best_step": 100, "history": [[0, float("nan"), 2.0], [100, 1.5, 1.8], [200, 1.4, 1.9]]}  # 3-value rows
    t = curves_table(info)
    assert list(t["best"]) == [False, True, False] and t["learning_rate"].isna().all()
    fig = training_curves({"old file": t})
    assert len(fig.axes) == 1
    assert [p.name for p in curves_paths(tmp_path / "w.npz")] == ["w.curves.csv", "w.curves.png"]
