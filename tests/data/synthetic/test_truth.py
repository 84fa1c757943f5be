"""The ground-truth CLiFF table: a valid table, derived from the routes only, and agreeing with the samples."""

from __future__ import annotations

import warnings

import numpy as np
import pandas as pd
import pytest

from bayes_cliff.data import synthetic as sy
from bayes_cliff.data.synthetic import truth as tr


def _wrap(a):
    return (np.asarray(a) + np.pi) % (2 * np.pi) - np.pi


def _gather(frame: pd.DataFrame, x: float, y: float, radius: float = 1.0) -> np.ndarray:
    """Rows of ``frame`` within ``radius`` [m] of the grid point (x, y), as a fitted map's cell gathers them."""
    return np.flatnonzero((frame.x.to_numpy() - x) ** 2 + (frame.y.to_numpy() - y) ** 2 <= radius**2)


def _swgmm_logpdf(theta, rho, comps: pd.DataFrame) -> np.ndarray:
    """Independent semi-wrapped Gaussian mixture log density (windings -1, 0, 1) for one cell's components."""
    out = np.full(len(theta), -np.inf)
    for _, c in comps.iterrows():
        cov = np.array([[c.c_tt, c.c_tr], [c.c_rt, c.c_rr]])
        inv, logdet = np.linalg.inv(cov), np.log(np.linalg.det(cov))
        for k in (-1, 0, 1):
            d = np.stack([_wrap(theta - c.theta) + 2 * np.pi * k, rho - c.rho], axis=1)
            q = np.einsum("ni,ij,nj->n", d, inv, d)
            out = np.logaddexp(out, np.log(c.weight) - 0.5 * (q + logdet) - np.log(2 * np.pi))
    return out


def test_truth_table_is_a_valid_cliff_table(scene):
    truth = scene.truth
    assert list(truth.columns) == sy.TRUTH_COLUMNS
    assert (truth.dtypes == np.float64).all() and np.isfinite(truth.to_numpy()).all()
    sums = truth.groupby(["x", "y"]).weight.sum()
    np.testing.assert_allclose(sums, 1.0, atol=1e-9)
    assert (truth.weight > 0).all()
    assert truth.theta.between(0, 2 * np.pi, inclusive="left").all()
    det = truth.c_tt * truth.c_rr - truth.c_tr * truth.c_rt
    assert (truth.c_tt > 0).all() and (truth.c_rr > 0).all() and (det > 0).all()
    np.testing.assert_array_equal(truth.c_tr, truth.c_rt)
    assert truth.observation_ratio.max() == pytest.approx(1.0) and (truth.observation_ratio > 0).all()
    assert (truth.motion_ratio == 1.0).all()
    np.testing.assert_array_equal(truth[["x", "y"]] % 1.0, 0.0)  # grid points (i, j) * 1 m, as bayes_cliff.maps.cells
    # heading noise: the narrowest components carry the model's 5 degrees
    assert np.rad2deg(np.sqrt(truth.c_tt.median())) == pytest.approx(5.0, abs=1.0)
    # derived from the route model only: the same table whatever the people drawn
    pd.testing.assert_frame_equal(truth, sy.ground_truth(scene.layout))


def test_truth_is_cached_and_returned_as_a_copy(scene):
    first = sy.ground_truth()
    hits = tr._truth_table.cache_info().hits
    first["weight"] = -1.0  # the caller's copy
    again = sy.ground_truth(sy.default_layout(), sy.Settings())
    assert tr._truth_table.cache_info().hits == hits + 1
    pd.testing.assert_frame_equal(again, scene.truth)


def test_components_split_runs_of_heading_bins():
    occupied = np.zeros(72, bool)
    occupied[[70, 71, 0, 1]] = True  # one run across the 0/2pi seam
    occupied[10:30] = True  # 20 bins: three chunks of at most 9 (45 degrees)
    chunks = tr._chunks(occupied)
    assert [list(c) for c in chunks][-1] == [70, 71, 0, 1]
    assert [len(c) for c in chunks[:-1]] == [7, 7, 6]
    assert [len(c) for c in tr._chunks(np.ones(72, bool))] == [9] * 8


