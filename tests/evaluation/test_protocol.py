"""The complete protocol: stopped rollouts held, every sample and person counted, radius coverage, same people."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from bayes_cliff.data.trajectories import Trajectories
from bayes_cliff.errors import SettingsError
from bayes_cliff.evaluation import common_people, restrict
from bayes_cliff.evaluation.calibration import radius_cover
from bayes_cliff.evaluation.metrics import evaluate, hold_last
from bayes_cliff.prediction.predictions import Predictions


@pytest.fixture(scope="module")
def walker():
    # person 1 walks along +x at 1 m/s from t = 0 to 10; person 2 likewise but its track ends at t = 3
    t = np.arange(0, 11, 1.0)
    rows = [pd.DataFrame({"person_id": 1, "t": t, "x": t, "y": 0.0, "speed": 1.0, "heading": 0.0}),
            pd.DataFrame({"person_id": 2, "t": t[:4], "x": t[:4], "y": 5.0, "speed": 1.0, "heading": 0.0})]
    return Trajectories(pd.concat(rows))


def pred_of(x, y, alive, ids=(1,), t0=1.0, dt=1.0):
    x = np.asarray(x, float)
    p, _, n = x.shape
    t = np.full(p, t0)[:, None] + dt * np.arange(n)[None, :]
    return Predictions.from_arrays(np.asarray(ids), t, x, np.asarray(y, float), np.asarray(alive, bool), "cliff",
                                   {"dt": dt, "mode": "default"})


def test_hold_last_by_hand():
    x = np.array([[[0.0, 1.0, 2.0, 9.0, 9.0]]])
    alive = np.array([[[True, True, True, False, True]]])  # stopped at step 3: steps 3 and 4 hold step 2
    hx, _ = hold_last(x, x, alive)
    assert hx[0, 0].tolist() == [0.0, 1.0, 2.0, 2.0, 2.0]
    never = hold_last(x, x, np.zeros_like(alive))[0]
    assert never[0, 0].tolist() == [0.0] * 5


def test_stopped_rollout_is_held_and_still_counted(walker):
    # truth of person 1 from t = 1: x = 1, 2, 3, 4, 5. Sample 0 exact; sample 1 exact but stopped after step 1
    # (its stored positions past it are garbage the protocol must not read): held at x = 2
    n = 5
    k = np.arange(n)
    x = np.stack([1.0 + k, np.array([1.0, 2.0, 99.0, 99.0, 99.0])])[None]
    alive = np.ones((1, 2, n), bool)
    alive[0, 1, 2:] = False
    pred = pred_of(x, np.zeros_like(x), alive)
    c = evaluate(pred, walker, horizons=[1, 4], protocol="complete").set_index("horizon_s")
    # sample 1 errors at steps 1..4: 0, 1, 2, 3 -> ADE 1.5, FDE 3; sample 0 zero
    assert c.loc[4.0, "ade_mean"] == pytest.approx(1.5 / 2) and c.loc[4.0, "fde_mean"] == pytest.approx(1.5)
    assert c.loc[4.0, "n_rollouts"] == 2 and c.loc[4.0, "alive_share"] == 0.5
    assert c.loc[4.0, "ade_min20"] == 0.0 and c.attrs["protocol"] == "complete"
    paper = evaluate(pred, walker, horizons=[4])  # the paper: only sample 0 counts at 4 s
    assert paper.attrs["protocol"] == "paper"
    p = paper.iloc[0]
    assert p["ade_mean"] == 0.0 and p["n_rollouts"] == 1


def test_complete_counts_people_whose_track_reaches_the_horizon(walker):
    n = 4
    x = np.stack([np.stack([1.0 + np.arange(n)] * 2)] * 2)
    y = np.zeros_like(x)
    y[1] = 5.0
    alive = np.ones((2, 2, n), bool)
    alive[1] = False  # person 2 starts off the map: empty, never counted, counted in n_empty
    c = evaluate(pred_of(x, y, alive, ids=(1, 2)), walker, horizons=[1, 3], protocol="complete")
    assert c["n_people"].tolist() == [1, 1] and c["n_empty"].tolist() == [1, 1]
    alive[1] = True  # now person 2 counts at 1 s (track to t = 3 >= 2) but not at 3 s (t = 4 > 3)
    c = evaluate(pred_of(x, y, alive, ids=(1, 2)), walker, horizons=[1, 2, 3], protocol="complete")
    assert c["n_people"].tolist() == [2, 2, 1] and c["n_empty"].tolist() == [0, 0, 0]


def test_radius_coverage_of_a_hand_built_cloud():
    # 10 samples on the x axis at distances 1..10 from the centroid (symmetric: +-1, ..., +-5 twice)
    d = np.array([1, 2, 3, 4, 5], float)
    xs = np.r_[d, -d]
    pts = np.stack([xs, np.zeros(10)], -1)[None]
    q = np.ones((1, 10), bool)
    # distances 1,1,2,2,...,5,5: 90 % quantile (linear) = 5, 50 % = 3
    assert radius_cover(pts, q, np.array([[0.0, 4.9]]), 0.9)[0] == 1.0
    assert radius_cover(pts, q, np.array([[0.0, 5.1]]), 0.9)[0] == 0.0
    assert radius_cover(pts, q, np.array([[3.0, 0.0]]), 0.5)[0] == 1.0  # on the circle counts as inside
    assert radius_cover(pts, q, np.array([[3.1, 0.0]]), 0.5)[0] == 0.0
    assert np.isnan(radius_cover(pts[:, :1], q[:, :1], np.array([[0.0, 0.0]]), 0.9)[0])


def test_cover_columns_in_the_table(walker):
    rng = np.random.default_rng(0)
    n, s = 3, 200
    x = (1.0 + np.arange(n))[None, None, :] + rng.normal(0, 1.0, (1, s, n))
    y = rng.normal(0, 1.0, (1, s, n))
    c = evaluate(pred_of(x, y, np.ones((1, s, n), bool)), walker, horizons=[2], protocol="complete").iloc[0]
    assert c["cover90"] in (0.0, 1.0) and c["cover50"] in (0.0, 1.0)
    assert c["cover90"] >= c["cover50"]
    with pytest.raises(SettingsError, match="protocol"):
        evaluate(pred_of(x, y, np.ones((1, s, n), bool)), walker, protocol="nope")


def test_common_people_and_restrict(walker):
    n = 4
    x = np.zeros((2, 2, n))
    a1 = np.ones((2, 2, n), bool)
    a2 = a1.copy()
    a2[0] = False  # method 2 has an empty prediction for person 1
    p1, p2 = pred_of(x, x, a1, ids=(1, 2)), pred_of(x, x, a2, ids=(1, 2))
    assert common_people(p1, p2).tolist() == [2]
    assert common_people(p1).tolist() == [1, 2]
    assert common_people(p1, trajectories=walker, horizon=3.0).tolist() == [1]  # person 2's track ends at t = 3
    p1.ds.attrs["n_steps"] = [4, 3]
    r = restrict(p1, [2])
    assert r.n_people == 1 and r.ds["person"].values.tolist() == [2] and r.ds.attrs["n_steps"] == [3]
