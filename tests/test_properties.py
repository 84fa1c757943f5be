"""Property-based tests (hypothesis) of the core: densities, EM, KL, resampling, map I/O, rollouts.

JAX compiles once per shape, so every strategy draws parameter VALUES inside fixed array shapes; examples are
few (``max_examples`` 10..40) and have no deadline. docs/hardening.md states each property and its tolerance.
"""

from __future__ import annotations

import math
import warnings

import jax
import jax.numpy as jnp
import numpy as np
import pandas as pd
import pytest
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st
from scipy.stats import norm

from bayes_cliff.data.trajectories import Trajectories
from bayes_cliff.errors import DataWarning
from bayes_cliff.maps.cells import gather_cells
from bayes_cliff.maps.cliffmap import TABLE_COLUMNS, CliffMap
from bayes_cliff.maps.distributions import SemiWrappedNormal
from bayes_cliff.maps.em import EMParams, PriorArrays, fit_em, log_prior, m_step, sufficient_stats
from bayes_cliff.maps.io import read_csv, write_csv
from bayes_cliff.maps.kl import kl_divergence
from bayes_cliff.maps.priors import Priors
from bayes_cliff.prediction.rollout import prepare_map, rollout

TWO_PI = 2.0 * np.pi
#: derandomized: the suite draws the same examples on every run (CI stays reproducible); the bugs hypothesis found
#: while this file was written are pinned as explicit @example cases
FEW = settings(max_examples=25, deadline=None, derandomize=True,
               suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])
SOME = settings(FEW, max_examples=40)
EXPENSIVE = settings(FEW, max_examples=10)


def unit(lo, hi):
    return st.floats(lo, hi, allow_nan=False, allow_infinity=False)


def cov2(sd_t, sd_r, corr):
    return np.array([[sd_t**2, corr * sd_t * sd_r], [corr * sd_t * sd_r, sd_r**2]])


def circ(a):
    """|a| on the circle, in [0, π]."""
    return np.abs(np.mod(np.asarray(a, np.float64) + np.pi, TWO_PI) - np.pi)


# ------------------------------------------------------------------------------------------------ semi-wrapped normal
N_THETA, N_Z = 512, 400
_THETA = (np.arange(N_THETA) + 0.5) * TWO_PI / N_THETA  # midpoints: spectrally accurate for periodic integrands
_Z = -10.0 + (np.arange(N_Z) + 0.5) * 20.0 / N_Z  # ρ = μρ + σρ z, z over ±10


def _mass_fn(windings):
    @jax.jit
    def mass(loc, cov):
        d = SemiWrappedNormal(loc, covariance_matrix=cov, windings=windings)
        sd_r = jnp.sqrt(cov[1, 1])
        rho = loc[1] + sd_r * jnp.asarray(_Z, jnp.float32)
        th, rh = jnp.meshgrid(jnp.asarray(_THETA, jnp.float32), rho, indexing="ij")
        lp = d.log_prob(jnp.stack([th, rh], -1))
        return jnp.sum(jnp.exp(lp)) * (TWO_PI / N_THETA) * (20.0 / N_Z) * sd_r, jnp.isfinite(lp).all()

    return mass


_MASS = {w: _mass_fn(w) for w in (1, 3, None)}

swn_params = st.tuples(unit(-20.0, 20.0), unit(-1.0, 5.0), unit(0.05, 1.8), unit(0.02, 2.0), unit(-0.9, 0.9))


@SOME
@given(swn_params)
def test_semi_wrapped_normal_is_normalised_and_finite(p):
    mu_t, mu_r, sd_t, sd_r, corr = p
    mass, finite = _MASS[1](jnp.array([mu_t, mu_r], jnp.float32), jnp.asarray(cov2(sd_t, sd_r, corr), jnp.float32))
    assert bool(finite)
    assert abs(float(mass) - 1.0) < 2e-4, (p, float(mass))


