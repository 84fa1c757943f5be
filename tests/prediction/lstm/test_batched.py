"""Training several LSTMs at once (``train_many`` / ``fit_many``) gives each what training it alone gives."""

from __future__ import annotations

import dataclasses

import jax
import numpy as np
import pytest

from bayes_cliff.prediction import lstm
from tests.prediction.lstm.conftest import SMALL, _leaves, straight_tracks

#: short, with a patience that ends the two models at different checks (the first is frozen while the other runs)
QUICK = dataclasses.replace(SMALL, max_steps=400, eval_every=20, patience=3, lr_patience=1, min_improvement=0.05)


@pytest.fixture(scope="module")
def pair():
    sets = [straight_tracks(n=40, seed=1, jitter=0.3), straight_tracks(n=90, seed=2, jitter=0.1)]
    keys = [jax.random.key(3), jax.random.key(4)]
    together = lstm.train_many(sets, QUICK, keys=keys, progress=False)
    alone = [lstm.train(t, QUICK, key=k, progress=False) for t, k in zip(sets, keys, strict=True)]
    return together, alone


def test_each_model_of_a_batch_equals_its_training_alone(pair):
    together, alone = pair
    for a, b in zip(together, alone, strict=True):
        for key in ("steps", "best_step", "stop_reason", "lr_cuts", "train_windows", "val_windows", "tracks"):
            assert a.info[key] == b.info[key], key
        assert a.info["best_val_loss"] == pytest.approx(b.info["best_val_loss"], rel=1e-4)
        for x, y in zip(_leaves(a.model), _leaves(b.model), strict=True):
            np.testing.assert_allclose(x, y, rtol=1e-4, atol=1e-5)
        np.testing.assert_allclose([h[2] for h in a.info["history"]], [h[2] for h in b.info["history"]], rtol=1e-4)
    # the case is informative: different data sizes, and one model stopped (frozen) while the other went on
    assert together[0].info["train_windows"] != together[1].info["train_windows"]
    assert together[0].info["steps"] != together[1].info["steps"], [t.info["steps"] for t in together]


def test_fit_many_needs_one_key_per_data_set():
    with pytest.raises(ValueError, match="2 data sets and 1 keys"):
        lstm.fit_many([(None, None, None)] * 2, SMALL, keys=[jax.random.key(0)])
