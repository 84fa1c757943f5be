"""evaluate(): interpolated truth, ADE/FDE per horizon, best-of-k, masks, track end, rounding, NLL/energy."""

from __future__ import annotations

import math

import numpy as np
import pandas as pd
import pytest

from bayes_cliff.data.trajectories import Trajectories
from bayes_cliff.evaluation.metrics import COLUMNS, default_horizons, evaluate, round_like_python
from bayes_cliff.prediction.predictions import Predictions


def track(pid, t, x, y):
    t = np.asarray(t, float)
    return pd.DataFrame({"person_id": pid, "t": t, "x": np.asarray(x, float), "y": np.asarray(y, float),
                         "speed": 1.0, "heading": 0.0})


@pytest.fixture(scope="module")
def walkers():
    # person 1 walks along +x at 1 m/s, sampled every 2 s from t = 0 to 10 (so t = 1, 3, ... are interpolated);
    # person 2 walks along +y at 0.5 m/s from t = 0 to 3 (its track ends early)
    t1 = np.arange(0, 11, 2.0)
    t2 = np.arange(0, 3.5, 0.5)
    return Trajectories(pd.concat([track(1, t1, t1, 0 * t1), track(2, t2, 0 * t2, 0.5 * t2)]))


def make_pred(t0, x, y, alive, dt=1.0, mode="default", ids=(1, 2), **attrs):
    x = np.asarray(x, float)
    p, _, n = x.shape
    t = np.asarray(t0, float)[:, None] + dt * np.arange(n)[None, :]
    return Predictions.from_arrays(np.asarray(ids), t, x, np.asarray(y, float), np.asarray(alive, bool), "cliff",
                                   {"dt": dt, "mode": mode, **attrs})


def test_ade_fde_against_hand_worked_errors(walkers):
    # both start at t = 1 (point O); 5 steps of 1 s; sample 0 exact, sample 1 off by 0.1 m per step in y,
    # sample 2 off by a constant 1 m in y
    n = 5
    k = np.arange(n)
    truth1 = 1.0 + k  # person 1 at x = t
    x1 = np.stack([truth1, truth1, truth1])
    y1 = np.stack([0 * k, 0.1 * k, 1.0 + 0 * k])
    truth2 = 0.5 * (1.0 + k)  # person 2 at y = t / 2, track ends at t = 3 (steps 0, 1, 2 reach it)
    x2 = np.zeros((3, n))
    y2 = np.stack([truth2, truth2 + 0.2, truth2 - 0.2])
    pred = make_pred([1.0, 1.0], [x1, x2], [y1, y2], np.ones((2, 3, n)))
    m = evaluate(pred, walkers, horizons=[1, 2, 4], ks=(2, 3)).set_index("horizon_s")
    # person 1 at horizon 2 s: errors sample0 [0, 0], sample1 [0.1, 0.2], sample2 [1, 1]
    p1_ade2, p1_fde2 = (0 + 0.15 + 1) / 3, (0 + 0.2 + 1) / 3
    # person 2 at horizon 2 s: errors 0.2 every step for samples 1 and 2
    p2_ade2 = p2_fde2 = (0 + 0.2 + 0.2) / 3
    assert m.loc[2.0, "n_people"] == 2
    assert math.isclose(m.loc[2.0, "ade_mean"], (p1_ade2 + p2_ade2) / 2, rel_tol=1e-6)
    assert math.isclose(m.loc[2.0, "fde_mean"], (p1_fde2 + p2_fde2) / 2, rel_tol=1e-6)
    assert m.loc[2.0, "ade_min2"] == 0.0 and m.loc[2.0, "fde_min3"] == 0.0
    # horizon 4 s (t = 5) is past person 2's track end (t = 3): only person 1 counts
    assert m.loc[4.0, "n_people"] == 1
    assert math.isclose(m.loc[4.0, "ade_mean"], (0 + 0.25 + 1) / 3, rel_tol=1e-6)
    assert math.isclose(m.loc[4.0, "fde_mean"], (0 + 0.4 + 1) / 3, rel_tol=1e-6)
    cols = evaluate(pred, walkers, horizons=[1], ks=(2, 3)).columns
    assert list(cols[:10]) == ["method", "horizon_s", "n_people", "ade_mean", "fde_mean",
                                                   "ade_min2", "fde_min2", "ade_min3", "fde_min3", "alive_share"]


