"""Trajectories: validation, finite differences, resampling, filters, subsets, splitting, padding."""

from __future__ import annotations

import jax
import numpy as np
import pandas as pd
import pytest

from bayes_cliff.angles import wrap_pi as wrap_angle
from bayes_cliff.data.trajectories import (
    COLUMNS,
    Trajectories,
    finite_difference_velocity,
    position_jumps,
    repair_jumps,
)
from bayes_cliff.errors import InputError, SettingsError


def make(tracks: dict[int, tuple], name: str = "test") -> Trajectories:
    """``{pid: (t, x, y)}`` -> Trajectories with forward-difference velocities."""
    rows = [pd.DataFrame({"person_id": pid, "t": t, "x": x, "y": y}) for pid, (t, x, y) in tracks.items()]
    frame = pd.concat(rows, ignore_index=True).assign(speed=0.0, heading=0.0)
    return Trajectories(frame, name).with_velocity_from_positions()


def line(n=11, dt=0.4, v=(1.2, -0.5), start=(3.0, 4.0), t0=100.0):
    t = t0 + dt * np.arange(n)
    return t, start[0] + v[0] * (t - t0), start[1] + v[1] * (t - t0)


def circle(n=25, radius=2.0, omega=0.5, dt=0.4):
    t = dt * np.arange(n)
    return t, radius * np.cos(omega * t), radius * np.sin(omega * t)


@pytest.fixture(scope="module")
def three() -> Trajectories:
    """At 2.5 Hz: a walker (id 5, 11 points), a circle (id 2, 25 points), a stander (id 9, 15 points)."""
    rng = np.random.default_rng(0)
    stand_t = np.arange(15) * 0.4
    return make({5: line(), 2: circle(), 9: (stand_t, 1 + 0.05 * rng.standard_normal(15),
                                             2 + 0.05 * rng.standard_normal(15))})


# -- the container ----------------------------------------------------------------------------------------------------
def test_basic_views(three):
    assert len(three) == three.n_people == 3
    assert three.n_rows == 11 + 25 + 15
    np.testing.assert_array_equal(three.person_ids, [2, 5, 9])
    assert list(three.frame.columns) == list(COLUMNS)
    assert three.frame["person_id"].dtype == np.int64 and three.frame["t"].dtype == np.float64
    d = three.durations()
    assert d.index.name == "person_id"
    np.testing.assert_allclose(d.loc[[2, 5, 9]], [9.6, 4.0, 5.6])
    assert three.hz == pytest.approx(2.5)
    assert [pid for pid, _ in three] == [2, 5, 9]
    assert len(three.person(5)) == 11 and (three.person(5)["person_id"] == 5).all()
    with pytest.raises(KeyError):
        three.person(7)
    obs = three.observations()
    assert set(obs) == {"x", "y", "speed", "heading"} and all(v.shape == (51,) for v in obs.values())
    xmin, xmax, ymin, ymax = three.extent()
    assert xmin == pytest.approx(-2.0, abs=0.01) and xmax == pytest.approx(7.8)  # walker ends at 3 + 1.2 * 4


def test_frame_is_a_copy(three):
    f = three.frame
    f.loc[0, "x"] = 1e6
    assert three.frame["x"].max() < 1e3


def test_constructor_sorts_wraps_and_validates():
    f = pd.DataFrame({"person_id": [2, 1, 1], "t": [0.0, 1.0, 0.0], "x": [0.0, 1.0, 0.0], "y": 0.0,
                      "speed": 1.0, "heading": [np.pi, 3 * np.pi / 2, -np.pi]})
    tr = Trajectories(f, "s")
    np.testing.assert_array_equal(tr.frame["person_id"], [1, 1, 2])
    np.testing.assert_array_equal(tr.frame["t"], [0.0, 1.0, 0.0])
    np.testing.assert_allclose(tr.frame["heading"], [-np.pi, -np.pi / 2, -np.pi])
    with pytest.raises(InputError, match="column x"):
        Trajectories(f.assign(x=[0.0, np.nan, 1.0]))
    with pytest.raises(InputError, match="strictly increasing"):
        Trajectories(f.assign(t=[0.0, 1.0, 1.0]))
    with pytest.raises(InputError, match="exactly"):
        Trajectories(f.drop(columns="heading"))
    with pytest.raises(InputError, match="integers"):
        Trajectories(f.assign(person_id=[1.5, 1.0, 2.0]))


def test_wrap_angle_range():
    a = wrap_angle(np.array([np.pi, -np.pi, 3 * np.pi, 0.0, 2 * np.pi - 1e-17, -1e-300, 7.0]))
    assert (a >= -np.pi).all() and (a < np.pi).all()
    np.testing.assert_allclose(a[:4], [-np.pi, -np.pi, -np.pi, 0.0])


