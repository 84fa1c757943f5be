"""LSTM windows: interpolation on the dt grid, complete windows, resampling to the prediction rate."""

from __future__ import annotations

import numpy as np
import pytest

from bayes_cliff.data.trajectories import Trajectories
from bayes_cliff.prediction import lstm
from tests.prediction.lstm.conftest import SMALL, straight_tracks


def test_windows_interpolate_on_the_dt_grid():
    tr = straight_tracks(n=2, points=14, jitter=0.2)
    (t, xy), _ = lstm.tracks_of(tr)
    v = (xy[1] - xy[0]) / (t[1] - t[0])
    inputs, targets, groups = lstm.windows([(t, xy)], observe=3, n_steps=8, dt=1.0)
    assert inputs.shape[1:] == (3, 2) and targets.shape[1:] == (8, 2) and (groups == 0).all()
    np.testing.assert_allclose(targets[0], np.arange(1, 9)[:, None] * v, atol=1e-4)
    np.testing.assert_allclose(inputs[1:], np.broadcast_to(v, inputs[1:].shape), atol=1e-4)  # first may clamp
    assert lstm.is_complete(t, observe=3, n_steps=8, dt=1.0) and not lstm.is_complete(t, observe=3, n_steps=11, dt=1.0)


def test_data_at_another_rate_is_resampled_to_dt(trained):
    f = straight_tracks(n=4, points=23).frame
    fast = Trajectories(f.assign(t=1000.0 + (f["t"] - 1000.0) / 2), "2 Hz")  # 2 Hz, 11 s per track
    with pytest.warns(UserWarning, match="resampled 4 tracks from 2 Hz"):
        assert len(lstm.training_candidates(fast, SMALL)) == 4
    with pytest.warns(UserWarning, match="resampled"):
        pred = lstm.predict(trained, fast, observe=3, horizon=8.0, dt=1.0)
    np.testing.assert_allclose(pred.ds["t"].values[:, 0], 1003.0)  # point 3 of the 1 Hz track
