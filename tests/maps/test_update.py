"""Online updates from sufficient statistics: fixed points, new / visited / untouched cells, bad input."""

from __future__ import annotations

import warnings

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import bayes_cliff as bc
from bayes_cliff.errors import DataWarning, InputError, SettingsError
from bayes_cliff.maps.em import EMParams, PriorArrays, SuffStats, m_step
from bayes_cliff.maps.fit import GridSettings
from bayes_cliff.maps.io import read_online, write
from bayes_cliff.maps.priors import Priors
from bayes_cliff.maps.score import score
from bayes_cliff.maps.update import recentre, update


@pytest.fixture(scope="module")
def halves():
    tr = bc.synthetic.simulate(80, jax.random.key(5)).trajectories
    ids = tr.person_ids
    return tr.select(ids[:40]), tr.select(ids[40:])


#: statistics only: no cell keeps its samples, so every visited cell runs stepwise EM (the tests of that path)
STATS = {"fit": {"keep_samples": 0}}
#: cells with at most 512 moving samples keep them (the tests of the kept samples)
KEEP = {"fit": {"keep_samples": 512}}
#: K fixed: an update keeps a visited cell's components (it cannot add one that a per-cell BIC choice removed)
FIXED = {"fit": {"select": "fixed", "keep_samples": 0}}


@pytest.fixture(scope="module")
def online(halves):
    return bc.fit(halves[0], key=jax.random.key(0), return_stats=True, progress=False, config=FIXED)


def test_stored_statistics_are_a_fixed_point(online):
    """One M-step from a converged map's statistics returns (nearly) the map: they are its E-step statistics."""
    m, st = online.map, online.stats
    f = lambda a: jnp.asarray(a, jnp.float32)  # noqa: E731
    params = EMParams(m.weights, m.means, m.covs, m.mask)
    stats = SuffStats(f(st.n), f(st.s1), f(st.s2), jnp.zeros(m.n_locations), f(st.count))
    new = m_step(stats, params, PriorArrays.of(Priors()))
    big = np.asarray(m.counts) > 50
    assert np.abs(np.asarray(new.means) - np.asarray(m.means))[big].max() < 0.02
    np.testing.assert_allclose(st.n.sum(1), st.count, rtol=1e-4)


def test_recentre_is_exact():
    rng = np.random.default_rng(0)
    d = rng.normal(size=(50, 2))
    mu0, mu1 = np.array([0.3, 1.0]), np.array([0.5, 0.8])
    n, s1, s2 = np.float64(50), d.sum(0), d.T @ d
    s1n, s2n = recentre(n, s1, s2, mu0, mu1)
    e = d - (mu1 - mu0)
    np.testing.assert_allclose(s1n, e.sum(0), atol=1e-12)
    np.testing.assert_allclose(s2n, e.T @ e, atol=1e-12)


def test_update_keeps_untouched_fits_new_and_tracks_refit(halves, online):
    a, b = halves
    up = update(online, b, key=jax.random.key(1), decay=1.0, config=FIXED)
    assert up.stats.updates == 1 and up.map.n_locations >= online.map.n_locations
    # untouched cells (no sample of b) keep their mixtures exactly
    from bayes_cliff.maps.stream import gather_members
    from bayes_cliff.maps.update import map_keys

    grid = GridSettings()
    seen = gather_members(b.observations(), grid).cell_keys
    old_keys, new_keys = map_keys(online.map, grid), map_keys(up.map, grid)
    untouched = ~np.isin(old_keys, seen)
    pos = np.searchsorted(new_keys, old_keys[untouched])
    assert untouched.any()
    np.testing.assert_array_equal(np.asarray(up.map.means)[pos], np.asarray(online.map.means)[untouched])
    # effective counts add up; the update is close to a refit on both halves (held-out: the same data here)
    whole = bc.Trajectories.concat([a, b])
    refit = bc.fit(whole, key=jax.random.key(0), progress=False, config=FIXED)
    s_up, s_re = score(up.map, whole), score(refit, whole)
    assert s_up["loglik_mean"] > s_re["loglik_mean"] - 0.05


