"""Streamed fit: same cells as the in-memory fit, independent of chunking, and the same EM given the same start."""

from __future__ import annotations

import jax
import numpy as np
import pytest

import bayes_cliff as bc
from bayes_cliff.maps.em import fit_em
from bayes_cliff.maps.fit import GridSettings, cells_of
from bayes_cliff.maps.stream import decode, encode, fit_stream, gather_members


@pytest.fixture(scope="module")
def tracks():
    return bc.synthetic.simulate(60, jax.random.key(3)).trajectories


def _canonical(cells):
    """The cells with each cell's observations sorted by (θ, ρ): the streamed fit's order."""
    cell = np.repeat(np.arange(cells.n_cells), cells.counts)
    order = np.lexsort((cells.values[:, 1], cells.values[:, 0], cell))
    return cells._replace(values=cells.values[order])


def test_keys_round_trip():
    i, j = np.array([-5, 0, 7, 2**29]), np.array([3, -2**29, 0, 1])
    keys = encode(i, j)
    assert np.array_equal(np.argsort(keys), np.lexsort((j, i)))
    assert all(np.array_equal(a, b) for a, b in zip(decode(keys), (i, j), strict=True))


def test_members_match_gather_cells(tracks):
    obs, grid = tracks.observations(), GridSettings(min_count=1)
    m = gather_members(obs, grid)
    ref = cells_of(tracks, grid)
    keep = m.moving >= 1
    assert np.array_equal(m.moving[keep], ref.counts)
    assert np.allclose(m.moving[keep] / m.samples[keep], ref.motion_ratio)
    assert len(m.keys) == ref.counts.sum()


def test_stream_equals_memory_given_the_same_order(tracks):
    key = jax.random.key(0)
    fixed = {"fit": {"select": "fixed"}}  # fit_em itself (bc.fit's default picks K per cell after it)
    on = fit_stream(tracks, key=key, chunk_rows=997, progress=False, config=fixed)
    cells = cells_of(tracks, GridSettings())
    assert np.array_equal(np.asarray(on.map.centres), np.asarray(cells.centres, np.float32))
    assert np.array_equal(np.asarray(on.map.counts), cells.counts)
    # one block: the streamed map is fit_em on the canonically ordered cells with key fold_in(em_key, 0)
    em_key = jax.random.split(key)[0]
    ref = fit_em(_canonical(cells), key=jax.random.fold_in(em_key, 0), progress=False)
    for f in ("weights", "means", "covs"):
        np.testing.assert_allclose(np.asarray(getattr(on.map, f)), np.asarray(getattr(ref, f)), atol=1e-5)
    # the sufficient statistics hold every observation once
    np.testing.assert_allclose(on.stats.n.sum(1), cells.counts, rtol=1e-5)


def test_chunking_and_blocks_do_not_change_the_map(tracks):
    key = jax.random.key(1)
    a = fit_stream(tracks, key=key, chunk_rows=5000, progress=False).map
    b = fit_stream(tracks, key=key, chunk_rows=613, progress=False).map
    for f in ("weights", "means", "covs", "counts", "observation_ratio", "motion_ratio"):
        assert np.array_equal(np.asarray(getattr(a, f)), np.asarray(getattr(b, f))), f
    c = fit_stream(tracks, key=key, block_obs=2000, progress=False)
    assert c.map.n_locations == a.n_locations
    assert np.array_equal(np.asarray(c.map.counts), np.asarray(a.counts))


def test_fit_from_files(tmp_path, tracks):
    f = tracks.frame
    paths = []
    for i, part in enumerate((f.iloc[: len(f) // 2], f.iloc[len(f) // 2:])):
        p = tmp_path / f"part{i}.csv"
        part.rename(columns={"person_id": "person_id"}).to_csv(p, index=False, columns=["person_id", "t", "x", "y",
                                                                                         "speed", "heading"])
        paths.append(p)
    cmap = bc.fit(str(tmp_path / "part*.csv"), format="csv", key=jax.random.key(0), progress=False)
    ref = fit_stream(tracks, key=jax.random.key(0), progress=False).map
    assert cmap.n_locations == ref.n_locations
    assert np.array_equal(np.asarray(cmap.counts), np.asarray(ref.counts))
