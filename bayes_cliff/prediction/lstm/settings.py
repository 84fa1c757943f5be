"""Settings of the LSTM baseline: the ``[lstm]`` table of a model TOML (``models/lstm-atc-paper.toml``)."""

from __future__ import annotations

import math
from dataclasses import dataclass

from bayes_cliff.errors import SettingsError

#: learning-rate schedules of the ``lr_schedule`` key (:mod:`bayes_cliff.prediction.lstm.schedule`)
LR_SCHEDULES = ("plateau", "constant")


@dataclass(frozen=True)
class LSTMSettings:
    """Defaults of the ``[lstm]`` table of a model TOML (units in the names' comments)."""

    observe: int = 3  # observed points at the prediction rate 1/dt
    dt: float = 1.0  # [s] prediction step
    horizon: float = 60.0  # [s] predicted (and trained) horizon
    min_duration: float = 0.0  # [s] extra filter on training tracks (complete windows are required anyway)
    hidden_size: int = 128  # paper
    learning_rate: float = 0.003  # paper (Adam)
    batch_size: int = 64  # windows per step
    max_steps: int = 5000  # step budget, the same for every training-set size (early stopping decides first)
    eval_every: int = 100  # steps between validation checks
    patience: int = 6  # validation checks without a (smoothed) improvement before stopping
    val_fraction: float = 0.1  # share of tracks held out for validation (at least 1)
    window_stride: int = 1  # [points] between training anchors on one track
    clip_norm: float = 1.0  # global gradient-norm clip
    val_smoothing: float = 0.5  # EMA weight of the previous smoothed validation loss (0 = raw) for the decisions
    min_improvement: float = 0.002  # relative fall of the smoothed validation loss that counts as an improvement
    lr_schedule: str = "plateau"  # "plateau" (cut the rate on a validation plateau) or "constant"
    lr_factor: float = 0.5  # multiplier of the learning rate at each plateau
    lr_patience: int = 2  # checks without improvement (since the last one or the last cut) before a cut
    min_learning_rate: float = 1e-4  # the rate is never cut below this
    max_val_windows: int = 1024  # validation windows used (a fixed random subset when more)

    @property
    def horizon_steps(self) -> int:
        """Number of predicted steps after the anchor (``floor(horizon / dt)``)."""
        return int(math.floor(self.horizon / self.dt + 1e-9))

    def check(self) -> LSTMSettings:
        """Raise :class:`SettingsError` on values that cannot work; return self."""
        if not (self.dt > 0 and math.isfinite(self.dt)):
            raise SettingsError(f"lstm: dt must be > 0 s, got {self.dt}")
        if not (self.horizon > 0 and math.isfinite(self.horizon)) or self.horizon_steps < 1:
            raise SettingsError(f"lstm: horizon must be at least one step dt={self.dt} s, got {self.horizon}")
        ints = ("observe", "hidden_size", "batch_size", "max_steps", "eval_every", "patience", "window_stride",
                "lr_patience")
        for name in (*ints, "max_val_windows"):
            value = getattr(self, name)
            if not isinstance(value, int) or isinstance(value, bool) or value < 1:
                raise SettingsError(f"lstm: {name} must be a positive integer, got {value!r}")
        if not 0 < self.val_fraction < 1:
            raise SettingsError(f"lstm: val_fraction must be in (0, 1), got {self.val_fraction}")
        for name in ("learning_rate", "clip_norm", "min_learning_rate"):
            value = getattr(self, name)
            if not (isinstance(value, int | float) and math.isfinite(value) and value > 0):
                raise SettingsError(f"lstm: {name} must be a number > 0, got {value!r}")
        if self.lr_schedule not in LR_SCHEDULES:
            raise SettingsError(f"lstm: lr_schedule must be one of {', '.join(LR_SCHEDULES)}, got {self.lr_schedule!r}")
        for name in ("val_smoothing", "min_improvement"):
            value = getattr(self, name)
            if not (isinstance(value, int | float) and 0 <= value < 1):
                raise SettingsError(f"lstm: {name} must be in [0, 1), got {value!r}")
        if not (isinstance(self.lr_factor, int | float) and 0 < self.lr_factor <= 1):
            raise SettingsError(f"lstm: lr_factor must be in (0, 1], got {self.lr_factor!r}")
        if self.min_duration < 0:
            raise SettingsError(f"lstm: min_duration must be >= 0 s, got {self.min_duration}")
        return self
