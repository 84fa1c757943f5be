"""The built-in synthetic scene: determinism, geometry, realism, and its ground truth against its own samples."""

from __future__ import annotations

import time

import jax
import numpy as np
import pandas as pd
import pytest

from bayes_cliff.data import synthetic as sy
from bayes_cliff.errors import SettingsError

N_PEOPLE = 400


@pytest.fixture(scope="module")
def scene() -> sy.Scene:
    return sy.simulate(N_PEOPLE, jax.random.key(0))


@pytest.fixture(scope="module")
def frame(scene) -> pd.DataFrame:
    return scene.trajectories.frame


def _gather(frame: pd.DataFrame, x: float, y: float, radius: float = 1.0) -> np.ndarray:
    """Rows of ``frame`` within ``radius`` [m] of the grid point (x, y), as a fitted map's cell gathers them."""
    return np.flatnonzero((frame.x.to_numpy() - x) ** 2 + (frame.y.to_numpy() - y) ** 2 <= radius**2)


def _wrap(a):
    return (np.asarray(a) + np.pi) % (2 * np.pi) - np.pi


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


# ---------------------------------------------------------------------------------------------------------------


def test_same_key_same_bytes_other_key_differs(frame):
    a = sy.simulate(40, jax.random.key(7)).trajectories.frame
    b = sy.simulate(40, jax.random.key(7)).trajectories.frame
    c = sy.simulate(40, jax.random.key(8)).trajectories.frame
    for col in a.columns:
        assert a[col].to_numpy().tobytes() == b[col].to_numpy().tobytes()
    assert len(a) != len(c) or not np.array_equal(a[["x", "y"]].to_numpy(), c[["x", "y"]].to_numpy())
    # person p depends only on (key, p): a smaller scene is a prefix of a larger one
    small = sy.simulate(25, jax.random.key(0)).trajectories.frame
    pd.testing.assert_frame_equal(small, frame[frame.person_id < 25].reset_index(drop=True))


def test_frame_contract(scene, frame):
    tr = scene.trajectories
    assert list(frame.columns) == ["person_id", "t", "x", "y", "speed", "heading"]
    assert frame.person_id.dtype == np.int64 and all(frame[c].dtype == np.float64 for c in frame.columns[1:])
    assert len(tr) == N_PEOPLE and np.array_equal(tr.person_ids, np.arange(N_PEOPLE))
    assert tr.hz == pytest.approx(2.5, rel=1e-6)
    assert frame.heading.between(-np.pi, np.pi, inclusive="left").all()
    dt = np.diff(frame.t.to_numpy())[np.diff(frame.person_id.to_numpy()) == 0]
    np.testing.assert_allclose(dt, 0.4, atol=1e-9)
    np.testing.assert_allclose(frame.t * 2.5, np.round(frame.t * 2.5), atol=1e-6)  # common frame clock
    starts = frame.groupby("person_id").t.first().to_numpy()
    assert np.all(np.diff(starts) >= 0) and starts[-1] - starts[0] > 60  # staggered entries
    one_hz = sy.simulate(20, jax.random.key(0), hz=1.0).trajectories
    assert one_hz.hz == pytest.approx(1.0, rel=1e-6)


def test_never_inside_or_through_an_obstacle(scene, frame):
    layout = scene.layout
    xy = frame[["x", "y"]].to_numpy()
    xmin, xmax, ymin, ymax = layout.bounds
    assert (xy[:, 0] > xmin + 0.5).all() and (xy[:, 0] < xmax - 0.5).all()
    assert (xy[:, 1] > ymin + 0.5).all() and (xy[:, 1] < ymax - 0.5).all()
    same = frame.person_id.to_numpy()[1:] == frame.person_id.to_numpy()[:-1]
    a, b = xy[:-1][same], xy[1:][same]

    def cross(o, p, q):
        return (p[..., 0] - o[..., 0]) * (q[..., 1] - o[..., 1]) - (p[..., 1] - o[..., 1]) * (q[..., 0] - o[..., 0])

    for poly in layout.obstacles:
        poly = np.asarray(poly)
        # point-to-polygon distance (edges), and inside test by winding sign
        c, d = poly, np.roll(poly, -1, axis=0)
        rel = xy[:, None, :] - c[None]
        e = d - c
        t = np.clip((rel * e).sum(-1) / (e * e).sum(-1), 0, 1)
        dist = np.hypot(*(rel - t[..., None] * e).transpose(2, 0, 1)).min(axis=1)
        s = cross(c[None], d[None], xy[:, None, :])
        inside = (s > 0).all(axis=1) | (s < 0).all(axis=1)
        assert not inside.any()
        assert dist.min() > 0.2, f"a sample passes {dist.min():.2f} m from an obstacle"
        # no step between consecutive samples crosses an edge
        for c0, d0 in zip(c, d, strict=True):
            o1, o2 = cross(a, b, c0[None]), cross(a, b, d0[None])
            o3, o4 = cross(c0[None], d0[None], a), cross(c0[None], d0[None], b)
            assert not np.any((o1 * o2 < 0) & (o3 * o4 < 0))
    # and every sample lies on a free pixel of the occupancy image
    img, (x0, x1, y0, y1) = scene.background.image, scene.background.extent
    col = ((xy[:, 0] - x0) / (x1 - x0) * img.shape[1]).astype(int)
    row = ((y1 - xy[:, 1]) / (y1 - y0) * img.shape[0]).astype(int)  # row 0 is the top (highest y)
    assert (img[row, col] == 255).all()