def test_interpolated_truth_and_alive_masks(walkers):
    # person 1 only; predicted exactly on the track at odd times (truth interpolated between samples 2 s apart)
    n = 4
    k = np.arange(n)
    x = np.stack([1.0 + k, 1.0 + k + 0.5])[None]  # sample 1 is 0.5 m ahead
    alive = np.ones((1, 2, n), bool)
    alive[0, 1, 2:] = False  # sample 1 ended (left the map) at step 2
    pred = make_pred([1.0], x, np.zeros_like(x), alive, ids=(1,))
    m = evaluate(pred, walkers, horizons=[1, 2, 3], ks=(5, 20)).set_index("horizon_s")
    assert m.loc[1.0, "ade_mean"] == pytest.approx((0 + 0.5) / 2)
    assert m.loc[2.0, "ade_mean"] == 0.0  # only sample 0 has two errors
    assert m.loc[2.0, "n_rollouts"] == 1.0 and m.loc[1.0, "n_rollouts"] == 2.0
    assert m.loc[1.0, "alive_share"] == 1.0 and m.loc[2.0, "alive_share"] == 0.5


def test_best_of_k_uses_the_first_k_samples(walkers):
    n, s = 3, 8
    k = np.arange(n)
    off = np.arange(s, 0, -1) * 0.1  # sample j off by (8 - j) / 10 m: the best is the last sample
    x = (1.0 + k)[None, None, :] + off[None, :, None]
    pred = make_pred([1.0], x, np.zeros_like(x), np.ones((1, s, n)), ids=(1,))
    m = evaluate(pred, walkers, horizons=[2], ks=(5, 20)).iloc[0]
    assert m["fde_min5"] == pytest.approx(0.4) and m["fde_min20"] == pytest.approx(0.1)
    assert m["ade_mean"] == pytest.approx(off.mean())


def test_reference_rounding_and_first_state_not_scored(walkers):
    n = 3
    x = np.array([[[1.0 + 7.0, 2.0 + 0.12345, 3.0 + 0.0004]]])  # step 0 far off: not scored
    pred = make_pred([1.0], x, np.zeros_like(x), np.ones((1, 1, n)), ids=(1,), mode="reference")
    ref = evaluate(pred, walkers, horizons=[1, 2]).set_index("horizon_s")
    assert ref.loc[1.0, "ade_mean"] == 0.123
    # per-person values are numpy floats, rounded as numpy does (0.0615 -> 0.062); single errors as Python does
    assert ref.loc[2.0, "ade_mean"] == np.round(0.0615, 3) == 0.062
    assert round_like_python(np.array([0.0615, 0.1234]), 3).tolist() == [0.061, 0.123]
    assert round_like_python(np.array([2.675]), 2).tolist() == [2.67] and np.round(2.675, 2) == 2.68
    exact = evaluate(pred, walkers, horizons=[1, 2], mode="default").set_index("horizon_s")
    assert exact.loc[1.0, "ade_mean"] == pytest.approx(0.12345)


def test_probabilistic_scores(walkers):
    n = 2
    x = np.array([[[1.0, 2.3]]])  # one deterministic sample, 0.3 m off at step 1
    pred = make_pred([1.0], x, np.zeros_like(x), np.ones((1, 1, n)), ids=(1,))
    m = evaluate(pred, walkers, horizons=[1], bandwidth_floor=0.1).iloc[0]
    assert m["energy"] == pytest.approx(0.3)  # the energy score of a point forecast is its error
    assert np.isnan(m["nll"])  # one sample has no spread: no density, no NLL (documented in density.kde_nll)
    assert np.isnan(m["cover90"])
    # a wide, centred ensemble scores better than a sharp, wrong one
    rng = np.random.default_rng(0)
    spread = 1.0 + rng.normal(0, 0.3, (20, 2))  # step 1 around the truth x = 2 (shifted below)
    x = np.stack([np.full(20, 1.0), spread[:, 0] + 1.0], -1)[None]
    y = np.stack([np.zeros(20), spread[:, 1] - 1.0], -1)[None]
    wide = evaluate(make_pred([1.0], x, y, np.ones((1, 20, 2)), ids=(1,)), walkers, horizons=[1]).iloc[0]
    assert np.isfinite(wide["nll"]) and np.isfinite(wide["energy"]) and wide["energy"] < m["energy"]


def test_defaults_and_errors(walkers):
    assert default_horizons(0.4, 31) == [2.0, 4.0, 6.0, 8.0, 10.0, 12.0]
    assert default_horizons(1.0, 4) == [1.0, 2.0, 3.0]
    x = np.zeros((1, 1, 3))
    pred = make_pred([1.0], x, x, np.ones((1, 1, 3)), ids=(1,), report_horizons=[2.0])
    assert evaluate(pred, walkers)["horizon_s"].tolist() == [2.0]
    from bayes_cliff.errors import SettingsError

    with pytest.raises(SettingsError, match="multiple"):
        evaluate(pred, walkers, horizons=[1.5])
    with pytest.raises(SettingsError, match="not in"):
        evaluate(make_pred([1.0], x, x, np.ones((1, 1, 3)), ids=(99,)), walkers)
    assert set(COLUMNS) <= set(evaluate(pred, walkers).columns)
