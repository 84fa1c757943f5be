"""MAP-EM: parameter recovery, rotation equivariance, monotone log posterior, loop reference, bad input.

Every fit here uses K = 2 and small cells, so all of them share one compiled EM loop (bucket 128 × 64).
"""

from __future__ import annotations

import warnings

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from bayes_cliff.errors import DataWarning, SettingsError
from bayes_cliff.loops.em import fit_em_loop
from bayes_cliff.maps.cells import gather_cells, pack_rows
from bayes_cliff.maps.cliffmap import COV_FLOOR
from bayes_cliff.maps.em import (
    EMParams,
    PriorArrays,
    SuffStats,
    add_stats,
    fit_em,
    initial_params,
    log_prior,
    m_step,
    sufficient_stats,
)
from bayes_cliff.maps.priors import Priors

TWO_PI = 2 * np.pi
PRIORS = Priors(n_components=2)
N = 1500  # observations per cell


def _cov(s_t, s_r, corr):
    return np.array([[s_t**2, corr * s_t * s_r], [corr * s_t * s_r, s_r**2]])


#: the known mixtures, one per cell: (weights, means (θ, ρ), covariances)
TRUTH = [
    ((0.6, 0.4), ((1.0, 1.3), (4.0, 0.8)), (_cov(0.2, 0.15, 0.3), _cov(0.3, 0.17, -0.2))),
    ((0.55, 0.45), ((6.2, 1.1), (2.5, 1.4)), (_cov(0.3, 0.2, 0.4), _cov(0.25, 0.15, 0.0))),  # straddles 0/2π
    ((0.5, 0.5), ((1.0, 1.2), (1.7, 0.9)), (_cov(0.15, 0.1, 0.0), _cov(0.15, 0.1, 0.2))),  # two close modes
]


def _draw(seed=0):
    """Observations of the TRUTH cells, 5 m apart, gathered with radius 0.4 m (one cell each)."""
    rng = np.random.default_rng(seed)
    xs, ys, hs, ss = [], [], [], []
    for c, (w, mu, cov) in enumerate(TRUTH):
        comp = rng.choice(2, size=N, p=w)
        v = np.stack([rng.multivariate_normal(mu[k], cov[k]) for k in comp])
        xs.append(5.0 * c + rng.uniform(-0.2, 0.2, N))
        ys.append(rng.uniform(-0.2, 0.2, N))
        hs.append(np.mod(v[:, 0], TWO_PI))
        ss.append(v[:, 1])
    return [np.concatenate(a) for a in (xs, ys, hs, ss)]


def _cells(heading_shift=0.0):
    x, y, h, s = _draw()
    h = np.mod(h + heading_shift + np.pi, TWO_PI) - np.pi  # as the data layer gives them: [-π, π)
    return gather_cells(x, y, h, s, resolution=1.0, radius=0.4, min_count=5, min_speed=-np.inf)


FIT = {"max_iter": 300, "tol": 1e-6, "progress": False}


@pytest.fixture(scope="module")
def cells():
    c = _cells()
    assert c.n_cells == 3 and (c.counts == N).all()
    return c


@pytest.fixture(scope="module")
def fitted(cells):
    return fit_em(cells, PRIORS, jax.random.key(0), return_info=True, **FIT)


def _circ(a):
    return np.abs(np.mod(a + np.pi, TWO_PI) - np.pi)


def test_recovers_known_mixtures(fitted):
    cmap, info = fitted
    assert info.converged.all()
    w, mu, cov = (np.asarray(a, np.float64) for a in (cmap.weights, cmap.means, cmap.covs))
    assert np.asarray(cmap.mask).all()
    for c, (tw, tmu, tcov) in enumerate(TRUTH):
        tw, tmu, tcov = np.asarray(tw), np.asarray(tmu), np.asarray(tcov)
        # match fitted components to the truth by heading
        perm = min(([0, 1], [1, 0]), key=lambda p: _circ(mu[c, p, 0] - tmu[:, 0]).sum())
        for k, j in enumerate(perm):
            nk = N * tw[k]
            se_w = np.sqrt(tw[k] * (1 - tw[k]) / N)
            assert abs(w[c, j] - tw[k]) < 5 * se_w, (c, k)
            se_mu = np.sqrt(np.diag(tcov[k]) / nk)
            assert _circ(mu[c, j, 0] - tmu[k, 0]) < 5 * se_mu[0] + 1e-3, (c, k)
            assert abs(mu[c, j, 1] - tmu[k, 1]) < 5 * se_mu[1] + 1e-3, (c, k)
            s = tcov[k]
            se_cov = np.sqrt((np.outer(np.diag(s), np.diag(s)) + s**2) / nk)
            prior_bias = np.abs(np.asarray(PRIORS.psi()) - 8 * s) / (nk + 8)
            assert (np.abs(cov[c, j] - s) < 5 * se_cov + prior_bias).all(), (c, k, cov[c, j], s)
    assert (np.asarray(cmap.means[..., 0]) >= 0).all() and (np.asarray(cmap.means[..., 0]) < TWO_PI).all()
    assert (np.diff(w, axis=1) <= 0).all()  # sorted by weight