@FEW
@given(unit(1.8, 5.0), unit(0.05, 1.0), unit(-0.5, 0.5), unit(0.0, TWO_PI))
def test_wide_headings_need_more_windings(sd_t, sd_r, corr, mu_t):
    """W = 1 (3 terms around the conditional mean) loses 2·Φ(−3π/σθ|ρ) of the mass (documented); the exact default
    (windings=None) and W = 3 keep it for σθ up to 5 rad."""
    loc, cov = jnp.array([mu_t, 1.0], jnp.float32), jnp.asarray(cov2(sd_t, sd_r, corr), jnp.float32)
    m1, _ = _MASS[1](loc, cov)
    m3, _ = _MASS[3](loc, cov)
    m_exact, _ = _MASS[None](loc, cov)
    expected = 1.0 - 2.0 * norm.sf(3 * np.pi / (sd_t * np.sqrt(1 - corr**2)))
    assert abs(float(m1) - expected) < 2e-4, (float(m1), expected)
    assert abs(float(m3) - 1.0) < 2e-4
    assert abs(float(m_exact) - 1.0) < 2e-4


@jax.jit
def _lp(loc, cov, value):
    return SemiWrappedNormal(loc, covariance_matrix=cov).log_prob(value)


@SOME
@given(swn_params, unit(0.0, TWO_PI), unit(-4.0, 4.0), st.integers(-3, 3), st.integers(-3, 3))
def test_wrapping_theta_by_two_pi_changes_nothing(p, theta, z, n_value, n_loc):
    mu_t, mu_r, sd_t, sd_r, corr = p
    cov = jnp.asarray(cov2(sd_t, sd_r, corr), jnp.float32)
    rho = mu_r + z * sd_r
    base = float(_lp(jnp.array([mu_t, mu_r], jnp.float32), cov, jnp.array([theta, rho], jnp.float32)))
    shifted = float(_lp(jnp.array([mu_t + TWO_PI * n_loc, mu_r], jnp.float32), cov,
                        jnp.array([theta + TWO_PI * n_value, rho], jnp.float32)))
    # float32 rounding of θ + 2πn (|θ| <= 40 rad: 4e-6 rad) times the slope |Δθ|/σθ² of the log-density
    slope = (np.pi + 1.0) / (sd_t**2 * (1 - corr**2)) + 4.0 / sd_r
    assert abs(shifted - base) <= 1e-5 * abs(base) + 8e-6 * slope + 1e-5, (base, shifted)


@SOME
@given(swn_params, unit(0.0, TWO_PI), st.sampled_from([10.0, 100.0, 1000.0, -10.0, -100.0, -1000.0]))
def test_log_prob_is_finite_far_in_the_tails(p, theta, z):
    mu_t, mu_r, sd_t, sd_r, corr = p
    lp = float(_lp(jnp.array([mu_t, mu_r], jnp.float32), jnp.asarray(cov2(sd_t, sd_r, corr), jnp.float32),
                   jnp.array([theta, mu_r + z * sd_r], jnp.float32)))
    assert math.isfinite(lp) and lp < 0


# ------------------------------------------------------------------------------------------------ EM
PRIORS2 = Priors(n_components=2)
EM_FIT = {"max_iter": 200, "tol": 1e-6, "progress": False}


def _em_data(seed=0, n=400):
    """Three cells 5 m apart (radius 0.4 m), two well separated components each; headings in [-π, π)."""
    rng = np.random.default_rng(seed)
    xs, ys, hs, ss = [], [], [], []
    for c, (m1, m2) in enumerate([((0.5, 1.3), (3.6, 0.8)), ((6.0, 1.1), (2.6, 1.5)), ((1.5, 1.2), (4.5, 1.2))]):
        comp = rng.random(n) < 0.6
        mu = np.where(comp[:, None], m1, m2)
        v = mu + rng.normal(size=(n, 2)) * [0.2, 0.12]
        xs.append(5.0 * c + rng.uniform(-0.2, 0.2, n))
        ys.append(rng.uniform(-0.2, 0.2, n))
        hs.append(np.mod(v[:, 0] + np.pi, TWO_PI) - np.pi)
        ss.append(v[:, 1])
    return [np.concatenate(a) for a in (xs, ys, hs, ss)]


