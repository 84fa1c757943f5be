"""LSTM predictions: one deterministic rollout per person from the observed window to the horizon."""

from __future__ import annotations

import math
import os
import warnings
from collections.abc import Sequence
from typing import TYPE_CHECKING

import jax.numpy as jnp
import numpy as np

from bayes_cliff.errors import DataWarning, InputError, SettingsError
from bayes_cliff.prediction.lstm.model import TrainedLSTM, rollout_jit
from bayes_cliff.prediction.lstm.weights import load
from bayes_cliff.prediction.lstm.windows import at_rate, track_windows, tracks_of

if TYPE_CHECKING:  # pragma: no cover
    from bayes_cliff.data.trajectories import Trajectories
    from bayes_cliff.prediction.predictions import Predictions

#: people per compiled prediction call by default (inputs are padded to a multiple of it: one compilation per model)
PREDICT_CHUNK = 256


def predict_tracks(trained: TrainedLSTM, tracks: Sequence[tuple[np.ndarray, np.ndarray]], *, n_steps: int,
                   chunk: int = PREDICT_CHUNK):
    """Tracks ``[(t, xy), ...]`` -> (t (P, n+1) [s], xy (P, n+1, 2) [m]): step 0 = point ``observe``, then every dt.

    Every track must have more than ``observe`` points and ``n_steps`` must not exceed the trained horizon. The
    model always rolls out its trained horizon over chunks of ``chunk`` people (one compilation) and
    the result is cut to ``n_steps``.
    """
    s = trained.settings
    o = s.observe
    if not 1 <= n_steps <= s.horizon_steps:
        raise SettingsError(f"lstm: n_steps must be in 1..{s.horizon_steps} (the trained horizon), got {n_steps}")
    ins = [track_windows(t, xy, observe=o, n_steps=1, dt=s.dt, anchors=np.array([o]))[0][0] for t, xy in tracks]
    inputs = np.stack(ins).astype(np.float32)
    pad = -len(ins) % chunk
    inputs = np.concatenate([inputs, np.zeros((pad, o, 2), np.float32)])
    rel = np.concatenate(
        [
            np.asarray(rollout_jit(trained.model, trained.norm, jnp.asarray(part), s.horizon_steps))
            for part in np.split(inputs, inputs.shape[0] // chunk)
        ]
    )[: len(ins), :n_steps].astype(np.float64)
    start = np.stack([xy[o] for _, xy in tracks])
    out_xy = np.concatenate([start[:, None], start[:, None] + rel], axis=1)
    out_t = np.array([t[o] for t, _ in tracks])[:, None] + s.dt * np.arange(n_steps + 1)[None, :]
    return out_t, out_xy


def predict(
    model_file_or_loaded: str | os.PathLike | TrainedLSTM,
    trajectories: Trajectories,
    *,
    observe: int,
    horizon: float,
    dt: float,
    chunk: int = PREDICT_CHUNK,
) -> Predictions:
    """One deterministic rollout per person (sample size 1) to the full ``horizon`` [s].

    Step 0 is point ``observe`` (the first point after the observed window) at its time; then every ``dt`` [s]
    up to ``floor(horizon / dt)`` steps, whatever the length of the track (evaluation cuts). ``observe`` and
    ``dt`` must be those the model was trained with and ``horizon`` at most its trained horizon, else
    :class:`InputError` naming the weights file. Tracks with too few points are dropped with a DataWarning.
    Data recorded at a rate more than 5 % away from ``1 / dt`` is first resampled to ``1 / dt`` (DataWarning), and
    step 0 is then point ``observe`` of the resampled track, as in training. ``chunk``: people per compiled call.
    """
    from bayes_cliff.prediction.predictions import Predictions

    trained = model_file_or_loaded if isinstance(model_file_or_loaded, TrainedLSTM) else load(model_file_or_loaded)
    s = trained.settings
    if observe != s.observe or abs(dt - s.dt) > 1e-9 * max(1.0, s.dt) or horizon > s.horizon + 1e-9:
        raise InputError(
            trained.path,
            f"LSTM trained for observe={s.observe} points, dt={s.dt:g} s, horizon={s.horizon:g} s; asked for"
            f" observe={observe}, dt={dt:g} s, horizon={horizon:g} s (train a model for these settings)",
        )
    n_steps = int(math.floor(horizon / dt + 1e-9))
    if n_steps < 1:
        raise SettingsError(f"predict: horizon must be at least one step dt={dt:g} s, got {horizon:g}")
    tr = at_rate(trajectories, dt) if len(trajectories) else trajectories
    tracks = tracks_of(tr)
    ok = np.array([t.shape[0] > observe for t, _ in tracks], bool)
    if not ok.all():
        warnings.warn(
            f"lstm: dropped {int((~ok).sum())} track(s) with {observe} or fewer points (nothing to predict)",
            DataWarning,
            stacklevel=2,
        )
    if not ok.any():
        raise SettingsError(f"predict: no track in {tr.name or 'the data'} has more than {observe} points")
    kept = [tk for tk, keep in zip(tracks, ok, strict=True) if keep]
    out_t, out_xy = predict_tracks(trained, kept, n_steps=n_steps, chunk=chunk)
    x = out_xy[:, None, :, 0].astype(np.float32)
    y = out_xy[:, None, :, 1].astype(np.float32)
    alive = np.ones(x.shape, bool)
    attrs = {
        "dt": float(dt),
        "horizon": float(horizon),
        "observe": int(observe),
        "weights": trained.path,
        "hidden_size": s.hidden_size,
    }
    return Predictions.from_arrays(tr.person_ids[ok], out_t, x, y, alive, "lstm", attrs)
