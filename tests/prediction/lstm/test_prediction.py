"""LSTM predictions: layout, step 0 at point observe, shorter horizons are prefixes, tiny tracks dropped."""

from __future__ import annotations

import numpy as np
import pytest

from bayes_cliff.data.trajectories import Trajectories
from bayes_cliff.prediction import lstm
from tests.prediction.lstm.conftest import straight_tracks


def test_predictions_layout(trained, tracks):
    pred = lstm.predict(trained, tracks, observe=3, horizon=8.0, dt=1.0)
    ds = pred.ds
    assert dict(ds.sizes) == {"person": len(tracks), "sample": 1, "step": 9} and pred.method == "lstm"
    values, _ = tracks.padded(columns=("t", "x", "y"))
    np.testing.assert_allclose(ds["t"].values, values[:, 3:4, 0] + np.arange(9.0))  # step 0 = point `observe`
    np.testing.assert_allclose(ds["x"].values[:, 0, 0], values[:, 3, 1], rtol=1e-6)
    assert ds["alive"].values.all() and np.isfinite(ds["x"].values).all()
    short = lstm.predict(trained, tracks, observe=3, horizon=4.0, dt=1.0)  # a shorter horizon is a prefix
    np.testing.assert_allclose(short.ds["x"].values, ds["x"].values[..., :5], rtol=1e-6)


def test_short_tracks_are_predicted_to_the_full_horizon_and_tiny_ones_dropped(trained):
    f = straight_tracks(n=3, points=6).frame
    tr = Trajectories(f[(f["person_id"] < 3) | (f["t"] < 1003.0)], "mixed")  # person 3 has only 3 points
    with pytest.warns(UserWarning, match="dropped 1 track"):
        pred = lstm.predict(trained, tr, observe=3, horizon=8.0, dt=1.0)
    assert list(pred.ds["person"].values) == [1, 2] and pred.n_steps == 9