def _fit(x, y, h, s, key=0):
    cells = gather_cells(x, y, h, s, resolution=1.0, radius=0.4, min_count=5, min_speed=-np.inf)
    return fit_em(cells, PRIORS2, jax.random.key(key), **EM_FIT)


@pytest.fixture(scope="module")
def em_base():
    x, y, h, s = _em_data()
    return (x, y, h, s), _fit(x, y, h, s)


@EXPENSIVE
@given(unit(0.0, TWO_PI))
def test_rotating_every_heading_rotates_the_fit(em_base, shift):
    (x, y, h, s), base = em_base
    rot = _fit(x, y, np.mod(h + shift + np.pi, TWO_PI) - np.pi, s)
    np.testing.assert_allclose(rot.weights, base.weights, atol=5e-3)
    assert circ(np.asarray(rot.means[..., 0]) - np.asarray(base.means[..., 0]) - shift).max() < 5e-3
    np.testing.assert_allclose(rot.means[..., 1], base.means[..., 1], atol=5e-3)
    np.testing.assert_allclose(rot.covs, base.covs, atol=2e-3, rtol=2e-2)


@EXPENSIVE
@given(st.lists(st.booleans(), min_size=3, max_size=3))
def test_headings_given_in_0_2pi_or_minus_pi_pi_give_the_same_map(em_base, which):
    """The same headings written in [0, 2π) instead of [-π, π) (per cell, chosen by hypothesis) fit the same map."""
    (x, y, h, s), base = em_base
    cell = np.floor(x / 5.0 + 0.5).astype(int)
    shifted = np.where(np.asarray(which)[cell] & (h < 0), h + TWO_PI, h)
    other = _fit(x, y, shifted, s)
    for a, b in ((other.weights, base.weights), (other.means, base.means), (other.covs, base.covs)):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-5, atol=1e-5)


EM_C, EM_N, EM_K, EM_STEPS = 2, 256, 3, 40


@jax.jit
def _em_step(values, mask, params, stats, prior):
    params = m_step(stats, params, prior)
    stats = sufficient_stats(values, mask, jnp.arange(EM_C), params, EM_C, windings=1)
    return params, stats, stats.loglik + log_prior(params, prior)


@jax.jit
def _em_stats(values, mask, params):
    return sufficient_stats(values, mask, jnp.arange(EM_C), params, EM_C, windings=1)


em_start = st.tuples(
    st.integers(0, 2**31 - 1),  # data seed
    st.lists(unit(0.0, TWO_PI), min_size=EM_K, max_size=EM_K),  # start μθ
    st.lists(unit(0.3, 2.0), min_size=EM_K, max_size=EM_K),  # start μρ
    unit(0.05, 1.5),  # start σθ
    unit(0.05, 0.5),  # start σρ
    unit(0.1, 1.0),  # spread of the data's headings
)


