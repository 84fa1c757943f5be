"""CLiFF-LHMP / CVM batches: the batch size is a parameter, the attributes record the protocol, empty starts."""

from __future__ import annotations

import math
import warnings

import jax
import numpy as np
import pandas as pd
import pytest

from bayes_cliff.data.trajectories import Trajectories
from bayes_cliff.errors import DataWarning
from bayes_cliff.maps.cliffmap import CliffMap
from bayes_cliff.prediction.cliff import BATCH_PEOPLE, cliff_attrs
from bayes_cliff.prediction.methods import predict
from bayes_cliff.prediction.settings import MODES, PredictSettings

KW = dict(dt=1.0, horizon=7.0, samples=4, observe=3, beta=1.0, radius=1.0)


@pytest.fixture(scope="module")
def scene():
    xs, ys = np.meshgrid(np.arange(0.0, 31.0), np.arange(-3.0, 4.0), indexing="ij")
    rows = [dict(x=x, y=y, theta=0.0, rho=1.2, c_tt=0.05, c_tr=0.0, c_rt=0.0, c_rr=0.01, weight=1.0,
                 motion_ratio=1.0, observation_ratio=0.5) for x, y in zip(xs.ravel(), ys.ravel(), strict=True)]
    t = np.arange(20.0)
    tracks = pd.concat([pd.DataFrame({"person_id": p, "t": t, "x": 1.0 + t, "y": y0, "speed": 1.0, "heading": 0.0})
                        for p, y0 in ((1, 0.0), (2, 1.0), (3, 50.0))])
    return CliffMap.from_table(pd.DataFrame(rows)), Trajectories(tracks, "scene")


def test_batch_size_is_a_parameter(scene):
    cmap, tr = scene
    assert BATCH_PEOPLE == 4096
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DataWarning)
        one = predict(None, tr, method="cvm", **KW)
        split = predict(None, tr, method="cvm", batch_people=2, **KW)  # two batches, the last padded
        a = predict(cmap, tr, key=jax.random.key(0), **KW)
        b = predict(cmap, tr, key=jax.random.key(0), batch_people=3, **KW)  # one batch either way
    np.testing.assert_array_equal(one.ds["x"].values, split.ds["x"].values)  # CVM is deterministic
    np.testing.assert_array_equal(a.ds["x"].values, b.ds["x"].values)


def test_attributes_and_people_outside_the_map(scene):
    cmap, tr = scene
    with pytest.warns(DataWarning, match="1 of 3 people start where the map has no location"):
        pred = predict(cmap, tr, key=jax.random.key(0), **KW)
    a = pred.ds.attrs
    assert (a["samples"], a["radius"], a["radius_sq"], a["n_outside_map"], a["map_draws"]) == (4, 1.0, 1.0, 1, 0)
    assert not pred.ds["alive"].values[2].any() and pred.ds["alive"].values[:2, :, 0].all()
    attrs, radius_sq = cliff_attrs(cmap, PredictSettings(radius=None), MODES["reference"])
    assert attrs["radius"] == cmap.resolution and radius_sq == cmap.resolution  # reference: r_s compared with d²
    _, radius_sq = cliff_attrs(cmap, PredictSettings(radius=0.5), MODES["default"])
    assert math.isclose(radius_sq, 0.25)


@pytest.mark.parametrize("mode", ["default", "reference"])
def test_zero_speed_over_the_observation_window_is_counted_and_never_nan(scene, mode):
    # person 1 stands still for the 3 observed points (speed 0, same position), then walks: not standing by the
    # filter (7 m from the point 10 samples later), so it is predicted from a start speed of exactly 0
    cmap, _ = scene
    t = np.arange(20.0)
    x = np.r_[np.full(3, 1.0), 1.0 + np.arange(1.0, 18.0)]
    still = pd.DataFrame({"person_id": 1, "t": t, "x": x, "y": 0.0, "speed": np.r_[np.zeros(3), np.ones(17)],
                          "heading": 0.0})
    walks = pd.DataFrame({"person_id": 2, "t": t, "x": 1.0 + t, "y": 1.0, "speed": 1.0, "heading": 0.0})
    tr = Trajectories(pd.concat([still, walks]), "zero-speed")
    pred = predict(cmap, tr, mode=mode, key=jax.random.key(0), **KW)
    assert pred.ds.attrs["n_zero_speed"] == 1 and pred.ds.attrs["n_outside_map"] == 0
    x0 = pred.ds["x"].sel(person=1).values
    assert np.isfinite(x0).all() and np.isfinite(pred.ds["y"].values).all()
    assert pred.ds["alive"].sel(person=1).values.all()
    moved = x0[:, -1] - x0[:, 0]
    if mode == "reference":
        np.testing.assert_array_equal(moved, 0.0)  # the observed speed 0 is kept: the prediction stands
    else:
        assert (moved >= 0).all() and moved.mean() > 0  # pulled toward the map's 1.2 m/s along +x