def test_decay_weights_old_data(online, halves):
    up = update(online, halves[1], key=jax.random.key(1), decay=0.5)
    grid = GridSettings()
    from bayes_cliff.maps.update import map_keys

    k_old, k_new = map_keys(online.map, grid), map_keys(up.map, grid)
    pos = np.searchsorted(k_new, k_old)
    assert np.all(up.stats.count[pos] >= 0.5 * online.stats.count - 1e-9)
    assert np.all(up.stats.count[pos] <= 0.5 * online.stats.count + 1e-9 + up.stats.count[pos])


def test_netcdf_round_trip_and_missing_statistics(tmp_path, online):
    write(online, tmp_path / "m.nc")
    back = read_online(tmp_path / "m.nc")
    np.testing.assert_array_equal(back.stats.n, online.stats.n)
    np.testing.assert_array_equal(np.asarray(back.map.means), np.asarray(online.map.means))
    write(online.map, tmp_path / "plain.nc")
    with pytest.raises(InputError, match="no sufficient statistics.*refit"):
        read_online(tmp_path / "plain.nc")
    with pytest.raises(SettingsError, match="no sufficient statistics"):
        update(online.map, {"x": [0.0], "y": [0.0], "heading": [0.0], "speed": [1.0]}, key=jax.random.key(0))


def test_other_grid_is_refused_naming_both(online, halves):
    with pytest.raises(SettingsError, match=r"resolution 0.5 m.*not the map's \(resolution 1 m"):
        update(online, halves[1], key=jax.random.key(0), resolution=0.5)
    with pytest.raises(SettingsError, match=r"origin \(0.25, 0\) m.*origin \(0, 0\) m"):
        update(online, halves[1], key=jax.random.key(0), config={"grid": {"origin_x": 0.25}})


def test_empty_batch_leaves_the_map_unchanged(online):
    empty = {c: np.zeros(0) for c in ("x", "y", "heading", "speed")}
    with warnings.catch_warnings(record=True) as w:
        warnings.simplefilter("always")
        out = update(online, empty, key=jax.random.key(0))
    assert out is online
    assert any(issubclass(x.category, DataWarning) and "unchanged" in str(x.message) for x in w)


def _flow(rng, n, heading):
    """n moving samples near (0.5, 0.5) m heading ``heading`` rad at ~1 m/s (a flat batch)."""
    return {"x": rng.uniform(0.3, 0.7, n), "y": rng.uniform(0.3, 0.7, n),
            "heading": np.mod(heading + 0.1 * rng.normal(size=n), 2 * np.pi), "speed": 1.0 + 0.1 * rng.normal(size=n)}


def test_a_visited_cell_gains_the_component_of_a_new_flow():
    """One flow first (BIC: one component per cell); a batch with the opposite flow as well: with births the
    cell gains a component near π (BIC prefers it by far), without births it keeps one."""
    rng = np.random.default_rng(0)
    first = _flow(rng, 400, 0.0)
    start = bc.fit(first, key=jax.random.key(0), return_stats=True, progress=False, resolution=1.0, config=STATS)
    assert np.asarray(start.map.mask).sum(1).max() == 1
    a, b = _flow(rng, 200, 0.0), _flow(rng, 200, np.pi)
    batch = {k: np.concatenate([a[k], b[k]]) for k in a}
    kw = dict(decay=1.0, key=jax.random.key(1), config=STATS)
    born = update(start, batch, **kw)
    kept = update(start, batch, births=False, **kw)
    assert np.asarray(kept.map.mask).sum(1).max() == 1
    live = np.asarray(born.map.mask)
    assert live.sum(1).max() == 2
    c = int(np.argmax(live.sum(1)))
    theta = np.asarray(born.map.means)[c, live[c], 0]
    off = np.abs(np.angle(np.exp(1j * (theta[:, None] - np.array([0.0, np.pi])[None, :]))))
    assert np.sort(off.min(1)).max() < 0.1 and set(off.argmin(1)) == {0, 1}  # one near 0, one near π
    w = np.asarray(born.map.weights)[c, live[c]]
    np.testing.assert_allclose(np.sort(w), [0.25, 0.75], atol=0.05)  # 200 of 800 samples in the new flow


