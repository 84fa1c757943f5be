"""The LSTM model: the lax.scan rollout equals the plain Python loop over time steps."""

from __future__ import annotations

import equinox as eqx
import numpy as np

from bayes_cliff.loops.lstm import rollout_loop
from bayes_cliff.prediction import lstm


def test_scan_rollout_matches_the_python_loop(trained):
    inputs = np.random.default_rng(3).normal(size=(lstm.PREDICT_CHUNK, 3, 2)).astype(np.float32)
    fast = lstm.rollout_jit(trained.model, trained.norm, inputs, 8)  # the compilation prediction uses
    slow = eqx.filter_jit(rollout_loop)(trained.model, trained.norm, inputs, 8)  # jit: eager is slow here
    np.testing.assert_allclose(np.asarray(fast), np.asarray(slow), rtol=1e-5, atol=1e-5)