def test_log_posterior_never_decreases(fitted):
    _, info = fitted
    tr = info.trace.astype(np.float64)
    d = np.diff(tr, axis=0)
    ok = np.isfinite(d)
    assert ok.sum() >= 3
    # float32 sums over 1,500 observations wobble at ~1e-6 relative
    assert (d[ok] >= -2e-6 * np.abs(tr[1:][ok]) - 1e-3).all(), d[ok].min()
    np.testing.assert_allclose(info.log_posterior, [t[np.isfinite(t)][-1] for t in tr.T], rtol=1e-6)


def test_rotation_equivariance(fitted):
    cmap, _ = fitted
    shift = 2.0
    rot = fit_em(_cells(shift), PRIORS, jax.random.key(0), **FIT)
    np.testing.assert_allclose(rot.weights, cmap.weights, atol=2e-3)
    assert _circ(np.asarray(rot.means[..., 0]) - np.asarray(cmap.means[..., 0]) - shift).max() < 2e-3
    np.testing.assert_allclose(rot.means[..., 1], cmap.means[..., 1], atol=2e-3)
    np.testing.assert_allclose(rot.covs, cmap.covs, atol=2e-3, rtol=1e-2)


def test_matches_numpy_loop(cells, fitted):
    cmap, info = fitted
    ref, ref_info = fit_em_loop(cells, PRIORS, jax.random.key(0), return_info=True, max_iter=300, tol=1e-6)
    np.testing.assert_allclose(ref.weights, cmap.weights, atol=2e-3)
    assert _circ(np.asarray(ref.means[..., 0]) - np.asarray(cmap.means[..., 0])).max() < 2e-3
    np.testing.assert_allclose(ref.means[..., 1], cmap.means[..., 1], atol=2e-3)
    np.testing.assert_allclose(ref.covs, cmap.covs, atol=1e-3, rtol=1e-2)
    np.testing.assert_allclose(ref_info.log_posterior, info.log_posterior, rtol=1e-4)
    # both start from the same initialisation
    init = initial_params(cells, PRIORS, jax.random.key(0))
    np.testing.assert_allclose(ref_info.trace[0], init_lp(cells, init), rtol=1e-4)


_stats = jax.jit(sufficient_stats, static_argnums=(4,))  # one compile for every call below
_log_prior = jax.jit(log_prior)


def init_lp(cells, params):
    """EM's log posterior of ``params`` (per cell)."""
    packed = pack_rows(cells, 64)
    p = EMParams(*(jnp.asarray(a) for a in params))
    st = _stats(jnp.asarray(packed.values), jnp.asarray(packed.mask), jnp.asarray(packed.row_cell), p, cells.n_cells)
    return np.asarray(st.loglik + _log_prior(p, PriorArrays.of(PRIORS)))


def test_stats_of_two_halves_add_up(cells, fitted):
    cmap, _ = fitted
    params = EMParams(cmap.weights, cmap.means, cmap.covs, cmap.mask)
    packed = pack_rows(cells, 64)
    v, m, rc = (jnp.asarray(a) for a in (packed.values, packed.mask, packed.row_cell))
    whole = _stats(v, m, rc, params, cells.n_cells)
    half = jnp.asarray(np.random.default_rng(0).random(m.shape) < 0.5)  # split every cell's data in two
    a = _stats(v, m & half, rc, params, cells.n_cells)
    b = _stats(v, m & ~half, rc, params, cells.n_cells)
    both = add_stats(a, b)
    for x, y in zip(both, whole, strict=True):
        np.testing.assert_allclose(x, y, rtol=1e-5, atol=1e-3)
    np.testing.assert_allclose(whole.n.sum(1), cells.counts, rtol=1e-5)


def test_em_objective_is_the_models_log_joint(cells, fitted):
    """EM's log posterior and the NumPyro model's log_joint differ by a constant per cell (same priors)."""
    model = pytest.importorskip("bayes_cliff.maps.model")
    cmap, _ = fitted
    padded = cells.padded()
    fit_p = EMParams(cmap.weights, cmap.means, cmap.covs, cmap.mask)
    start = EMParams(*(jnp.asarray(a) for a in initial_params(cells, PRIORS, jax.random.key(0))))
    em_lp = [init_lp(cells, p) for p in (fit_p, start)]
    sets = [(fit_p, 0.0), (start, 0.0), (fit_p, 0.02), (fit_p, -0.02)]  # one compiled, vmapped call for all four
    stacked = {
        "weights": jnp.stack([p.weights for p, _ in sets]),
        "means": jnp.stack([p.means + d for p, d in sets]),
        "covs": jnp.stack([p.covs for p, _ in sets]),
        "mask": jnp.stack([p.alive for p, _ in sets]),
    }
    log_joint = jax.jit(jax.vmap(lambda p, v, m: model.log_joint(p, v, m, PRIORS), in_axes=(0, None, None)))
    joint = np.asarray(log_joint(stacked, jnp.asarray(padded.values), jnp.asarray(padded.mask)))
    np.testing.assert_allclose(joint[0] - joint[1], em_lp[0] - em_lp[1], rtol=1e-3, atol=0.05)
    # the EM solution is a local maximum of the model's log joint
    assert (joint[2:] < joint[0]).all()