def test_new_cells_are_born_whole_with_their_flows_and_statistics():
    """A batch far from the map (cells new to it) with two flows (east 300, west 100 samples): the born cell has
    both components at their headings and weights, its statistics are its data's E-step (responsibilities sum to
    the count), and the from-scratch fit (``births=False``) finds the same mixture."""
    rng = np.random.default_rng(1)
    start = bc.fit(_flow(rng, 300, 0.0), key=jax.random.key(0), return_stats=True, progress=False, resolution=1.0,
                   config=STATS)
    a, b = _flow(rng, 300, 0.0), _flow(rng, 100, np.pi)
    batch = {k: np.concatenate([a[k], b[k]]) for k in a}
    batch["x"] = batch["x"] + 5.0  # 5 m east: no location of the map gathers it
    kw = dict(decay=1.0, key=jax.random.key(1), config=STATS)
    got = {births: update(start, batch, births=births, **kw) for births in (True, False)}
    for up in got.values():
        new = np.flatnonzero(np.asarray(up.map.centres)[:, 0] > 3.0)
        assert len(new) >= 1 and up.map.n_locations == start.map.n_locations + len(new)
        c = new[np.argmax(np.asarray(up.map.counts)[new])]
        live = np.asarray(up.map.mask)[c]
        assert live.sum() == 2
        theta = np.asarray(up.map.means)[c, live, 0]
        w = np.asarray(up.map.weights)[c, live]
        off = np.abs(np.angle(np.exp(1j * (theta - np.where(w > 0.5, 0.0, np.pi)))))
        assert off.max() < 0.05
        np.testing.assert_allclose(np.sort(w), [0.25, 0.75], atol=0.03)
        np.testing.assert_allclose(up.stats.n[c].sum(), up.stats.count[c], rtol=1e-4)
        assert up.stats.count[c] == np.asarray(up.map.counts)[c]
    a_, b_ = (np.asarray(got[x].map.means)[np.asarray(got[x].map.mask)] for x in (True, False))
    np.testing.assert_allclose(np.sort(a_[:, 0]), np.sort(b_[:, 0]), atol=0.01)


def test_births_fill_free_slots_with_the_novel_component_first():
    """One free slot, an old component at θ = 0; the new samples' fit has a heavy component at 0.05 rad (w 0.7) and a
    light one at π (w 0.3): the π one is born (w · min Mahalanobis d² ranks it first), weights by effective counts."""
    from bayes_cliff.maps.cliffmap import CliffMap
    from bayes_cliff.maps.mapstats import MapStats
    from bayes_cliff.maps.update import birth_start

    eye = 0.01 * np.eye(2)

    def cmap(w, mu, mask):
        return CliffMap(centres=jnp.zeros((1, 2)), weights=jnp.asarray([w], jnp.float32),
                        means=jnp.asarray([mu], jnp.float32), covs=jnp.asarray([[eye, eye]], jnp.float32),
                        mask=jnp.asarray([mask]), observation_ratio=jnp.ones(1), motion_ratio=jnp.ones(1),
                        counts=jnp.asarray([100], jnp.int32))

    old = cmap([1.0, 0.0], [[0.0, 1.0], [0.0, 0.0]], [True, False])
    fresh = cmap([0.7, 0.3], [[0.05, 1.0], [np.pi, 1.0]], [True, True])
    stats = MapStats(n=np.array([[100.0, 0.0]]), s1=np.zeros((1, 2, 2)), s2=np.zeros((1, 2, 2, 2)),
                     count=np.array([100.0]), samples=np.array([100.0]))
    start, _ = birth_start(old, stats, fresh, np.array([50.0]))
    np.testing.assert_allclose(np.asarray(start.means)[0, 1], [np.pi, 1.0], atol=1e-6)
    np.testing.assert_allclose(np.asarray(start.weights)[0], [100 / 115, 15 / 115], rtol=1e-5)  # 100·1, 50·0.3
    assert np.asarray(start.mask)[0].all()


