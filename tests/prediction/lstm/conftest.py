"""Shared fixtures of the LSTM tests: one small setting (one compilation of the train step), straight tracks."""

from __future__ import annotations

import equinox as eqx
import jax
import numpy as np
import pandas as pd
import pytest

from bayes_cliff.data.trajectories import Trajectories
from bayes_cliff.prediction import lstm

SMALL = lstm.LSTMSettings(
    observe=3, dt=1.0, horizon=8.0, hidden_size=16, learning_rate=0.01, batch_size=32, max_steps=1000,
    eval_every=50, patience=100,
)  # fmt: skip


def straight_tracks(n: int = 128, points: int = 12, seed: int = 0, jitter: float = 0.0) -> Trajectories:
    """Constant-velocity tracks at 1 Hz with headings spread over the circle and speeds 0.6..1.6 m/s."""
    rng = np.random.default_rng(seed)
    rows = []
    for p in range(n):
        v, h = rng.uniform(0.6, 1.6), -np.pi + 2 * np.pi * (p + 0.5) / n
        x0, y0 = rng.uniform(-20, 20, 2)
        tau = np.arange(points, dtype=float) + jitter * rng.uniform(-1, 1, points)
        rows.append(
            pd.DataFrame(
                {"person_id": p + 1, "t": 1000.0 + tau, "x": x0 + v * np.cos(h) * tau, "y": y0 + v * np.sin(h) * tau,
                 "speed": v, "heading": h}
            )
        )  # fmt: skip
    return Trajectories(pd.concat(rows, ignore_index=True), "straight")


@pytest.fixture(scope="package")
def tracks() -> Trajectories:
    return straight_tracks()


@pytest.fixture(scope="package")
def trained(tracks) -> lstm.TrainedLSTM:
    return lstm.train(tracks, SMALL, key=jax.random.key(0), progress=False)


@pytest.fixture(scope="package")
def saved(trained, tmp_path_factory):
    path = tmp_path_factory.mktemp("lstm") / "w.npz"
    lstm.save(trained, path)
    return path


def _leaves(model):
    return [np.asarray(a) for a in jax.tree.leaves(eqx.filter(model, eqx.is_array))]
