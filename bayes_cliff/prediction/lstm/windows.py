"""Training and prediction windows of the LSTM: positions on the grid of the prediction rate, from tracks.

Positions are linearly interpolated from each track: the observed positions at ``t_a - (observe - j) dt``
(j = 0..observe, clamped at the track's first point) and the future at ``t_a + k dt`` (k = 1..horizon/dt), where
``a`` is the anchor point, the first point after the observed window. Tracks recorded at a rate other than
``1 / dt`` are first resampled to ``1 / dt`` (:func:`at_rate`).
"""

from __future__ import annotations

import warnings
from collections.abc import Sequence
from typing import TYPE_CHECKING

import numpy as np

from bayes_cliff.errors import DataWarning
from bayes_cliff.prediction.lstm.settings import LSTMSettings

if TYPE_CHECKING:  # pragma: no cover
    from bayes_cliff.data.trajectories import Trajectories

#: relative tolerance between a dataset's rate and 1 / dt below which no resampling is done
RATE_TOLERANCE = 0.05


def track_windows(
    t: np.ndarray, xy: np.ndarray, *, observe: int, n_steps: int, dt: float, anchors: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Windows of one track at the given anchor indices.

    ``t`` (T,) [s], ``xy`` (T, 2) [m]. Returns observed displacements (A, observe, 2) [m per dt] between positions
    interpolated at ``t_a - (observe - j) dt`` (j = 0..observe; clamped at the first point) and future positions
    relative to the anchor point (A, n_steps, 2) [m] interpolated at ``t_a + k dt`` (k = 1..n_steps; clamped
    at the last point).
    """
    ta = t[anchors][:, None]
    t_obs = ta + dt * np.arange(-observe, 1)[None, :]
    t_fut = ta + dt * np.arange(1, n_steps + 1)[None, :]

    def at(times):
        return np.stack([np.interp(times, t, xy[:, 0]), np.interp(times, t, xy[:, 1])], axis=-1)

    obs = at(t_obs)
    obs[:, -1] = xy[anchors]  # the anchor itself, exactly
    inputs = np.diff(obs, axis=1)
    targets = at(t_fut) - xy[anchors][:, None, :]
    return inputs, targets


def windows(
    tracks: Sequence[tuple[np.ndarray, np.ndarray]], *, observe: int, n_steps: int, dt: float, stride: int = 1
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """All training windows with a complete future from tracks ``[(t (T,) [s], xy (T, 2) [m]), ...]``.

    Anchors are ``observe + s`` for s = 0, stride, ... (a stride longer than every track keeps only the first
    window, the one prediction uses); a window is kept if ``t_a + n_steps dt`` is within the track (1 ms slack).
    Returns inputs (N, observe, 2), targets (N, n_steps, 2) float32 and the index of each window's track (N,).
    """
    ins, outs, group = [], [], []
    for p, (tp, xyp) in enumerate(tracks):
        n = tp.shape[0]
        if n <= observe:
            continue
        anchors = np.arange(observe, n, stride)
        anchors = anchors[tp[anchors] + n_steps * dt <= tp[-1] + 1e-3]
        if anchors.size == 0:
            continue
        i, o = track_windows(tp, xyp, observe=observe, n_steps=n_steps, dt=dt, anchors=anchors)
        ins.append(i)
        outs.append(o)
        group.append(np.full(anchors.size, p))
    if not ins:
        return np.zeros((0, observe, 2), np.float32), np.zeros((0, n_steps, 2), np.float32), np.zeros(0, int)
    return (
        np.concatenate(ins).astype(np.float32),
        np.concatenate(outs).astype(np.float32),
        np.concatenate(group),
    )


def is_complete(t: np.ndarray, *, observe: int, n_steps: int, dt: float) -> bool:
    """Whether a track with times ``t`` [s] has a complete window: ``t_last - t_observe >= n_steps dt`` (1 ms)."""
    return t.shape[0] > observe and t[-1] - t[observe] + 1e-3 >= n_steps * dt


def padded_to_tracks(t: np.ndarray, xy: np.ndarray, lengths: np.ndarray) -> list[tuple[np.ndarray, np.ndarray]]:
    """Padded arrays (P, T), (P, T, 2), (P,) -> ``[(t, xy), ...]`` without the padding."""
    return [(t[p, : int(n)], xy[p, : int(n)]) for p, n in enumerate(lengths)]


def at_rate(trajectories: Trajectories, dt: float) -> Trajectories:
    """Resample to 1/dt when the data's median rate differs from it by more than :data:`RATE_TOLERANCE`."""
    hz = float(trajectories.hz)
    if abs(hz * dt - 1.0) > RATE_TOLERANCE:
        warnings.warn(
            f"resampled {len(trajectories)} tracks from {hz:.3g} Hz to the prediction rate {1 / dt:.3g} Hz",
            DataWarning,
            stacklevel=3,
        )
        return trajectories.resample(1.0 / dt)
    return trajectories


def tracks_of(trajectories: Trajectories) -> list[tuple[np.ndarray, np.ndarray]]:
    """``[(t (T,) [s], xy (T, 2) [m]), ...]`` per person, in person_id order (views, no padding)."""
    if len(trajectories) == 0:
        return []
    f = trajectories.frame
    t = f["t"].to_numpy(np.float64)
    xy = f[["x", "y"]].to_numpy(np.float64)
    lengths = trajectories.lengths.to_numpy()
    starts = np.r_[0, np.cumsum(lengths)[:-1]]
    return [(t[a : a + n], xy[a : a + n]) for a, n in zip(starts, lengths, strict=True)]


def training_candidates(trajectories: Trajectories, settings: LSTMSettings) -> Trajectories:
    """The tracks the LSTM can train on: ``min_duration`` and at least one complete window (observe + horizon).

    ``--tracks N`` draws from exactly this set with ``Trajectories.subset(N, key)``.
    """
    settings.check()
    tr = at_rate(trajectories, settings.dt)
    n_steps, dt = settings.horizon_steps, settings.dt
    tr = tr.min_duration(max(settings.min_duration, n_steps * dt - 1e-3))  # necessary for a complete window
    if len(tr) == 0:
        return tr
    ok = np.array([is_complete(t, observe=settings.observe, n_steps=n_steps, dt=dt) for t, _ in tracks_of(tr)])
    return tr.select(tr.person_ids[ok])