def test_per_group_stopping_equals_one_long_run(online, halves):
    """Rounds of 3 iterations on ever smaller groups of still-moving cells give each cell the iterations, mixture
    and statistics of one run of ``max_iter`` over all cells (a cell's stepwise EM depends only on its own rows)."""
    from bayes_cliff.maps.update import update_visited

    cells, cmap, stats, priors, fset = _visited(online, halves)
    one = update_visited(cells, cmap, stats, priors, fset, max_iter=12, tol=fset.tol, round_iter=12)
    rounds = update_visited(cells, cmap, stats, priors, fset, max_iter=12, tol=fset.tol, round_iter=3)
    assert len(np.unique(one[2])) > 1  # cells stop at different iterations
    np.testing.assert_array_equal(one[2], rounds[2])
    np.testing.assert_array_equal(np.asarray(one[0].mask), np.asarray(rounds[0].mask))
    for name in ("weights", "means", "covs"):
        np.testing.assert_allclose(np.asarray(getattr(one[0], name)), np.asarray(getattr(rounds[0], name)), atol=1e-4)
    np.testing.assert_allclose(one[1].n, rounds[1].n, rtol=1e-4, atol=1e-3)
    np.testing.assert_allclose(one[3], rounds[3], rtol=1e-5)


def _visited(online, halves):
    from bayes_cliff.maps.fit import resolve
    from bayes_cliff.maps.stream import gather_members
    from bayes_cliff.maps.update import _batch_cells, _grid_of, map_keys

    grid = _grid_of(online, FIXED, None, None, None)
    _, priors, fset, _ = resolve(FIXED, priors=None, engine="em")
    members = gather_members(halves[1].observations(), grid)
    keys = map_keys(online.map, grid)
    visit = np.flatnonzero(np.isin(keys, members.cell_keys[members.moving > 0]))
    cells = _batch_cells(members, keys[visit], grid)
    return cells, online.map.take(visit), online.stats.scaled(0.8).take(visit), priors, fset


def test_bucket_size_does_not_change_the_update(online, halves):
    """The stepwise EM runs in fixed-size row buckets; cutting the cells into many small buckets (8 rows) or one
    gives the same iterations, mixtures and log-likelihoods up to float32 summation order."""
    import dataclasses

    from bayes_cliff.maps.update import update_visited

    cells, cmap, stats, priors, fset = _visited(online, halves)
    small = dataclasses.replace(fset, bucket_slots=8 * fset.row_length)
    one = update_visited(cells, cmap, stats, priors, fset, max_iter=12, tol=fset.tol)
    many = update_visited(cells, cmap, stats, priors, small, max_iter=12, tol=fset.tol)
    # float32 sums in another shape may move a cell's stopping test by one iteration (1 of 612 cells here)
    diff = np.abs(one[2] - many[2])
    assert diff.max() <= 1 and (diff > 0).mean() < 0.01
    np.testing.assert_allclose(np.asarray(one[0].means), np.asarray(many[0].means), atol=2e-3)
    np.testing.assert_allclose(one[3], many[3], rtol=1e-4)
    np.testing.assert_allclose(one[4], many[4], rtol=1e-3)


def test_frozen_cells_keep_their_mixture_and_add_one_e_step(online, halves):
    """A frozen cell (new data tiny against its effective count) keeps its mixture; its statistics gain the new
    samples' E-step (responsibilities sum to its new count); the other cells are those of an unfrozen run."""
    from bayes_cliff.maps.update import sort_components, update_visited

    cells, cmap, stats, priors, fset = _visited(online, halves)
    frozen = np.arange(cells.n_cells) % 2 == 0
    out = update_visited(cells, cmap, stats, priors, fset, max_iter=12, tol=fset.tol, frozen=frozen)
    free = update_visited(cells, cmap, stats, priors, fset, max_iter=12, tol=fset.tol)
    assert np.all(out[2][frozen] == 0) and np.any(out[2][~frozen] > 0)
    same = sort_components(cmap)[0]
    np.testing.assert_allclose(np.asarray(out[0].means)[frozen], np.asarray(same.means)[frozen], atol=1e-6)
    np.testing.assert_allclose(np.asarray(out[0].weights)[frozen], np.asarray(same.weights)[frozen], atol=1e-6)
    np.testing.assert_allclose(out[1].n.sum(1)[frozen], stats.n.sum(1)[frozen] + cells.counts[frozen], rtol=1e-4)
    np.testing.assert_allclose(np.asarray(out[0].means)[~frozen], np.asarray(free[0].means)[~frozen], atol=1e-5)