@FEW
@given(em_start)
def test_em_never_lowers_the_log_posterior(start):
    """From any start, each ECM iteration raises the log posterior, except where it prunes a component (pruning
    drops that component's prior terms: em.py says so)."""
    seed, mu_t, mu_r, sd_t, sd_r, spread = start
    rng = np.random.default_rng(seed)
    centre = rng.uniform(0, TWO_PI, (EM_C, 2))
    comp = rng.random((EM_C, EM_N)) < 0.7
    theta = np.where(comp, centre[:, :1], centre[:, 1:]) + spread * rng.normal(size=(EM_C, EM_N))
    rho = np.where(comp, 1.2, 0.7) + 0.15 * rng.normal(size=(EM_C, EM_N))
    values = jnp.asarray(np.stack([np.mod(theta, TWO_PI), rho], -1), jnp.float32)
    mask = jnp.ones((EM_C, EM_N), bool)
    prior = PriorArrays.of(Priors(n_components=EM_K))
    k = EM_K
    params = EMParams(
        weights=jnp.full((EM_C, k), 1.0 / k, jnp.float32),
        means=jnp.asarray(np.broadcast_to(np.stack([mu_t, mu_r], -1), (EM_C, k, 2)), jnp.float32),
        covs=jnp.asarray(np.broadcast_to(cov2(sd_t, sd_r, 0.0), (EM_C, k, 2, 2)), jnp.float32),
        alive=jnp.ones((EM_C, k), bool),
    )
    stats = _em_stats(values, mask, params)
    lps, alive = [], []
    for _ in range(EM_STEPS):
        params, stats, lp = _em_step(values, mask, params, stats, prior)
        lps.append(np.asarray(lp, np.float64))
        alive.append(np.asarray(params.alive).sum(-1))
    lps, alive = np.array(lps), np.array(alive)
    assert np.isfinite(lps).all()
    same = alive[1:] == alive[:-1]
    drop = lps[1:] - lps[:-1]
    # float32 sums over 256 observations: about 1e-6 relative
    tol = 3e-6 * np.abs(lps[1:]) + 2e-3
    assert (drop[same] >= -tol[same]).all(), (drop[same].min(), lps[:, 0], alive[:, 0])


# ------------------------------------------------------------------------------------------------ KL
def _one_location_map(w1, mean1, mean2, sd1, sd2):
    w = np.array([[w1, 1.0 - w1]])
    means = np.array([[mean1, mean2]])
    covs = np.array([[cov2(*sd1), cov2(*sd2)]])
    f32 = lambda a: jnp.asarray(a, jnp.float32)  # noqa: E731
    return CliffMap(centres=f32([[0.0, 0.0]]), weights=f32(w), means=f32(means), covs=f32(covs),
                    mask=jnp.ones((1, 2), bool), observation_ratio=f32([1.0]), motion_ratio=f32([1.0]),
                    counts=jnp.zeros(1, jnp.int32))


component = st.tuples(unit(0.0, TWO_PI), unit(0.2, 2.0))
spread = st.tuples(unit(0.05, 1.5), unit(0.05, 0.6), unit(-0.8, 0.8))
one_map = st.tuples(unit(0.05, 0.95), component, component, spread, spread)


@FEW
@given(one_map, one_map, st.integers(0, 2**31 - 1))
def test_kl_is_nonnegative_and_zero_for_the_same_map(p, q, seed):
    mp, mq = _one_location_map(*p), _one_location_map(*q)
    ds = kl_divergence(mp, mq, jax.random.key(seed), n_samples=2000)
    for v in ("kl_pq", "kl_qp"):
        value, se = float(ds[v].values[0]), float(ds[f"{v}_se"].values[0])
        assert math.isfinite(value) and value >= -4.0 * se - 1e-4, (v, value, se)
    same = kl_divergence(mp, mp, jax.random.key(seed), n_samples=2000)
    assert float(same["kl_pq"].values[0]) == 0.0 and float(same["kl_qp"].values[0]) == 0.0


# ------------------------------------------------------------------------------------------------ resampling
track = st.tuples(
    st.sampled_from([0.4, 0.5, 1.0, 2.5, 10.0, 30.0]),  # rate [Hz]
    st.sampled_from([0.0, 1234.56, 1.35104e9]),  # start time [s] (unix times are large)
    st.lists(st.integers(2, 40), min_size=1, max_size=4),  # points per person
    st.integers(0, 2**31 - 1),
)