def test_speeds_are_walking_speeds(frame):
    speed = frame.speed.to_numpy()
    assert speed.min() > 0.5 and speed.max() < 2.5
    lo, hi = np.percentile(speed, [1, 99])
    assert 0.8 < lo and hi < 1.8
    assert 1.15 < speed.mean() < 1.32
    per_person = frame.groupby("person_id").speed.median()
    assert per_person.between(0.75, 1.8).all() and 0.1 < per_person.std() < 0.2
    # recorded velocity is the motion's: finite differences agree (steps are 0.4 s)
    xy = frame[["x", "y"]].to_numpy()
    same = frame.person_id.to_numpy()[1:] == frame.person_id.to_numpy()[:-1]
    step = np.diff(xy, axis=0)[same]
    fd_heading = np.arctan2(step[:, 1], step[:, 0])
    h = frame.heading.to_numpy()
    mid = h[:-1][same] + _wrap(h[1:][same] - h[:-1][same]) / 2
    assert np.percentile(np.abs(np.rad2deg(_wrap(fd_heading - mid))), 99) < 5
    fd_speed = np.hypot(step[:, 0], step[:, 1]) / 0.4
    assert np.percentile(np.abs(fd_speed - (speed[:-1][same] + speed[1:][same]) / 2), 99) < 0.06


def test_most_tracks_are_long_and_moving(scene):
    tr = scene.trajectories
    durations = tr.durations()
    assert (durations >= 60).mean() > 0.75
    assert durations.max() < 300
    assert len(tr.moving(min_distance=1.0, window=10)) >= 0.95 * len(tr)  # the reference standing-person filter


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


def test_route_choice_matches_the_truths_traffic_model():
    """The truth weights traffic by exact expected traversals of each route part; the sampler must agree."""
    settings = sy.Settings()
    net = sy._network(sy.default_layout(), settings)
    n = 20_000
    chain, _ = sy._routes(net, sy._draws(n, jax.random.key(11), settings), settings)
    parts = np.concatenate([net.core(chain[:, :-1], chain[:, 1:]).ravel(),
                            net.joint(chain[:, :-2], chain[:, 1:-1], chain[:, 2:]).ravel()])
    parts = parts[net.length[parts] > 0]
    empirical = np.bincount(parts, minlength=len(net.length)) / n
    rates = sy._part_rates(net, settings)
    assert np.array_equal(empirical > 0, rates > 0)
    used = rates > 0
    z = (empirical[used] - rates[used]) / np.sqrt(rates[used] / n)
    assert np.mean(z**2) < 1.5 and np.abs(z).max() < 5


def test_truth_builds_a_cliffmap(scene, frame):
    cliffmap = pytest.importorskip("bayes_cliff.maps.cliffmap")
    import warnings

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


def test_occupancy_image(scene):
    img, extent = scene.background
    assert img.dtype == np.uint8 and img.shape == (300, 600) and extent == scene.layout.bounds

    def pixel(x, y):
        return img[int((extent[3] - y) / 0.1), int((x - extent[0]) / 0.1)]  # row 0 is the highest y

    assert pixel(30.0, 14.5) == 0  # kiosk
    assert pixel(10.0, 25.0) == 0  # a north shop
    assert pixel(18.5, 25.0) == 0 and pixel(18.5, 5.0) == 255  # the NW shop is wider than the SW one: not flipped
    assert pixel(10.0, 3.0) == 0  # a south shop
    assert pixel(30.0, 11.0) == 255 and pixel(12.0, 19.0) == 255  # concourse, a goal
    assert pixel(0.1, 15.0) == 255 and pixel(0.1, 20.0) == 0  # west door opening in the wall


def test_custom_layout_and_bad_settings():
    hall = sy.FloorPlan(
        bounds=(0.0, 24.0, 0.0, 12.0),
        obstacles=(np.array([[10.0, 4.0], [14.0, 4.0], [14.0, 8.0], [10.0, 8.0]]),),
        entrances=np.array([[1.0, 6.0]]),
        exits=np.array([[23.0, 6.0]]),
        goals=np.array([[6.0, 10.0], [18.0, 2.0], [12.0, 10.5]]),
        name="hall",
    )
    sc = sy.simulate(30, jax.random.key(3), layout=hall, goals_per_person=(2,))
    f = sc.trajectories.frame
    inside = (f.x > 10) & (f.x < 14) & (f.y > 4) & (f.y < 8)
    assert not inside.any() and sc.background.image.shape == (120, 240)
    np.testing.assert_allclose(sc.truth.groupby(["x", "y"]).weight.sum(), 1.0)
    with pytest.raises(SettingsError, match="unknown synthetic setting"):
        sy.simulate(5, jax.random.key(0), walking_speed=2.0)
    with pytest.raises(SettingsError, match="n_people"):
        sy.simulate(0, jax.random.key(0))
    with pytest.raises(SettingsError, match="closer than clearance"):
        sy.simulate(5, jax.random.key(0), layout=hall._replace(goals=np.array([[12.0, 6.0], [6.0, 10.0]])))
    with pytest.raises(SettingsError, match="convex"):
        sy.simulate(5, jax.random.key(0), layout=hall._replace(
            obstacles=(np.array([[10.0, 4.0], [14.0, 4.0], [12.0, 5.0], [14.0, 8.0], [10.0, 8.0]]),)))


def test_two_thousand_long_tracks_quickly():
    start = time.perf_counter()
    tr = sy.simulate(2600, jax.random.key(1)).trajectories
    elapsed = time.perf_counter() - start
    assert len(tr.min_duration(60)) >= 2000
    assert elapsed < 30, f"{elapsed:.1f} s for 2,600 people"