def test_birth_screen_by_hand():
    """ll_fresh − ll_kept − 3·n_born·log N > gain; N = e² (log N = 2); nothing to be born never passes."""
    from bayes_cliff.maps.update import birth_screen

    n = np.full(4, np.exp(2.0))
    got = birth_screen([100.0, 10.0, 50.0, 50.0], np.zeros(4), [1, 1, 0, 2], n, 0.0)
    np.testing.assert_array_equal(got, [True, True, False, True])  # 94, 4, (none), 38
    np.testing.assert_array_equal(birth_screen([100.0, 10.0, 50.0, 50.0], np.zeros(4), [1, 1, 0, 2], n, 5.0),
                                  [True, False, False, True])


def test_screened_births_still_find_a_new_flow_and_skip_a_known_one():
    """With the screen on, a batch with an opposite flow still gives the cell a second component; a batch of the
    flow the cell already has gives no birth run a chance to pass (the cell keeps one component)."""
    rng = np.random.default_rng(0)
    start = bc.fit(_flow(rng, 400, 0.0), key=jax.random.key(0), return_stats=True, progress=False, resolution=1.0,
                   config=STATS)
    a, b = _flow(rng, 200, 0.0), _flow(rng, 200, np.pi)
    kw = dict(decay=1.0, key=jax.random.key(1), birth_gain=0.0, skip_share=None, config=STATS)
    born = update(start, {k: np.concatenate([a[k], b[k]]) for k in a}, **kw)
    assert np.asarray(born.map.mask).sum(1).max() == 2
    same = update(start, _flow(rng, 400, 0.0), **kw)
    assert np.asarray(same.map.mask).sum(1).max() == 1


def test_surprise_by_hand():
    """Old part per old sample minus new log-likelihood per sample: (−10 + 4)/5 + 2 = 0.8, (−10 + 2)/5 + 1 = −0.6."""
    from bayes_cliff.maps.update import surprise

    np.testing.assert_allclose(surprise([-10.0, -10.0], [-4.0, -2.0], [5.0, 5.0], [2, 2]), [0.8, -0.6])


# ------------------------------------------------------------------------------------------------ kept samples
def _union(*batches):
    return {k: np.concatenate([b[k] for b in batches]) for k in batches[0]}


def test_small_cells_keep_their_samples_and_are_fitted_on_all_of_them():
    """Cells with at most ``keep_samples`` moving samples keep them: an update fits such a cell on its kept and
    new samples together, so it gains the new flow at the weight of all its data, as a fit of the union does (one
    component per flow, weights within 1e-3); once a cell has more than ``keep_samples`` it drops them and goes on
    from its statistics."""
    rng = np.random.default_rng(2)
    first, second, third = _flow(rng, 300, 0.0), _flow(rng, 150, np.pi), _flow(rng, 150, np.pi)
    start = bc.fit(first, key=jax.random.key(0), return_stats=True, progress=False, resolution=1.0, config=KEEP)
    st = start.stats
    assert st.keeps.all() and np.all(st.n_kept == st.count)
    c = 0
    up = update(start, second, decay=1.0, key=jax.random.key(1), config=KEEP)
    union = bc.fit(_union(first, second), key=jax.random.key(0), progress=False, resolution=1.0, config=KEEP)
    assert up.stats.keeps.all() and np.all(up.stats.n_kept == st.count + 150)
    for m in (up.map, union):
        live = np.asarray(m.mask)
        assert np.all(live.sum(1) == 2)
    w_up, w_un = (np.sort(np.asarray(m.weights)[np.asarray(m.mask)].reshape(-1, 2), 1) for m in (up.map, union))
    np.testing.assert_allclose(w_up, w_un, atol=1e-3)
    np.testing.assert_allclose(w_up, np.broadcast_to([1 / 3, 2 / 3], w_up.shape), atol=0.02)
    np.testing.assert_allclose(up.stats.n.sum(1), up.stats.count, rtol=1e-4)
    before = {tuple(r) for r in st.kept[c, : st.n_kept[c]].tolist()}
    after = {tuple(r) for r in up.stats.kept[c, : up.stats.n_kept[c]].tolist()}
    assert before < after and len(after) == len(before) + 150  # the old samples and the new ones
    again = update(up, third, decay=1.0, key=jax.random.key(2), config=KEEP)  # 600 > 512: statistics only from now on
    assert not again.stats.keeps.any() and np.all(again.stats.count == 600)
    w3 = np.sort(np.asarray(again.map.weights)[np.asarray(again.map.mask)].reshape(-1, 2), 1)
    np.testing.assert_allclose(w3, np.broadcast_to([0.5, 0.5], w3.shape), atol=0.02)
    np.testing.assert_allclose(again.stats.n.sum(1), again.stats.count, rtol=1e-4)


