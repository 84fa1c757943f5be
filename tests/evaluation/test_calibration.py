"""Calibration numerics: levels of the truth, coverage, calibration error, predictive density of velocities."""

from __future__ import annotations

import math

import jax
import numpy as np
import pandas as pd
import pytest

from bayes_cliff.data.trajectories import Trajectories
from bayes_cliff.evaluation import calibration as cal
from bayes_cliff.maps.cliffmap import CliffMap
from bayes_cliff.prediction.predictions import Predictions


def test_coverage_and_calibration_error_by_hand():
    u = np.array([0.05, 0.15, 0.25, 0.35, 0.45, 0.55, 0.65, 0.75, 0.85, 0.95])  # uniform: one per decile
    cov = cal.coverage(u)
    np.testing.assert_allclose(cov, cal.LEVELS)
    assert cal.calibration_error(cov) == pytest.approx(0.0, abs=1e-12)
    narrow = cal.coverage(np.full(10, 0.99))  # truth always in the tail: nothing covered below 99%
    np.testing.assert_array_equal(narrow, np.zeros(9))
    assert cal.calibration_error(narrow) == pytest.approx(np.mean(cal.LEVELS))  # = 0.5
    assert np.isnan(cal.coverage([])).all()
    assert cal.calibration_error([0.1, np.nan], [0.2, 0.5]) == pytest.approx(0.1)  # NaN levels are skipped


def test_reference_levels_count_strictly_higher_densities():
    ref = np.array([[4.0, 0.0], [1.0, 0.0], [3.0, 0.0], [2.0, 0.0]])  # column 0: densities 1..4 in some order
    u = cal.reference_levels([2.5, 0.0, 5.0, 2.0, -1.0], ref, [0, 0, 0, 0, 1])
    np.testing.assert_allclose(u, [0.5, 1.0, 0.0, 0.5, 1.0])


def test_sample_levels_by_hand():
    corners = np.array([[[1.0, 1.0], [-1.0, 1.0], [1.0, -1.0], [-1.0, -1.0]]] * 2)  # two people, same cloud
    q = np.ones((2, 4), bool)
    hdr_u, radius_u = cal.sample_levels(corners, q, np.array([[0.0, 0.0], [10.0, 10.0]]))
    np.testing.assert_allclose(radius_u, [0.0, 1.0])  # centre: no sample closer to the mean; far: all are
    np.testing.assert_allclose(hdr_u, [0.0, 1.0])  # the centre is denser than every corner, (10, 10) is not
    q[1, 3] = False  # a masked sample does not count: 3 samples, mean (1/3, 1/3); (0, 0) is nearer than all
    _, radius_u = cal.sample_levels(corners, q, np.array([[0.0, 0.0], [0.0, 0.0]]))
    assert radius_u[1] == 0.0


@pytest.mark.parametrize("scale", [1.0, 0.3])
def test_gaussian_clouds_are_calibrated_only_when_as_wide_as_the_truth(scale):
    rng = np.random.default_rng(0)
    p, s = 1500, 40
    pts = scale * rng.normal(size=(p, s, 2))
    truth = rng.normal(size=(p, 2))
    hdr_u, radius_u = cal.sample_levels(pts, np.ones((p, s), bool), truth, floor=1e-3)
    for u in (hdr_u, radius_u):
        cov = cal.coverage(u)
        if scale == 1.0:  # calibrated: coverage = level within Monte Carlo error (n = 1500, S = 40) and, for the
            # HDR, the KDE's smoothing of 40 samples (it widens the cloud a little: +0.06 at the 10% level)
            np.testing.assert_allclose(cov, cal.LEVELS, atol=0.07)
            assert cal.calibration_error(cov) < 0.03
        else:  # too narrow: the truth is mostly outside the cloud's central regions
            assert cov[cal.LEVELS == 0.5][0] < 0.15 and cal.calibration_error(cov) > 0.2


def test_coverage_levels_of_predictions_use_the_interpolated_truth():
    t = np.arange(4.0)
    tracks = Trajectories(pd.DataFrame({"person_id": 1, "t": t, "x": t, "y": 0.0, "speed": 1.0, "heading": 0.0}))
    offsets = np.array([[0.5, 0.5], [-0.5, 0.5], [0.5, -0.5], [-0.5, -0.5], [0.0, 0.0]])  # around the truth
    x = t[None, None, :] + offsets[:, 0, None]  # (1, 5, 4)
    y = np.broadcast_to(offsets[:, 1, None], (5, 4))[None].copy()
    pred = Predictions.from_arrays(np.array([1]), t[None], x, y, np.ones((1, 5, 4), bool), "cliff", {"dt": 1.0})
    levels = cal.coverage_levels(pred, tracks)
    assert levels["step"].tolist() == [1, 2, 3] and (levels["n_samples"] == 5).all()
    np.testing.assert_allclose(levels["radius_u"], 0.0)  # the truth is the cloud's mean
    assert list(levels.columns) == ["person", "step", "horizon_s", "n_samples", "hdr_u", "radius_u"]
    assert cal.coverage_levels(pred, tracks, min_samples=6).empty


@pytest.fixture(scope="module")
def one_cell_map():
    """Two locations 10 m apart, one component each: θ ~ N(1.0, 0.1²) rad, ρ ~ N(1.2, 0.2²) m/s."""
    rows = [dict(x=x, y=0.0, theta=1.0, rho=1.2, c_tt=0.01, c_tr=0.0, c_rt=0.0, c_rr=0.04, weight=1.0,
                 motion_ratio=1.0, observation_ratio=0.5) for x in (0.0, 10.0)]
    return CliffMap.from_table(pd.DataFrame(rows))


def test_nearest_cell_and_predictive_density_by_hand(one_cell_map):
    cell = cal.nearest_cell(one_cell_map, np.array([0.2, 9.5, 5.0]), np.array([0.0, 0.3, 0.0]), radius=1.0)
    np.testing.assert_array_equal(cell, [0, 1, -1])
    lp = cal.predictive_logpdf(one_cell_map, np.array([0, 1]), np.array([[1.0, 1.2], [1.1, 1.2]]), chunk=4)
    # at the mean: -log(2π sqrt(det Σ)), det Σ = 0.01 · 0.04 (the 2π windings add e^-1974: nothing)
    peak = -math.log(2 * math.pi * math.sqrt(0.01 * 0.04))
    np.testing.assert_allclose(lp, [peak, peak - 0.5], rtol=1e-5)  # one sd off in θ: -½


def test_velocities_drawn_from_the_map_are_calibrated_under_it(one_cell_map):
    cells = np.array([0, 1])
    held_out = cal.predictive_samples(one_cell_map, cells, 1000, jax.random.key(1))  # (1000, 2, 2)
    assert held_out.shape == (1000, 2, 2)
    np.testing.assert_allclose(held_out[..., 1].std(), 0.2, rtol=0.1)
    cell = np.repeat(cells[None], 1000, 0).ravel()
    logp, u = cal.velocity_levels(one_cell_map, cell, held_out.reshape(-1, 2), jax.random.key(2), n_ref=256)
    assert logp.shape == u.shape == (2000,)
    assert cal.calibration_error(cal.coverage(u)) < 0.04
    wide = held_out.reshape(-1, 2).copy()
    wide[:, 0] = 1.0 + 3.0 * (wide[:, 0] - 1.0)  # headings three times as spread as the map says
    _, u_wide = cal.velocity_levels(one_cell_map, cell, wide, jax.random.key(2), n_ref=256)
    assert cal.coverage(u_wide)[cal.LEVELS == 0.5][0] < 0.3
