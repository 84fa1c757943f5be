"""People walking: determinism, the frame contract, geometry, realistic speeds and durations, custom layouts."""

from __future__ import annotations

import jax
import numpy as np
import pandas as pd
import pytest

from bayes_cliff.data import synthetic as sy
from bayes_cliff.errors import SettingsError
from tests.data.synthetic.conftest import N_PEOPLE


def _wrap(a):
    return (np.asarray(a) + np.pi) % (2 * np.pi) - np.pi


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


def test_custom_layout(hall):
    sc = sy.simulate(30, jax.random.key(3), layout=hall, goals_per_person=(2,))
    f = sc.trajectories.frame
    inside = (f.x > 10) & (f.x < 14) & (f.y > 4) & (f.y < 8)
    assert not inside.any() and sc.background.image.shape == (120, 240)
    assert sc.trajectories.name == "synthetic-hall" and sc.layout is hall
    np.testing.assert_allclose(sc.truth.groupby(["x", "y"]).weight.sum(), 1.0)


def test_bad_arguments():
    with pytest.raises(SettingsError, match="unknown synthetic setting"):
        sy.simulate(5, jax.random.key(0), walking_speed=2.0)
    with pytest.raises(SettingsError, match="n_people"):
        sy.simulate(0, jax.random.key(0))
    with pytest.raises(SettingsError, match="hz must be > 0"):
        sy.simulate(5, jax.random.key(0), hz=0.0)


def test_two_thousand_long_tracks():
    """Enough tracks >= 60 s for the paper's 100..1000 sweep (its speed: benchmarks/bench_pipeline.py)."""
    tr = sy.simulate(2600, jax.random.key(1)).trajectories
    assert len(tr.min_duration(60)) >= 2000