@SOME
@given(track)
@example((10.0, 1.35104e9, [3], 0))  # heading moved by 1e-6 rad (t0 + k/hz rounding), before the fix
@example((30.0, 1.35104e9, [33], 0))  # last point dropped (dur·hz = 32 − 4e-6 floored to 31), before the fix
def test_resampling_a_track_at_its_own_rate_returns_it(spec):
    hz, t0, lengths, seed = spec
    rng = np.random.default_rng(seed)
    parts = []
    for p, n in enumerate(lengths):
        t = t0 + 7.0 * p + np.arange(n) / hz
        step = rng.normal(0, 1.0, (n, 2)) / hz
        xy = np.cumsum(step, 0) + rng.uniform(-50, 50, 2)
        parts.append(pd.DataFrame({"person_id": p + 1, "t": t, "x": xy[:, 0], "y": xy[:, 1],
                                   "speed": rng.uniform(0, 2, n), "heading": rng.uniform(-np.pi, np.pi, n)}))
    tr = Trajectories(pd.concat(parts, ignore_index=True))
    back = tr.resample(hz)
    a, b = tr.frame, back.frame
    assert len(a) == len(b) and (a["person_id"].to_numpy() == b["person_id"].to_numpy()).all()
    np.testing.assert_allclose(b["t"], a["t"], rtol=0, atol=1e-9 * max(1.0, abs(t0)))
    for c in ("x", "y", "speed"):
        np.testing.assert_allclose(b[c], a[c], rtol=0, atol=1e-6)
    assert circ(b["heading"].to_numpy() - a["heading"].to_numpy()).max() < 1e-6


# ------------------------------------------------------------------------------------------------ map CSV round trip
L_MAP, K_MAP = 4, 3
a_map = st.tuples(
    st.sampled_from([0.25, 0.5, 1.0, 2.0]),  # grid spacing [m]
    st.lists(st.integers(1, K_MAP), min_size=L_MAP, max_size=L_MAP),  # components per location
    # sd and correlation keep the smallest eigenvalue >= (1 - |corr|) * 0.03² > 1e-4, the readers' spread floor
    st.lists(st.tuples(st.floats(0.0, TWO_PI, exclude_max=True), unit(0.0, 3.0), unit(0.03, 2.0),
                       unit(0.03, 0.8), unit(-0.8, 0.8), unit(0.001, 1.0)), min_size=L_MAP * K_MAP,
             max_size=L_MAP * K_MAP),
    st.lists(st.tuples(unit(0.0, 1.0), unit(0.0, 1.0)), min_size=L_MAP, max_size=L_MAP),
    st.integers(-50, 50),
)


@SOME
@given(a_map)
@example((0.25, [1, 1, 1, 1], [(6.283185307179585, 0.0, 1.0, 0.5, 0.0, 1.0)] * (L_MAP * K_MAP),
          [(0.0, 0.0)] * L_MAP, 0))  # θ just below 2π was stored as float32 2π, before the fix