# -- finite differences ------------------------------------------------------------------------------------------------
def test_finite_differences_straight_line():
    t, x, y = line(v=(1.2, -0.5))
    speed, heading = finite_difference_velocity(np.zeros(len(t), int), t, x, y)
    np.testing.assert_allclose(speed, np.hypot(1.2, 0.5), rtol=1e-12)
    np.testing.assert_allclose(heading, np.arctan2(-0.5, 1.2), rtol=1e-12)


def test_finite_differences_circle_are_forward_chords(three):
    t, x, y = circle()
    p = three.person(2)
    dphi = 0.5 * 0.4
    chord_speed = 2 * 2.0 * np.sin(dphi / 2) / 0.4
    expected_heading = wrap_angle(0.5 * t[:-1] + dphi / 2 + np.pi / 2)  # chord direction from point i to i + 1
    np.testing.assert_allclose(p["speed"], chord_speed, rtol=1e-9)
    np.testing.assert_allclose(p["heading"].to_numpy()[:-1], expected_heading, atol=1e-9)
    assert p["heading"].iloc[-1] == p["heading"].iloc[-2]  # last point copies the one before


def test_finite_differences_across_pi():
    t = np.arange(4.0)
    x = -np.arange(4.0)
    y = np.array([0.1, -0.1, 0.1, -0.1])
    speed, heading = finite_difference_velocity(np.ones(4, int), t, x, y)
    a = np.arctan(0.2)
    np.testing.assert_allclose(heading, [-np.pi + a, np.pi - a, -np.pi + a, -np.pi + a], atol=1e-12)
    np.testing.assert_allclose(speed, np.hypot(1, 0.2))
    _, h = finite_difference_velocity(np.ones(2, int), [0.0, 1.0], [0.0, -1.0], [0.0, 0.0])
    np.testing.assert_array_equal(h, [-np.pi, -np.pi])  # exactly pi is wrapped to -pi


def test_finite_differences_per_track_and_one_point_tracks():
    pid = np.array([1, 1, 2, 3, 3, 3])
    t = np.array([0.0, 1.0, 5.0, 0.0, 2.0, 4.0])
    x = np.array([0.0, 2.0, 9.0, 0.0, 0.0, 0.0])
    y = np.array([0.0, 0.0, 9.0, 0.0, 1.0, 3.0])
    speed, heading = finite_difference_velocity(pid, t, x, y)
    np.testing.assert_allclose(speed[[0, 1, 3, 4, 5]], [2.0, 2.0, 0.5, 1.0, 1.0])
    np.testing.assert_allclose(heading[[0, 1, 3, 4, 5]], [0.0, 0.0, np.pi / 2, np.pi / 2, np.pi / 2])
    assert np.isnan(speed[2]) and np.isnan(heading[2])  # one point: no velocity
    f = pd.DataFrame({"person_id": pid, "t": t, "x": x, "y": y, "speed": 0.7, "heading": 0.3})
    tr = Trajectories(f).with_velocity_from_positions()
    assert tr.person(2)["speed"].item() == 0.7 and tr.person(2)["heading"].item() == 0.3


# -- resampling -------------------------------------------------------------------------------------------------------
def test_resample_straight_line_is_exact():
    tr = make({1: line(n=5, dt=1.0, v=(1.0, 2.0), start=(0.0, 0.0), t0=1351040397.0)})
    r = tr.resample(4.0)
    f = r.frame
    assert len(f) == 17
    np.testing.assert_allclose(f["t"] - 1351040397.0, np.arange(17) / 4.0, atol=1e-6)
    np.testing.assert_allclose(f["x"], np.arange(17) / 4.0, atol=1e-6)
    np.testing.assert_allclose(f["y"], 2 * np.arange(17) / 4.0, atol=1e-6)
    np.testing.assert_allclose(f["speed"], np.sqrt(5.0))
    np.testing.assert_allclose(f["heading"], np.arctan2(2, 1))
    assert r.hz == pytest.approx(4.0)


def test_resample_at_own_rate_returns_the_tracks(three):
    r = three.resample(2.5)
    assert r.n_rows == three.n_rows
    for c in COLUMNS:
        np.testing.assert_allclose(r.frame[c], three.frame[c], atol=1e-9, err_msg=c)


def test_resample_counts_and_endpoints(three):
    r = three.resample(1.0)
    np.testing.assert_array_equal(r.lengths.loc[[2, 5, 9]], [10, 5, 6])  # 9.6 s, 4 s, 5.6 s at 1 Hz
    np.testing.assert_allclose(r.person(5)["t"].iloc[-1], 104.0)
    one = make({1: ([0.0, 1.0], [0.0, 1.0], [0.0, 0.0])}).select([1])
    assert len(one.resample(0.3).frame) == 1
    with pytest.raises(SettingsError):
        three.resample(0)