def test_truth_agrees_with_the_samples(scene, frame):
    truth = scene.truth
    xy = frame[["x", "y"]].to_numpy()
    nearest = {tuple(k) for k in np.floor(xy + 0.5).astype(int)}
    located = {(int(x), int(y)) for x, y in truth[["x", "y"]].to_numpy()}
    assert len(nearest - located) == 0  # the truth covers every place people walk
    # expected traffic (observation ratio) against the samples each location gathers
    ratio = truth.groupby(["x", "y"]).observation_ratio.first()
    sample = ratio.sample(200, random_state=0)
    counts = np.array([len(_gather(frame, x, y)) for x, y in sample.index])
    assert np.corrcoef(counts, sample.to_numpy())[0, 1] > 0.95
    theta = np.mod(frame.heading.to_numpy(), 2 * np.pi)
    rho = frame.speed.to_numpy()
    checked, gains = 0, []
    for x, y in ratio.sort_values(ascending=False).index[:25]:
        sel = _gather(frame, x, y)
        comps = truth[(truth.x == x) & (truth.y == y)]
        # log-likelihood under the truth beats a uniform heading (with the same speed model) ...
        ll = _swgmm_logpdf(theta[sel], rho[sel], comps)
        c = comps.iloc[0]
        ll_speed = -0.5 * ((rho[sel] - c.rho) ** 2 / c.c_rr + np.log(2 * np.pi * c.c_rr))
        gains.append(ll.mean() - (ll_speed.mean() - np.log(2 * np.pi)))
        # ... and is about as good as the samples' own (in-sample, 10-degree) heading histogram
        hist = np.histogram(theta[sel], bins=36, range=(0, 2 * np.pi))[0] / len(sel) / (2 * np.pi / 36)
        ll_hist = np.log(hist[np.minimum((theta[sel] / (2 * np.pi / 36)).astype(int), 35)]) + ll_speed
        assert ll.mean() > ll_hist.mean() - 0.3
        # the location's mean speed (many people: standard error ~0.01 m/s)
        people = frame.person_id.to_numpy()[sel]
        assert abs(rho[sel].mean() - c.rho) < 0.05
        # components far from every other one: their samples' circular mean and share match
        mu = comps.theta.to_numpy()
        sd = np.sqrt(comps.c_tt.to_numpy())
        gap = np.abs(_wrap(mu[:, None] - mu[None, :])) + np.eye(len(mu)) * 10
        label = np.argmin(np.abs(_wrap(theta[sel][:, None] - mu[None, :])), axis=1)
        for k in range(len(mu)):
            mine = label == k
            n_people = len(np.unique(people[mine]))
            if gap[k].min() < 6 * (sd[k] + sd.max()) or n_people < 10:
                continue
            mean = np.arctan2(np.sin(theta[sel][mine]).mean(), np.cos(theta[sel][mine]).mean())
            assert abs(_wrap(mean - mu[k])) < max(np.deg2rad(3.0), 4 * sd[k] / np.sqrt(n_people))
            assert abs(mine.mean() - comps.weight.iloc[k]) < 0.15
            checked += 1
    assert checked >= 10
    assert min(gains) > 0.2 and np.mean(gains) > 1.0


def test_truth_builds_a_cliffmap(scene, frame):
    cliffmap = pytest.importorskip("bayes_cliff.maps.cliffmap")

    with warnings.catch_warnings():
        warnings.simplefilter("error")  # weights already normalised, covariances PSD: nothing to repair
        cmap = cliffmap.CliffMap.from_table(scene.truth)
    centres = np.asarray(cmap.centres)
    assert len(centres) == len(scene.truth.groupby(["x", "y"]))
    # the map's density of observations at a few busy locations is the table's (one call: log_prob compiles
    # per shape)
    theta, rho, loc, ours = [], [], [], []
    busiest = scene.truth.groupby(["x", "y"]).observation_ratio.first().sort_values(ascending=False)
    for x, y in busiest.index[:4]:
        rows = _gather(frame, x, y)[::20][:16]
        comps = scene.truth[(scene.truth.x == x) & (scene.truth.y == y)]
        th, rh = np.mod(frame.heading.to_numpy()[rows], 2 * np.pi), frame.speed.to_numpy()[rows]
        theta.append(th)
        rho.append(rh)
        ours.append(_swgmm_logpdf(th, rh, comps))
        loc.append(np.full(len(rows), np.argmin(np.hypot(centres[:, 0] - x, centres[:, 1] - y))))
    theirs = np.asarray(cmap.log_prob(np.concatenate(theta), np.concatenate(rho), np.concatenate(loc)))
    np.testing.assert_allclose(theirs, np.concatenate(ours), atol=2e-3, rtol=1e-4)
