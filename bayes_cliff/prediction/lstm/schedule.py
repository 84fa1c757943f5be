"""When to cut the learning rate and when to stop: reduce-on-plateau on a smoothed validation curve.

Every validation check feeds the raw validation loss to :meth:`Plateau.update`. The loss is smoothed by an
exponential moving average (``smoothing`` = weight of the previous smoothed value; 0 = raw), and a check counts as
an *improvement* only if the smoothed loss falls below ``(1 - min_improvement)`` times the best smoothed loss so
far, so that a noisy validation curve neither stops training nor cuts the rate on one lucky or unlucky check.
After ``lr_patience`` checks without an improvement since the last improvement or cut, the learning rate is
multiplied by ``lr_factor`` (not below ``min_learning_rate``); after ``patience`` checks without an improvement,
training stops. The best *raw* validation loss decides which weights are kept (:mod:`.train`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

from bayes_cliff.prediction.lstm.settings import LSTMSettings


@dataclass(frozen=True)
class Plateau:
    """State of the schedule after some checks (pure: :meth:`update` returns a new one)."""

    learning_rate: float  # current rate
    smoothed: float = math.nan  # EMA of the validation loss
    best_smoothed: float = math.inf
    stale: int = 0  # checks since the last improvement
    since_cut: int = 0  # checks since the last improvement or learning-rate cut
    stop: bool = False  # patience exhausted
    cut: bool = False  # the last update cut the rate

    @staticmethod
    def start(settings: LSTMSettings) -> Plateau:
        return Plateau(learning_rate=float(settings.learning_rate))

    def update(self, val: float, settings: LSTMSettings) -> Plateau:
        """The state after one validation check with raw loss ``val``."""
        a = settings.val_smoothing
        smoothed = val if math.isnan(self.smoothed) else a * self.smoothed + (1.0 - a) * val
        if smoothed < self.best_smoothed * (1.0 - settings.min_improvement):
            return replace(self, smoothed=smoothed, best_smoothed=smoothed, stale=0, since_cut=0, cut=False)
        stale, since_cut, lr, cut = self.stale + 1, self.since_cut + 1, self.learning_rate, False
        if settings.lr_schedule == "plateau" and since_cut >= settings.lr_patience:
            new = max(lr * settings.lr_factor, settings.min_learning_rate)
            cut, lr, since_cut = new < lr, new, 0
        return replace(self, smoothed=smoothed, stale=stale, since_cut=since_cut, learning_rate=lr, cut=cut,
                       stop=stale >= settings.patience)
