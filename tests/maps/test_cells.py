"""Gridding: vectorised gathering against a brute-force loop, ratios, drops, layouts and bucketing."""

from __future__ import annotations

import warnings

import numpy as np
import pytest

from bayes_cliff.errors import DataWarning, SettingsError
from bayes_cliff.maps.cells import (
    CellObservations,
    RaggedCells,
    gather_cells,
    grid_observations,
    pack_rows,
    row_buckets,
    size_buckets,
)

TWO_PI = 2 * np.pi


@pytest.fixture(scope="module")
def sample():
    rng = np.random.default_rng(3)
    n = 4000
    x = rng.uniform(-3.2, 4.1, n)
    y = rng.normal(0.5, 1.2, n)
    heading = rng.uniform(-np.pi, np.pi, n)
    speed = np.where(rng.random(n) < 0.1, 0.0, rng.gamma(4.0, 0.3, n))
    return x, y, heading, speed


def brute_force(x, y, heading, speed, resolution, radius, min_count, min_speed):
    """Per-cell loop over every grid point near the data (the definition gather_cells vectorises)."""
    out = {}
    bi = np.floor(x / resolution + 0.5).astype(int)
    bj = np.floor(y / resolution + 0.5).astype(int)
    m = int(np.floor(radius / resolution + 0.5))
    for i in range(bi.min() - m, bi.max() + m + 1):
        for j in range(bj.min() - m, bj.max() + m + 1):
            cx, cy = i * resolution, j * resolution
            inside = (x - cx) ** 2 + (y - cy) ** 2 <= radius**2
            moving = inside & (speed >= min_speed)
            if moving.sum() >= min_count:
                vals = np.stack([np.mod(heading[moving], TWO_PI), speed[moving]], -1)
                out[(round(cx, 6), round(cy, 6))] = (vals, moving.sum() / inside.sum())
    return out


@pytest.mark.parametrize("resolution, radius", [(1.0, None), (0.5, 0.8), (1.0, 2.0)])
def test_gather_matches_brute_force(sample, resolution, radius):
    cells = gather_cells(*sample, resolution=resolution, radius=radius, min_count=5, min_speed=0.05)
    want = brute_force(*sample, resolution, radius or resolution, 5, 0.05)
    got = {(round(cx, 6), round(cy, 6)): i for i, (cx, cy) in enumerate(cells.centres)}
    assert set(got) == set(want)
    for c, i in got.items():
        vals, motion = want[c]
        mine = cells.cell(i)
        assert len(mine) == len(vals) == cells.counts[i]
        # same multiset of observations (order may differ)
        np.testing.assert_allclose(np.sort(mine[:, 1]), np.sort(vals[:, 1]).astype(np.float32), rtol=1e-6)
        np.testing.assert_allclose(np.sort(mine[:, 0]), np.sort(vals[:, 0]).astype(np.float32), atol=1e-5)
        assert cells.motion_ratio[i] == pytest.approx(motion, rel=1e-6)
    assert cells.observation_ratio.max() == pytest.approx(1.0)
    np.testing.assert_allclose(cells.observation_ratio, cells.counts / cells.counts.max(), rtol=1e-6)
    assert cells.radius == (radius or resolution) and cells.resolution == resolution
    assert (cells.values[:, 0] >= 0).all() and (cells.values[:, 0] < TWO_PI).all()


def test_chunked_gathering_is_the_same(sample):
    a = gather_cells(*sample, resolution=1.0)
    b = gather_cells(*sample, resolution=1.0, max_pairs=500)
    np.testing.assert_array_equal(a.centres, b.centres)
    np.testing.assert_array_equal(a.counts, b.counts)
    np.testing.assert_array_equal(a.values, b.values)


def test_origin_and_centres_on_grid(sample):
    cells = gather_cells(*sample, resolution=0.5, origin=(0.25, -0.1))
    frac = (cells.centres - np.array([0.25, -0.1])) / 0.5
    np.testing.assert_allclose(frac, np.round(frac), atol=1e-9)


def test_drops_are_counted():
    x = np.array([0.0, 0.1, 0.2, np.nan, 0.1, 0.0, 0.05, 0.1])
    y = np.zeros(8)
    heading = np.array([0.1, 7.5, -4.0, 0.0, 0.2, np.inf, 6.0, 0.3])
    speed = np.array([1.0, 1.0, 1.0, 1.0, -1.0, 1.0, 1.0, 1.0])
    with warnings.catch_warnings(record=True) as rec:
        warnings.simplefilter("always")
        cells = gather_cells(x, y, heading, speed, resolution=1.0, radius=0.4, min_count=1)
    text = " | ".join(str(w.message) for w in rec if issubclass(w.category, DataWarning))
    assert "dropped 2 of 8" in text and "non-finite" in text  # NaN x, inf heading
    assert "dropped 1 of 8" in text and "negative speed" in text
    assert "dropped 2 of 8" in text and "outside [-pi, 2pi)" in text  # 7.5 and -4.0
    assert cells.counts.sum() == 3  # headings 0.1, 6.0 and 0.3 survive, in one cell
    assert np.isfinite(cells.values).all()