def test_m_step_prunes_and_keeps_one():
    prior = PriorArrays.of(Priors(n_components=3))
    params = EMParams(jnp.full((2, 3), 1 / 3), jnp.ones((2, 3, 2)), jnp.broadcast_to(jnp.eye(2) * 0.1, (2, 3, 2, 2)),
                      jnp.ones((2, 3), bool))
    n = jnp.array([[100.0, 0.3, 50.0], [0.2, 0.3, 0.1]])
    stats = SuffStats(n=n, s1=jnp.zeros((2, 3, 2)), s2=jnp.broadcast_to(jnp.eye(2), (2, 3, 2, 2)) * n[..., None, None],
                      loglik=jnp.zeros(2), count=n.sum(1))
    new = jax.jit(m_step)(stats, params, prior)
    np.testing.assert_array_equal(new.alive, [[True, False, True], [False, True, False]])
    np.testing.assert_allclose(new.weights.sum(1), 1.0, rtol=1e-6)
    np.testing.assert_allclose(new.weights[0], [99.5 / 149.0, 0.0, 49.5 / 149.0], rtol=1e-5)
    assert np.isfinite(np.asarray(new.covs)).all()


def _fit_small(x, y, h, s, **kw):
    cells = gather_cells(x, y, h, s, resolution=1.0, radius=0.4, min_count=kw.pop("min_count", 1))
    return cells, fit_em(cells, PRIORS, jax.random.key(1), progress=False, **kw)


def _assert_valid(cmap):
    for a in (cmap.weights, cmap.means, cmap.covs):
        assert np.isfinite(np.asarray(a)).all()
    m = np.asarray(cmap.mask)
    assert m.any(1).all()
    assert np.linalg.eigvalsh(np.asarray(cmap.covs, np.float64)[m]).min() >= COV_FLOOR * 0.99
    np.testing.assert_allclose(np.asarray(cmap.weights).sum(1), 1.0, rtol=1e-5)


def test_bad_input_empty_and_standing():
    with pytest.warns(DataWarning, match="empty"):
        _, cmap = _fit_small(np.zeros(0), np.zeros(0), np.zeros(0), np.zeros(0))
    assert cmap.n_locations == 0
    with pytest.warns(DataWarning, match="empty"):
        _, cmap = _fit_small(np.zeros(20), np.zeros(20), np.zeros(20), np.zeros(20))  # nobody moves
    assert cmap.n_locations == 0
    with pytest.raises(SettingsError):
        fit_em(gather_cells(np.zeros(3), np.zeros(3), np.zeros(3), np.ones(3), resolution=1.0, min_count=1))


def test_bad_input_one_observation_and_identical():
    _, one = _fit_small(np.zeros(1), np.zeros(1), np.array([0.5]), np.array([1.2]))
    _assert_valid(one)
    assert one.n_locations == 1 and one.n_active_components() == 1
    assert abs(float(one.means[0, 0, 0]) - 0.5) < 1e-4
    _, same = _fit_small(np.zeros(200), np.zeros(200), np.full(200, 2.0), np.full(200, 1.0))
    _assert_valid(same)
    assert same.n_active_components() == 1  # zero variance: one component, covariance from the prior
    np.testing.assert_allclose(same.covs[0, 0], np.asarray(PRIORS.psi()) / (PRIORS.cov_df + 3 + 200), rtol=1e-3,
                               atol=1e-9)


def test_bad_input_nan_and_out_of_range_headings():
    rng = np.random.default_rng(5)
    h = rng.normal(1.0, 0.2, 300)
    h[:10] = np.nan
    h[10:20] = 9.0  # outside [-π, 2π): dropped, counted
    s = rng.normal(1.2, 0.1, 300)
    s[20:25] = np.nan
    with warnings.catch_warnings(record=True) as rec:
        warnings.simplefilter("always")
        cells, cmap = _fit_small(np.zeros(300), np.zeros(300), h, s)
    msgs = " ".join(str(w.message) for w in rec)
    assert "dropped 15 of 300" in msgs and "dropped 10 of 300" in msgs
    assert cells.counts.sum() == 275
    _assert_valid(cmap)
