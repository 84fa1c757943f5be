"""Vanilla LSTM baseline for long-term motion prediction (equinox ``LSTMCell`` + optax Adam).

Model
    One ``LSTMCell`` and a linear read-out, run **autoregressively**: the cell reads the ``observe``
    observed displacements (metres per ``dt``, normalised per axis), then the read-out predicts the next
    displacement, which is fed back as the next input, ``horizon / dt`` times. Training feeds the model its
    own predictions too (no teacher forcing), so training and prediction run the same program and a model
    trained to 60 s can also be asked for any shorter horizon (a prefix of the same rollout).

Data
    Positions are linearly interpolated from each track on the grid of the prediction rate: the observed
    positions at ``t_a - (observe - j) dt`` (j = 0..observe, clamped at the track's first point) and the
    future at ``t_a + k dt`` (k = 1..horizon/dt), where ``a = observe`` is the anchor point, the first point
    after the observed window. Training uses every anchor ``a = s + observe`` (s = 0, stride, 2 stride, ...)
    whose future is complete; prediction anchors at point ``observe``. Tracks recorded at a rate other
    than ``1 / dt`` are first resampled to ``1 / dt`` (``Trajectories.resample``) so that ``observe`` counts
    points at the prediction rate.

Loss
    Mean squared error of the normalised per-step displacements over the whole horizon, with the model fed its own
    predictions. (On ATC, seed 0, the squared *position* error over the horizon, tried first with a slightly larger
    budget, was worse at every horizon: ADE at 10 s / 60 s of 3.1 / 12.2 m vs 1.8 / 10.1 m with 1,000 tracks,
    3.1 / 11.7 vs 2.1 / 11.3 m with 100.) Gradients are clipped to a global norm of ``clip_norm`` (1).

Budget rule (the same code and rule for 100 and for 1,000 tracks, nothing tuned per size)
    Adam steps of ``batch_size`` windows (64) drawn uniformly (with replacement) from the training windows;
    ``val_fraction`` of the *tracks* (10 %, at least one) is held out. Every ``eval_every`` steps (100) the
    validation loss is computed and smoothed (EMA, ``val_smoothing`` 0.5); a check improves only if the smoothed loss
    falls by ``min_improvement`` (0.2 %) relative. After ``lr_patience`` (2) checks without improvement the learning
    rate is halved (reduce-on-plateau, :mod:`.schedule`), after ``patience`` (6) training stops, and the
    best-validation weights are kept. ``max_steps`` (5,000) is a safety budget that early stopping should reach
    first; the record says which ended training (``stop_reason``) and at which step validation was best. Fewer
    tracks thus see more epochs, and early stopping is what guards against over-fitting. The recipe was chosen on
    the validation split of the ATC ``_train`` tracks only (``models/lstm-atc-paper.toml``).

Everything random takes a ``jax.random`` key; the same key gives the same weights. In :func:`train`, the draw of
``tracks=N`` uses the key itself (``candidates.subset(N, key)``, the draw a map gets from the same key and the same
candidate set, :func:`training_candidates`); the validation split, initialisation and batches use
``fold_in(key, 1)``.

Modules: :mod:`.settings` (``[lstm]`` table), :mod:`.model` (LSTM, normaliser, displacements), :mod:`.windows`
(windows from tracks), :mod:`.schedule` (reduce-on-plateau, early stopping), :mod:`.train` (one model, or M at
once with ``train_many``), :mod:`.curves` (the training record as a table), :mod:`.weights` (the ``.npz`` file),
:mod:`.prediction`. The plain-loop references used by tests and benchmarks are in :mod:`bayes_cliff.loops.lstm`.
"""

from __future__ import annotations

from bayes_cliff.prediction.lstm.curves import curves_table
from bayes_cliff.prediction.lstm.model import (
    LSTM,
    Normaliser,
    TrainedLSTM,
    displacements,
    init_model,
    loss_fn,
    rollout,
    rollout_jit,
    window_losses,
)
from bayes_cliff.prediction.lstm.prediction import PREDICT_CHUNK, predict, predict_tracks
from bayes_cliff.prediction.lstm.schedule import Plateau
from bayes_cliff.prediction.lstm.settings import LR_SCHEDULES, LSTMSettings
from bayes_cliff.prediction.lstm.train import (
    TrainingDiverged,
    cached_chunk,
    fit_arrays,
    fit_many,
    make_optimizer,
    make_train_step,
    split_tracks,
    train,
    train_many,
)
from bayes_cliff.prediction.lstm.weights import FORMAT, VERSION, load, save
from bayes_cliff.prediction.lstm.windows import (
    RATE_TOLERANCE,
    at_rate,
    is_complete,
    padded_to_tracks,
    track_windows,
    tracks_of,
    training_candidates,
    windows,
)

__all__ = [
    "FORMAT", "LR_SCHEDULES", "LSTM", "LSTMSettings", "Normaliser", "PREDICT_CHUNK", "Plateau", "RATE_TOLERANCE",
    "TrainedLSTM", "TrainingDiverged", "VERSION", "at_rate", "cached_chunk", "curves_table",
    "displacements",
    "fit_arrays", "fit_many", "init_model", "is_complete", "load", "loss_fn", "make_optimizer", "make_train_step",
    "padded_to_tracks", "predict", "predict_tracks", "rollout", "rollout_jit", "save", "split_tracks",
    "track_windows", "tracks_of", "train", "train_many", "training_candidates", "window_losses", "windows",
]