def test_resample_heading_crosses_pi_on_the_circle():
    f = pd.DataFrame({"person_id": [1, 1, 2, 2], "t": [0.0, 1.0, 0.0, 1.0], "x": 0.0, "y": 0.0, "speed": 1.0,
                      "heading": [np.pi - 0.2, -np.pi + 0.2, 0.1, 0.3]})
    r = Trajectories(f).resample(4.0)
    h1 = r.person(1)["heading"].to_numpy()
    np.testing.assert_allclose(h1, wrap_angle(np.pi - 0.2 + 0.1 * np.arange(5)), atol=1e-12)
    assert abs(h1[2]) == pytest.approx(np.pi)  # through pi, not through 0
    np.testing.assert_allclose(r.person(2)["heading"], [0.1, 0.15, 0.2, 0.25, 0.3])


def test_resample_circle_positions_lie_between_samples(three):
    r = three.select([2]).resample(5.0)
    f = r.frame
    radius = np.hypot(f["x"], f["y"])
    assert (radius <= 2.0 + 1e-12).all() and (radius > 2.0 * np.cos(0.1) - 1e-9).all()  # chords of the circle


# -- filters, subsets, splitting ---------------------------------------------------------------------------------------
def test_moving_drops_the_stander(three):
    np.testing.assert_array_equal(three.moving().person_ids, [2, 5])
    np.testing.assert_array_equal(three.moving(window=20).person_ids, [2, 5, 9])  # 15 points < 21
    assert len(three.moving(min_distance=10.0, window=5)) == 0


def test_moving_hand_made_pause():
    x = np.r_[np.arange(12.0), np.full(4, 11.0), 11 + np.arange(1.0, 12.0)]  # walks 1 m/sample, stands 4 samples
    tr = make({1: (np.arange(len(x)), x, np.zeros(len(x))), 2: (np.arange(30.0), np.arange(30.0), np.zeros(30))})
    np.testing.assert_array_equal(tr.moving(min_distance=1.0, window=10).person_ids, [1, 2])  # 10 later: >= 6 m
    np.testing.assert_array_equal(tr.moving(min_distance=7.0, window=10).person_ids, [2])


def test_min_duration_and_select(three):
    np.testing.assert_array_equal(three.min_duration(5.5).person_ids, [2, 9])
    np.testing.assert_array_equal(three.select([9, 2]).person_ids, [2, 9])
    with pytest.raises(KeyError, match="404"):
        three.select([2, 404])


def test_subset_deterministic_without_replacement():
    tr = make({i: line(n=3, t0=float(i)) for i in range(40)})
    a = tr.subset(15, jax.random.key(3)).person_ids
    b = tr.subset(15, jax.random.key(3)).person_ids
    c = tr.subset(15, jax.random.key(4)).person_ids
    np.testing.assert_array_equal(a, b)
    assert len(np.unique(a)) == 15 and not np.array_equal(a, c)
    np.testing.assert_array_equal(tr.subset(40, jax.random.key(0)).person_ids, tr.person_ids)
    assert len(tr.subset(0, jax.random.key(0))) == 0
    with pytest.raises(SettingsError, match="41"):
        tr.subset(41, jax.random.key(0))


def test_split_gaps():
    t = np.r_[0.0, 0.4, 0.8, 5.0, 5.4, 20.0, 20.4]
    tr = make({7: (t, np.arange(7.0), np.zeros(7)), 3: (np.arange(3.0), np.zeros(3), np.arange(3.0))})
    s = tr.split_gaps(1.0)
    np.testing.assert_array_equal(s.person_ids, [3, 7, 8, 9])
    np.testing.assert_array_equal(s.person(7)["t"], [0.0, 0.4, 0.8])
    np.testing.assert_array_equal(s.person(8)["t"], [5.0, 5.4])
    np.testing.assert_array_equal(s.person(9)["x"], [5.0, 6.0])
    assert s.n_rows == tr.n_rows
    np.testing.assert_array_equal(tr.split_gaps(100.0).person_ids, [3, 7])


def test_padded_repeats_last_row(three):
    values, lengths = three.padded(("t", "x"))
    assert values.shape == (3, 25, 2)
    np.testing.assert_array_equal(lengths, [25, 11, 15])
    p5 = three.person(5)
    np.testing.assert_array_equal(values[1, :11, 1], p5["x"])
    np.testing.assert_array_equal(values[1, 11:, 0], p5["t"].iloc[-1])
    with pytest.raises(SettingsError):
        three.padded(("z",))


def test_empty_selection_works_everywhere(three):
    e = three.select([])
    assert (len(e), e.n_rows) == (0, 0) and np.isnan(e.hz)
    assert e.padded()[0].shape == (0, 0, 5) and len(e.moving()) == len(e.resample(1.0)) == len(e.split_gaps(1.0)) == 0
    with pytest.raises(SettingsError):
        e.extent()