def test_csv_map_round_trip_is_exact_to_the_printed_precision(tmp_path_factory, spec):
    res, n_comp, comps, ratios, offset = spec
    rows = []
    for loc in range(L_MAP):
        x, y = (offset + loc % 2) * res, (offset + loc // 2) * res
        for j in range(n_comp[loc]):
            th, rho, sd_t, sd_r, corr, w = comps[loc * K_MAP + j]
            c = cov2(sd_t, sd_r, corr)
            rows.append((x, y, th, rho, c[0, 0], c[0, 1], c[1, 0], c[1, 1], w, *ratios[loc]))
    with warnings.catch_warnings():
        warnings.simplefilter("error", DataWarning)  # nothing here needs a repair
        cmap = CliffMap.from_table(pd.DataFrame(rows, columns=list(TABLE_COLUMNS)))
        theta = np.asarray(cmap.means[..., 0])
        assert (theta >= 0).all() and (theta < TWO_PI).all(), theta.max()
        path = tmp_path_factory.mktemp("roundtrip") / "map.csv"
        write_csv(cmap, path)
        back = read_csv(path)
    assert back.resolution == cmap.resolution == res
    for name in ("centres", "means", "covs", "mask", "observation_ratio", "motion_ratio"):
        np.testing.assert_array_equal(np.asarray(getattr(back, name)), np.asarray(getattr(cmap, name)), err_msg=name)
    # weights are renormalised on reading: float32 rounding of w / sum(w), 1 ulp
    np.testing.assert_allclose(np.asarray(back.weights), np.asarray(cmap.weights), rtol=2.5e-7, atol=0)


# ------------------------------------------------------------------------------------------------ rollouts
P_ROLL, S_ROLL, T_ROLL = 8, 4, 12
_GRID = np.array([(x, y) for x in range(3) for y in range(3)], np.float64)  # 3 x 3 locations, 1 m apart

roll_map = st.tuples(
    st.lists(unit(0.0, 1.0), min_size=18, max_size=18),  # weights (0 allowed: a location may sum to 0)
    st.lists(st.tuples(unit(-10.0, 10.0), unit(-1.0, 3.0)), min_size=18, max_size=18),  # means (θ unwrapped)
    st.lists(st.tuples(unit(-9.0, 1.5), unit(-9.0, 1.5), unit(0.0, np.pi)), min_size=18, max_size=18),  # log10 eig
    st.lists(st.sampled_from([0.0, 0.5, 1.0]), min_size=9, max_size=9),  # observation ratios (ties, zeros)
)
roll_people = st.tuples(
    st.lists(st.tuples(unit(-3.0, 5.0), unit(-3.0, 5.0)), min_size=P_ROLL, max_size=P_ROLL),  # start positions
    st.lists(unit(0.0, 5.0), min_size=P_ROLL, max_size=P_ROLL),  # speeds
    st.lists(unit(-10.0, 10.0), min_size=P_ROLL, max_size=P_ROLL),  # headings (unwrapped)
    unit(0.05, 2.0),  # dt
    st.one_of(unit(0.0, 20.0), st.just(math.inf)),  # beta
    st.integers(0, 2**31 - 1),
)


def _roll_cmap(weights, means, eig, ratios):
    w = np.asarray(weights).reshape(9, 2)
    covs = []
    for lo, hi, angle in eig:
        rot = np.array([[math.cos(angle), -math.sin(angle)], [math.sin(angle), math.cos(angle)]])
        covs.append(rot @ np.diag([10.0**lo, 10.0**hi]) @ rot.T)
    f32 = lambda a: jnp.asarray(a, jnp.float32)  # noqa: E731
    total = w.sum(1, keepdims=True)
    return CliffMap(centres=f32(_GRID), weights=f32(np.where(total > 0, w / np.where(total > 0, total, 1), 0)),
                    means=f32(np.asarray(means).reshape(9, 2, 2)), covs=f32(np.asarray(covs).reshape(9, 2, 2, 2)),
                    mask=jnp.ones((9, 2), bool), observation_ratio=f32(ratios), motion_ratio=f32(np.ones(9)),
                    counts=jnp.zeros(9, jnp.int32))


_ZERO_MAP = ([0.0] * 18, [(0.0, 0.0)] * 18, [(0.0, 0.0, 0.0)] * 18, [0.0] * 9)
_START = [(0.0, 0.0)] * 5 + [(0.0, 3.0)] + [(0.0, 0.0)] * 2


@SOME
@given(roll_map, roll_people)
@example(_ZERO_MAP, (_START, [0.0] * 8, [0.0] * 5 + [-2.220446049250313e-16, 0.0, 0.0], 1.0, math.inf, 0))
@example(_ZERO_MAP, (_START, [0.0] * 8, [0.0] * 5 + [-1.401298464324817e-45, 0.0, 0.0], 1.0, math.inf, 0))
def test_rollouts_never_give_nan_and_alive_only_turns_off(m, people):
    xy, speed, heading, dt, beta, seed = people
    cmap = _roll_cmap(*m)
    rmap = prepare_map(cmap, 1.0, "ratio")
    xy0 = jnp.asarray(xy, jnp.float32)
    out = rollout(jax.random.key(seed), xy0, jnp.asarray(speed, jnp.float32), jnp.asarray(heading, jnp.float32),
                  rmap, n_steps=T_ROLL, samples=S_ROLL, dt=float(dt), beta=float(beta))
    x, y, h, alive = (np.asarray(out[k]) for k in ("x", "y", "heading", "alive"))
    assert np.isfinite(x).all() and np.isfinite(y).all() and np.isfinite(h).all()
    assert ((h >= 0) & (h < TWO_PI)).all()
    assert (np.diff(alive.astype(np.int8), axis=-1) <= 0).all()
    d2 = ((_GRID[None] - np.asarray(xy, np.float32)[:, None]) ** 2).sum(-1)
    clear = (np.abs(d2 - 1.0) > 1e-4).all(1)  # float32 distances decide points on the 1 m circle either way
    start_in = (d2 < 1.0).any(1)
    np.testing.assert_array_equal(alive[clear, :, 0], np.repeat(start_in[clear, None], S_ROLL, 1))
    # once a rollout ends its recorded position stays where it was
    dead = ~alive[..., 1:]
    assert (x[..., 1:][dead] == np.broadcast_to(x[..., :-1], dead.shape)[dead]).all()
    assert np.abs(x[:, :, 0] - np.asarray(xy)[:, None, 0]).max() < 1e-5  # step 0 is the start position


@FEW
@given(roll_people)
def test_cvm_rollouts_are_finite_straight_lines(people):
    xy, speed, heading, dt, beta, seed = people
    out = rollout(jax.random.key(seed), jnp.asarray(xy, jnp.float32), jnp.asarray(speed, jnp.float32),
                  jnp.asarray(heading, jnp.float32), None, n_steps=T_ROLL, samples=1, dt=float(dt),
                  beta=float(beta))
    x, y, alive = (np.asarray(out[k])[:, 0] for k in ("x", "y", "alive"))
    assert alive.all() and np.isfinite(x).all() and np.isfinite(y).all()
    k = np.arange(T_ROLL)
    ex = np.asarray(xy)[:, :1] + np.asarray(speed)[:, None] * np.cos(np.asarray(heading))[:, None] * dt * k
    np.testing.assert_allclose(x, ex, atol=1e-4 * (1 + np.abs(ex)).max())


def test_headings_stay_below_two_pi_in_float32():
    """θ just below 2π, −2e-16 and a negative denormal: every place that wraps into [0, 2π) keeps float32 θ < 2π."""
    from bayes_cliff.angles import wrap_positive
    from bayes_cliff.maps.cells import empty_cells

    wrap_theta32 = wrap_positive  # the NumPy path
    from bayes_cliff.maps.em import to_cliffmap

    edge = np.array([TWO_PI - 1e-12, -2.220446049250313e-16, -1.401298464324817e-45, 0.0, 1.0])
    assert (wrap_theta32(edge).astype(np.float32) < TWO_PI).all() and (wrap_theta32(edge) >= 0).all()
    w32 = np.asarray(wrap_positive(jnp.asarray(edge, jnp.float32)))
    assert ((w32 >= 0) & (w32 < TWO_PI)).all()
    cells = empty_cells()._replace(centres=np.zeros((5, 2)), counts=np.ones(5, np.int64),
                                   observation_ratio=np.ones(5, np.float32), motion_ratio=np.ones(5, np.float32))
    params = EMParams(weights=np.ones((5, 1)), means=np.stack([edge, np.ones(5)], -1)[:, None],
                      covs=np.tile(np.eye(2), (5, 1, 1, 1)), alive=np.ones((5, 1), bool))
    theta = np.asarray(to_cliffmap(cells, params).means[..., 0])
    assert ((theta >= 0) & (theta < TWO_PI)).all(), theta
    post = CliffMap(centres=jnp.zeros((1, 2)), weights=jnp.ones((2, 1, 1)),
                    means=jnp.asarray([[[[TWO_PI - 1e-7, 1.0]]], [[[-1e-7, 1.0]]]], jnp.float32),
                    covs=jnp.tile(jnp.eye(2), (2, 1, 1, 1, 1)), mask=jnp.ones((2, 1, 1), bool),
                    observation_ratio=jnp.ones(1), motion_ratio=jnp.ones(1), counts=jnp.zeros(1, jnp.int32), n_draws=2)
    theta = np.asarray(post.posterior_mean().means[..., 0])
    assert ((theta >= 0) & (theta < TWO_PI)).all(), theta
