"""Training curves of an LSTM: its training record's ``history`` as a table (one row per validation check)."""

from __future__ import annotations

from typing import Any

import pandas as pd

#: columns of :func:`curves_table` (losses dimensionless: squared error of normalised displacements)
COLUMNS = ("step", "train_loss", "val_loss", "val_smoothed", "learning_rate")


def curves_table(info: dict[str, Any]) -> pd.DataFrame:
    """``info["history"]`` -> DataFrame with :data:`COLUMNS`, plus ``best`` (the check whose weights were kept).

    ``train_loss`` is the mean batch loss since the previous check (NaN for step 0, the untrained model);
    ``learning_rate`` the rate used during those steps. Records of files written before the smoothed loss and the
    rate were recorded (3-value rows) get NaN there.
    """
    rows = [tuple(r) + (float("nan"),) * (len(COLUMNS) - len(r)) for r in info.get("history", [])]
    table = pd.DataFrame(rows, columns=list(COLUMNS))
    table["step"] = table["step"].astype(int)
    table["best"] = table["step"] == int(info.get("best_step", -1))
    return table