def test_concat(three):
    other = make({100: line(n=4)}, name="other")
    both = Trajectories.concat([three, other])
    np.testing.assert_array_equal(both.person_ids, [2, 5, 9, 100])
    assert both.name == "test+other" and both.n_rows == three.n_rows + 4
    with pytest.raises(SettingsError, match="5"):
        Trajectories.concat([three, three.select([5])])
    assert len(Trajectories.concat([])) == 0


# -- position jumps ---------------------------------------------------------------------------------------------------
def _jumps(pid, x, max_rows=3):
    """repair_jumps at 1 Hz along x (7 m/s + 0.5 m): (kept x, person ids of the kept rows, jump rows, split rows)."""
    pid, x = np.asarray(pid), np.asarray(x, float)
    t = np.arange(len(x), dtype=float)
    r = repair_jumps(pid, t, x, np.zeros_like(x), max_speed=7.0, tolerance=0.5, max_rows=max_rows, first_new_id=100)
    return list(x[r.keep]), list(r.person_id[r.keep]), list(r.jumps), list(r.splits)


@pytest.mark.parametrize(("pid", "x", "expected"), [
    # a one-row teleport that returns: dropped, one track
    ([1] * 6, [0, 1, 50, 3, 4, 5], ([0, 1, 3, 4, 5], [1] * 5, [2, 3], [])),
    # a track's first row far away: dropped
    ([1] * 6, [50, 1, 2, 3, 4, 5], ([1, 2, 3, 4, 5], [1] * 5, [1], [])),
    # a jump that persists: split, the rest is a new person
    ([1] * 8, [0, 1, 2, 3, 50, 51, 52, 53], ([0, 1, 2, 3, 50, 51, 52, 53], [1] * 4 + [100] * 4, [4], [4])),
    # a track of short pieces only (2 + 3 rows): split, nothing dropped
    ([1] * 5, [0, 1, 50, 51, 52], ([0, 1, 50, 51, 52], [1, 1, 100, 100, 100], [2], [2])),
    # the last 2 rows beyond a jump from a 5-row track: dropped
    ([1] * 7, [0, 1, 2, 3, 4, 50, 51], ([0, 1, 2, 3, 4], [1] * 5, [5], [])),
    # a 2-row excursion that returns to a longer track: dropped ...
    ([1] * 10, [0, 1, 2, 3, 40, 41, 6, 7, 8, 9], ([0, 1, 2, 3, 6, 7, 8, 9], [1] * 8, [4, 6], [])),
    # ... but in a track of pieces of at most max_rows rows each piece is a track of its own
    ([1] * 8, [0, 1, 2, 40, 41, 5, 6, 7],
     ([0, 1, 2, 40, 41, 5, 6, 7], [1] * 3 + [100] * 2 + [101] * 3, [3, 5], [3, 5])),
    # a 2-row track whose rows are a jump apart: both dropped; a one-row track and other people untouched
    ([1, 1, 2, 3, 3, 3], [0, 50, 9, 0, 1, 2], ([9, 0, 1, 2], [2, 3, 3, 3], [1], [])),
    ([], [], ([], [], [], [])),
])
def test_repair_jumps(pid, x, expected):
    assert _jumps(pid, x) == expected


def test_position_jumps_allow_noise_and_ignore_other_people():
    t = np.array([0.0, 0.033, 0.066, 0.1, 0.1])
    x = np.array([0.0, 0.6, 0.7, 1.4, 99.0])  # 0.6 m in 33 ms: noise (7 m/s * 0.033 s + 0.5 m = 0.73 m)
    pid = np.array([1, 1, 1, 1, 2])
    np.testing.assert_array_equal(position_jumps(pid, t, x, 0 * x, 7.0, 0.5), [False, False, False, False])
    np.testing.assert_array_equal(position_jumps(pid, t, x, 0 * x, 7.0, 0.0), [True, False, True, False])
    assert len(position_jumps([1], [0.0], [0.0], [0.0], 7.0)) == 0


# -- the reference filter on the real data (counts the published CLiFF-LHMP code reports) --------------------------
@pytest.mark.realdata
def test_moving_matches_the_reference_counts(data_dir):
    from bayes_cliff.data.readers import read
    from tests.conftest import need

    need(data_dir / "atc" / "atc-1024-9_test.csv")
    test = read(str(data_dir / "atc" / "atc-1024-*_test.csv"), "atc-1hz").min_duration(60)
    assert (len(test), len(test.moving())) == (212, 89)
    thor = read(need(data_dir / "thor1" / "exp-1-run-2.csv"), "thor")
    kept = thor.moving()
    assert int((kept.lengths > 9).sum()) == 62  # and more than O + 1 = 9 rows: 62 of 87
