"""Data-efficiency stage: the LSTM claim rows by hand, and LSTMs trained together land in the cache as if alone."""

from __future__ import annotations

import dataclasses
from types import SimpleNamespace

import equinox as eqx
import jax
import numpy as np
import pandas as pd
import pytest

from analysis import common, data_efficiency
from analysis.runner import Cache
from tests.prediction.lstm.conftest import SMALL, straight_tracks


def _summary(lstm_ade, lstm_fde, cliff_ade=(5.0, 5.0, 5.0, 5.0)):
    ns = [100, 400, 600, 1000]
    rows = [{"n_train": n, "method": m, "ade_mean": a, "fde_mean": f, "ade_mean_std": 0.1, "repetitions": 5}
            for m, ades, fdes in (("lstm", lstm_ade, lstm_fde), ("cliff", cliff_ade, cliff_ade))
            for n, a, f in zip(ns, ades, fdes, strict=True)]
    return pd.DataFrame(rows)


def test_lstm_claims_by_hand():
    # ADE 13.5 at 100 vs 10 at 1000: +35 %; FDE 25.4 vs 20: +27 %; within 5 % of the lowest (10.0): first at 600
    s = _summary((13.5, 11.0, 10.4, 10.0), (25.4, 22.0, 21.0, 20.0))
    grow, near = data_efficiency.lstm_claims(s, 60.0, "paper protocol")
    assert grow["this_run"] == "ADE +35.0%, FDE +27.0%" and grow["holds"]
    assert near["this_run"] == "N = 600 (lowest ADE at N = 1000)" and near["holds"]
    flat = _summary((10.2, 10.1, 10.0, 10.3), (20.0, 20.0, 20.0, 20.0))  # a converged LSTM that does not degrade
    grow, near = data_efficiency.lstm_claims(flat, 60.0, "complete protocol")
    assert grow["this_run"] == "ADE -1.0%, FDE +0.0%" and not grow["holds"]
    assert near["this_run"].startswith("N = 100 ") and not near["holds"]
    assert len(data_efficiency.lstm_claims(flat, 60.0, "x", growth_row=False)) == 1


QUICK = dataclasses.replace(SMALL, max_steps=60, eval_every=20)


@pytest.fixture()
def ctx(tmp_path, monkeypatch):
    monkeypatch.setattr(common, "training_set", lambda ctx, n, r: straight_tracks(n=n, seed=r))
    settings = SimpleNamespace(seed=0, min_duration=0.0, lstm_settings=lambda: QUICK)
    return SimpleNamespace(settings=settings, cache=Cache(tmp_path), progress=False,
                           data=SimpleNamespace(train_fp="straight"))


def test_lstms_trained_together_are_cached_as_the_single_training_would_be(ctx):
    jobs = [(30, 0), (50, 0), (30, 1)]
    data_efficiency.train_lstms(ctx, jobs[:2], batch=2)  # two together
    data_efficiency.train_lstms(ctx, jobs, batch=2)  # only the missing one is trained
    assert ctx.cache.stats["-"] == [0, 3, 0.0]  # three models computed (and stored), none twice
    batched = [common.train_lstm(ctx, n, r) for n, r in jobs]
    assert ctx.cache.stats["-"][:2] == [3, 3]  # then all three are cache hits under train_lstm's names
    alone = common.train_lstm(SimpleNamespace(**{**vars(ctx), "cache": Cache(None)}), 50, 0)
    assert batched[1].info["best_step"] == alone.info["best_step"]
    for x, y in zip(jax.tree.leaves(eqx.filter(batched[1].model, eqx.is_array)),
                    jax.tree.leaves(eqx.filter(alone.model, eqx.is_array)), strict=True):
        np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=1e-4, atol=1e-5)


@pytest.mark.slow
def test_lstms_trained_in_worker_processes_equal_the_in_process_training(tmp_path):
    from analysis.runner import PaperSettings, make_context

    s = PaperSettings.quick(seed=0)
    ctx = make_context(s, tmp_path / "run", progress=False)
    jobs = [(100, 0), (100, 1)]
    data_efficiency.train_lstms(ctx, jobs, batch=1, workers=2)  # two spawned processes, one model each
    assert ctx.cache.stats["-"] == [0, 2, 0.0]
    assert all(ctx.cache.has(f"lstm-N{n}-r{r}", common.lstm_settings_dict(ctx, n, r), kind="lstm") for n, r in jobs)
    cached = common.train_lstm(ctx, 100, 1)
    assert ctx.cache.stats["-"][:2] == [1, 2]  # found, not retrained
    alone = common.train_lstm(make_context(s, tmp_path / "none", use_cache=False, progress=False), 100, 1)
    assert cached.info["best_step"] == alone.info["best_step"]
    for x, y in zip(jax.tree.leaves(eqx.filter(cached.model, eqx.is_array)),
                    jax.tree.leaves(eqx.filter(alone.model, eqx.is_array)), strict=True):
        np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=1e-5, atol=1e-6)