def test_empty_and_no_motion():
    e = gather_cells(np.zeros(0), np.zeros(0), np.zeros(0), np.zeros(0), resolution=1.0)
    assert e.n_cells == 0 and e.values.shape == (0, 2)
    z = gather_cells(np.zeros(10), np.zeros(10), np.zeros(10), np.zeros(10), resolution=1.0, min_count=1)
    assert z.n_cells == 0
    assert e.padded().values.shape == (0, 0, 2)
    with pytest.raises(SettingsError):
        gather_cells(np.zeros(3), np.zeros(3), np.zeros(3), np.ones(3), resolution=0.0)
    with pytest.raises(SettingsError):
        gather_cells(np.zeros(3), np.zeros(2), np.zeros(3), np.ones(3), resolution=1.0)


def test_min_count_and_motion_ratio():
    # 6 samples at one point, 2 of them standing: 4 moving
    x = np.zeros(6)
    speed = np.array([1.0, 1.1, 0.9, 1.2, 0.0, 0.01])
    cells = gather_cells(x, x, np.zeros(6), speed, resolution=1.0, radius=0.4, min_count=4)
    assert cells.n_cells == 1 and cells.counts[0] == 4
    assert cells.motion_ratio[0] == pytest.approx(4 / 6)
    assert gather_cells(x, x, np.zeros(6), speed, resolution=1.0, radius=0.4, min_count=5).n_cells == 0


def test_layouts_round_trip(sample):
    ragged = gather_cells(*sample, resolution=1.0)
    padded = ragged.padded()
    assert isinstance(padded, CellObservations) and isinstance(ragged, RaggedCells)
    assert padded.values.shape == (ragged.n_cells, ragged.counts.max(), 2)
    np.testing.assert_array_equal(padded.mask.sum(1), ragged.counts)
    back = padded.ragged()
    np.testing.assert_array_equal(back.values, ragged.values)
    np.testing.assert_array_equal(back.offsets, ragged.offsets)
    via = grid_observations(*sample, resolution=1.0)
    np.testing.assert_array_equal(via.values, padded.values)


def test_size_buckets(sample):
    ragged = gather_cells(*sample, resolution=1.0)
    buckets = size_buckets(ragged, min_size=8)
    seen = np.concatenate([idx for idx, _ in buckets])
    np.testing.assert_array_equal(np.sort(seen), np.arange(ragged.n_cells))
    slots = sum(b.mask.size for _, b in buckets)
    assert slots < 2 * ragged.counts.sum() + 8 * ragged.n_cells
    for idx, b in buckets:
        np.testing.assert_array_equal(b.mask.sum(1), ragged.counts[idx])
        assert b.values.shape[1] >= 8 and (b.values.shape[1] & (b.values.shape[1] - 1)) == 0
        i = idx[0]
        np.testing.assert_array_equal(b.values[0][b.mask[0]], ragged.cell(i))


def test_pack_rows_and_buckets(sample):
    import jax

    ragged = gather_cells(*sample, resolution=1.0)
    packed = pack_rows(ragged, 16)
    assert packed.values.shape[1:] == (16, 2)
    np.testing.assert_array_equal(np.bincount(packed.row_cell, weights=packed.mask.sum(1)), ragged.counts)
    i = int(np.argmax(ragged.counts))
    rows = slice(packed.first_row[i], packed.first_row[i] + packed.n_rows[i])
    np.testing.assert_array_equal(packed.values[rows][packed.mask[rows]], ragged.cell(i))
    shuffled = pack_rows(ragged, 16, jax.random.key(0))
    got = shuffled.values[rows][shuffled.mask[rows]]
    np.testing.assert_array_equal(np.sort(got[:, 1]), np.sort(ragged.cell(i)[:, 1]))
    again = pack_rows(ragged, 16, jax.random.key(0))
    np.testing.assert_array_equal(again.values, shuffled.values)
    groups = row_buckets(packed.n_rows, 32)
    np.testing.assert_array_equal(np.concatenate(groups), np.arange(ragged.n_cells))
    for g in groups:
        assert packed.n_rows[g].sum() <= 32 or len(g) == 1


def test_people_are_counted_per_cell_and_leave_the_observations_alone(sample):
    """Person ids: each cell counts its distinct people among its moving observations (a brute-force count), the
    gathered observations are those without ids, and ``take`` keeps the counts."""
    x, y, heading, speed = sample
    person = np.random.default_rng(5).integers(0, 300, len(x)) * 7 + 1000  # arbitrary, non-contiguous ids
    plain = gather_cells(*sample, resolution=1.0, min_count=5)
    cells = gather_cells(*sample, resolution=1.0, min_count=5, person=person)
    assert plain.people is None
    np.testing.assert_array_equal(cells.values, plain.values)
    np.testing.assert_array_equal(cells.counts, plain.counts)
    for i, (cx, cy) in enumerate(cells.centres):
        inside = ((x - cx) ** 2 + (y - cy) ** 2 <= 1.0) & (speed >= 0.05)
        assert cells.people[i] == len(np.unique(person[inside]))
    sub = cells.take([3, 0])
    assert sub.people.tolist() == [cells.people[3], cells.people[0]]
    with pytest.raises(SettingsError):
        gather_cells(*sample, resolution=1.0, person=person[:-1])


def test_count_people_by_hand():
    from bayes_cliff.maps.cells import count_people

    # cell 0: ids 5, 5, 9 -> 2 people; cell 1: 9 -> 1; cell 2: none
    assert count_people([3, 1, 0], np.array([5, 5, 9, 9])).tolist() == [2, 1, 0]