def test_kept_decay_thins_the_kept_samples_reproducibly():
    """With ``kept_decay`` d each kept sample of a cell survives with probability d (binomial counts, a subset of the
    old samples, counts equal to the kept samples, statistics their E-step under the unchanged mixture); the same
    key gives the same map, another key other survivors; by default (1) an update keeps them all."""
    rng = np.random.default_rng(3)
    start = bc.fit(_flow(rng, 300, 0.0), key=jax.random.key(0), return_stats=True, progress=False, resolution=1.0,
                   config=KEEP)
    far = _flow(rng, 50, 0.0)
    far["x"] = far["x"] + 5.0  # visits none of the map's cells
    up = update(start, far, decay=0.8, kept_decay=0.5, key=jax.random.key(4), config=KEEP)
    old = np.asarray(start.map.centres)[:, 0] < 3.0
    pos = np.flatnonzero(np.asarray(up.map.centres)[:, 0] < 3.0)
    n0, n1 = start.stats.n_kept[old], up.stats.n_kept[pos]
    assert np.all(np.abs(n1 - 0.5 * n0) < 4 * np.sqrt(0.25 * n0))  # binomial(n, 1/2)
    assert np.any(n1 != n1[0]) or len(n1) == 1
    np.testing.assert_array_equal(up.stats.count[pos], n1)
    np.testing.assert_allclose(up.stats.n[pos].sum(1), n1, rtol=1e-4)
    np.testing.assert_array_equal(np.asarray(up.map.means)[pos], np.asarray(start.map.means)[old])
    for i, j in zip(np.flatnonzero(old), pos, strict=True):
        before = {tuple(r) for r in start.stats.kept[i, : start.stats.n_kept[i]].tolist()}
        assert {tuple(r) for r in up.stats.kept[j, : up.stats.n_kept[j]].tolist()} <= before
    same = update(start, far, decay=0.8, kept_decay=0.5, key=jax.random.key(4), config=KEEP)
    np.testing.assert_array_equal(same.stats.n_kept, up.stats.n_kept)
    other = update(start, far, decay=0.8, kept_decay=0.5, key=jax.random.key(5), config=KEEP)
    assert not np.array_equal(other.stats.n_kept, up.stats.n_kept)
    every = update(start, far, decay=0.8, key=jax.random.key(4), config=KEEP)
    np.testing.assert_array_equal(every.stats.n_kept[pos], n0)
    np.testing.assert_array_equal(every.stats.count[pos], n0)  # kept samples are not decayed


def test_kept_samples_round_trip_and_a_broken_file_is_refused(tmp_path):
    """The kept samples travel in the NetCDF file (per cell, exactly); a file whose kept counts do not match its
    samples is refused naming the file."""
    import xarray as xr

    rng = np.random.default_rng(4)
    batch = _union(_flow(rng, 100, 0.0), {**_flow(rng, 700, 1.0), "x": rng.uniform(2.3, 2.7, 700)})
    online = bc.fit(batch, key=jax.random.key(0), return_stats=True, progress=False, resolution=1.0, config=KEEP)
    assert online.stats.keeps.any() and not online.stats.keeps.all()  # small cells keep, large ones do not
    write(online, tmp_path / "m.nc")
    back = read_online(tmp_path / "m.nc")
    np.testing.assert_array_equal(back.stats.n_kept, online.stats.n_kept)
    for c in np.flatnonzero(online.stats.keeps):
        np.testing.assert_array_equal(back.stats.kept[c, : back.stats.n_kept[c]],
                                      online.stats.kept[c, : online.stats.n_kept[c]])
    ds = xr.load_dataset(tmp_path / "m.nc", engine="h5netcdf")
    ds["kept_count"] = ds["kept_count"] + 1
    ds.to_netcdf(tmp_path / "broken.nc", engine="h5netcdf")
    with pytest.raises(InputError, match=r"broken\.nc.*kept_count"):
        read_online(tmp_path / "broken.nc")
