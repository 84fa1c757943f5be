"""The rollout program: hand-worked steps, the reference quirks, masks, handlers, the loop twin, the grid index."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from numpyro import handlers
from numpyro.infer import Predictive

from bayes_cliff.loops.rollout import neighbours_dense, rollout_loop
from bayes_cliff.maps.cliffmap import CliffMap
from bayes_cliff.prediction.neighbours import GridIndex
from bayes_cliff.prediction.rollout import cliff_program, prepare_map, rollout, select_location

TINY = 1e-14  # covariance so small that sampling is deterministic to float32
#: every run below uses these shapes (people padded to P), so that tests share a few compilations
P, S, T, K = 2, 4, 8, 2


def make_map(rows) -> CliffMap:
    """rows per location: (x, y, observation_ratio, [(theta, rho, var_theta, var_rho, weight), ...]) (<= K comps)."""
    n = len(rows)
    weights, means, covs, mask = np.zeros((n, K)), np.zeros((n, K, 2)), np.tile(np.eye(2), (n, K, 1, 1)), np.zeros(
        (n, K), bool)
    for i, (_, _, _, comps) in enumerate(rows):
        for k, (t, r, vt, vr, w) in enumerate(comps):
            weights[i, k], means[i, k], covs[i, k], mask[i, k] = w, (t, r), np.diag([vt, vr]), True
    weights /= weights.sum(1, keepdims=True)
    f32 = lambda a: jnp.asarray(a, jnp.float32)  # noqa: E731
    return CliffMap(centres=f32([(x, y) for x, y, _, _ in rows]), weights=f32(weights), means=f32(means),
                    covs=f32(covs), mask=jnp.asarray(mask), observation_ratio=f32([o for _, _, o, _ in rows]),
                    motion_ratio=jnp.ones(n), counts=jnp.zeros(n, jnp.int32))


def run(cmap, xy0, speed0, heading0, *, radius_sq, beta=1.0, dt=1.0, key=0, select="ratio"):
    """Rollouts of up to P people x S samples x T steps (inputs padded to P people, outputs cut back)."""
    xy0, speed0, heading0 = np.atleast_2d(xy0), np.atleast_1d(speed0), np.atleast_1d(heading0)
    n = len(speed0)
    pad = lambda a: np.concatenate([a, np.repeat(a[-1:], P - n, 0)]).astype(np.float32)  # noqa: E731
    rmap = None if cmap is None else prepare_map(cmap, radius_sq, select)
    out = rollout(jax.random.key(key), pad(xy0), pad(speed0), pad(heading0), rmap, n_steps=T, samples=S, dt=dt,
                  beta=beta)
    return {k: np.asarray(v)[:n] for k, v in out.items()}


def north(ratio=1.0, x=0.0, y=0.0):
    """One location heading north (pi/2) at 1 m/s with (almost) no spread."""
    return (x, y, ratio, [(np.pi / 2, 1.0, TINY, TINY, 1.0)])


@pytest.fixture(scope="module")
def one_location():
    return make_map([north()])


@pytest.fixture(scope="module")
def field():
    # a 21 x 21 field of locations 1 m apart, all pointing along +x with tiny spread
    return make_map([(x, y, 0.5, [(0.0, 1.0, TINY, TINY, 1.0)]) for x in range(-10, 11) for y in range(-10, 11)])


def test_heading_converges_as_by_hand(one_location):
    # start at the origin heading east (0), speed 1 m/s, dt 1 s, beta 1, radius huge (always a neighbour)
    out = run(one_location, [[0.0, 0.0]], [1.0], [0.0], radius_sq=1e6)
    # step 1: delta = pi/2, lambda = exp(-(pi/2)^2) = 0.0848050, heading = atan2(lambda, 1 - lambda) = 0.0923994
    # step 2: delta = pi/2 - 0.0923994 = 1.4783969, lambda = exp(-delta^2) = 0.1124038,
    #         heading = atan2(0.1124038 + 0.8875962 sin 0.0923994, 0.8875962 cos 0.0923994) = 0.2164018
    # step 3: delta = 1.3543946, lambda = 0.1597117, heading = 0.3929017
    np.testing.assert_allclose(out["heading"][0, :, :3], [[0.0923994, 0.2164018, 0.3929017]] * S, atol=2e-6)
    # recorded positions are before moving: (0, 0), then (cos h1, sin h1), then + (cos h2, sin h2)
    np.testing.assert_allclose(out["x"][0, 0, :3], [0.0, 0.9957342, 1.9724106], atol=2e-6)
    np.testing.assert_allclose(out["y"][0, 0, :3], [0.0, 0.0922680, 0.3069847], atol=2e-6)
    assert out["alive"].all()
    assert abs(out["heading"][0, 0, -1] - np.pi / 2) < 0.6  # converging to the map's heading


def test_squared_radius_quirk():
    # reference: squared distance < r_s; default: distance < r_s (squared distance < r_s^2)
    cmap = make_map([north()])
    cases = [  # distance, r_s, neighbour in reference?, neighbour in default?
        (0.6, 0.5, True, False),  # 0.36 < 0.5, but 0.6 > 0.5
        (0.8, 0.5, False, False),  # 0.64 >= 0.5: the reference radius is sqrt(0.5) = 0.707 < 0.8
        (1.5, 2.0, False, True),  # 2.25 >= 2, but 1.5 < 2: for r_s > 1 the reference radius is smaller
        (0.9, 1.0, True, True),  # r_s = 1 (ATC): both agree
    ]
    for d, r_s, in_ref, in_default in cases:
        ref = run(cmap, [[d, 0.0]], [0.0], [0.0], radius_sq=r_s)
        new = run(cmap, [[d, 0.0]], [0.0], [0.0], radius_sq=r_s**2)
        assert bool(ref["alive"][0, 0, 0]) is in_ref, (d, r_s)
        assert bool(new["alive"][0, 0, 0]) is in_default, (d, r_s)


def test_highest_observation_ratio_and_its_ties():
    # location order (as CliffMap.from_table sorts them, and as the reference files list them): by (x, y)
    rows = [north(0.2, 0.0, 0.0), north(0.9, 0.0, 0.5), north(0.9, 0.5, 0.0), north(0.0, 5.0, 5.0),
            north(0.0, 5.5, 5.0)]
    cmap = make_map(rows)
    rmap = prepare_map(cmap, 1.0, "ratio")
    select = jax.jit(select_location)
    loc, found = select(rmap, jnp.array([[0.1, 0.1], [5.2, 5.0], [20.0, 20.0]]))
    centres = np.asarray(cmap.centres)
    # tie at 0.9 -> the first location (in location order) with the max: (0, 0.5)
    np.testing.assert_allclose(centres[int(loc[0])], [0.0, 0.5])
    # every neighbour has ratio 0 -> the reference's `not max_ratio` test keeps replacing: the last one
    np.testing.assert_allclose(centres[int(loc[1])], [5.5, 5.0])
    assert not bool(found[2]) and int(loc[2]) == cmap.n_locations
    near = prepare_map(cmap, 1.0, "nearest")
    loc, _ = select(near, jnp.array([[0.1, 0.05], [0.1, 0.05], [0.1, 0.05]]))
    np.testing.assert_allclose(centres[int(loc[0])], [0.0, 0.0])


def test_beta_infinite_is_cvm_exactly(field):
    xy0 = [[-3.0, 1.0], [2.0, -4.0]]
    speed, heading = [1.2, 0.7], [2.0, 4.0]
    cvm = run(None, xy0, speed, heading, radius_sq=1.0)
    for beta in (math.inf, 1e12):
        cl = run(field, xy0, speed, heading, radius_sq=1.0, beta=beta)
        alive = cl["alive"]
        assert alive[:, :, :4].all()
        np.testing.assert_array_equal(cl["x"][alive], cvm["x"][alive])
        np.testing.assert_array_equal(cl["y"][alive], cvm["y"][alive])
    # and beta = 0 follows the map at once (heading 0 from the first step)
    cl = run(field, xy0, speed, heading, radius_sq=1.0, beta=0.0)
    np.testing.assert_allclose(np.cos(cl["heading"][:, :, :3]), 1.0, atol=1e-6)


def test_empty_map_ends_every_rollout_at_step_one():
    out = run(CliffMap.empty(n_components=K), [[0.0, 0.0], [3.0, 4.0]], [1.0, 1.0], [0.0, 1.0], radius_sq=1.0)
    assert not out["alive"].any()
    assert np.isfinite(out["x"]).all() and np.isfinite(out["y"]).all()
    np.testing.assert_allclose(out["x"][1, :, :], 3.0)


def test_rollout_ends_outside_the_map_positions_frozen(field):
    # heading +x at 1 m/s from x = 8: the field ends at x = 10, radius 1 -> alive while x < 11
    out = run(field, [[8.0, 0.0]], [1.0], [0.0], radius_sq=1.0)
    np.testing.assert_array_equal(out["alive"][0, 0], [True] * 3 + [False] * 5)
    np.testing.assert_allclose(out["x"][0, 0], [8, 9, 10] + [10] * 5, atol=1e-5)


@pytest.fixture(scope="module")
def two_components():
    return make_map([(0.0, 0.0, 1.0, [(1.0, 1.0, 0.3, 0.05, 0.7), (2.5, 1.0, 0.1, 0.05, 0.3)])])


def test_same_key_same_predictions_and_keys_differ(two_components):
    a = run(two_components, [[0.0, 0.0]], [0.5], [0.0], radius_sq=100.0, key=3)
    b = run(two_components, [[0.0, 0.0]], [0.5], [0.0], radius_sq=100.0, key=3)
    c = run(two_components, [[0.0, 0.0]], [0.5], [0.0], radius_sq=100.0, key=4)
    for k in a:
        np.testing.assert_array_equal(a[k], b[k])
    assert not np.array_equal(a["x"], c["x"])


def test_trace_and_predictive_show_the_sites_and_condition_changes_them(one_location):
    rmap = prepare_map(one_location, 1e6)
    n = P * S
    args = (jnp.zeros((n, 2)), jnp.ones(n), jnp.zeros(n), jnp.zeros(n, jnp.int32), rmap)
    kw = dict(n_steps=T, dt=1.0, beta=1.0)
    kinds = {}

    def traced(key):
        tr = handlers.trace(handlers.seed(cliff_program, key)).get_trace(*args, **kw)
        kinds.update({k: (v["type"], type(getattr(v["fn"], "base_dist", v["fn"])).__name__) for k, v in tr.items()
                      if v["type"] == "sample"})
        return {k: v["value"] for k, v in tr.items()}

    shapes = jax.eval_shape(traced, jax.random.key(0))  # traces the program, compiles nothing
    assert kinds["component"] == ("sample", "CategoricalProbs")
    assert kinds["velocity"] == ("sample", "MultivariateNormal")  # masked where the rollout has ended
    assert shapes["component"].shape == (T, n) and shapes["velocity"].shape == (T, n, 2)
    pred = jax.eval_shape(lambda k: Predictive(cliff_program, num_samples=2)(k, *args, **kw), jax.random.key(1))
    assert pred["velocity"].shape == (2, T, n, 2) and pred["xy"].shape == (2, T, n, 2)
    # condition the velocity on theta_s = 3 pi / 4 (north-west) at every step instead of the map's pi/2 (north)
    west = jnp.broadcast_to(jnp.array([0.75 * np.pi, 1.0]), (T, n, 2))

    conditioned = jax.jit(lambda key: handlers.seed(handlers.condition(cliff_program, {"velocity": west}), key)(
        *args, **kw)[1])
    cond = np.asarray(conditioned(jax.random.key(2)))
    # delta = 3 pi / 4: lambda = exp(-5.5517) = 0.0038826, turn = atan2(lambda sin d, 1 - lambda + lambda cos d)
    d = 0.75 * np.pi
    lam = math.exp(-(d**2))
    h1 = math.atan2(lam * math.sin(d), 1 - lam + lam * math.cos(d))
    assert abs(h1 - 0.0027620) < 1e-6
    np.testing.assert_allclose(cond[0], h1, atol=1e-6)  # unconditioned, it is 0.0923994 (the map's north)
    assert (np.diff(cond, axis=0) > 0).all()  # and keeps turning toward 3 pi / 4


def test_posterior_draws_sample_s_uses_draw_s_mod_d(one_location):
    d = 2
    o = one_location
    means = jnp.stack([o.means, o.means.at[0, 0, 0].set(0.0)])  # draw 0 heads north, draw 1 east
    post = CliffMap(centres=o.centres, weights=jnp.stack([o.weights] * d), means=means, covs=jnp.stack([o.covs] * d),
                    mask=jnp.stack([o.mask] * d), observation_ratio=o.observation_ratio, motion_ratio=o.motion_ratio,
                    counts=o.counts, n_draws=d)
    out = run(post, [[0.0, 0.0]], [1.0], [np.pi / 4], radius_sq=1e6, beta=0.0)
    h = out["heading"][0, :, 0]  # beta 0: the heading jumps to the draw's theta at once
    np.testing.assert_allclose(h, [np.pi / 2, 0.0, np.pi / 2, 0.0], atol=1e-6)


def test_loop_twin_matches_in_a_deterministic_case(field):
    xy0, speed, heading = [[-2.0, 1.3], [0.5, -0.4]], [1.1, 0.6], [0.7, 2.8]
    kw = dict(dt=0.8, beta=1.5, radius_sq=1.0)
    jx = run(field, xy0, speed, heading, **kw)
    lp = rollout_loop(np.random.default_rng(0), xy0, speed, heading, field, n_steps=T, samples=S, **kw)
    np.testing.assert_array_equal(jx["alive"], lp["alive"])
    np.testing.assert_allclose(jx["x"], lp["x"], atol=1e-4)
    np.testing.assert_allclose(jx["y"], lp["y"], atol=1e-4)


def test_loop_twin_same_statistics(two_components):
    n = 50  # calls of P x S particles each
    jx = [run(two_components, [[0.0, 0.0]] * P, [1.0] * P, [0.0] * P, radius_sq=1e6, key=i) for i in range(n)]
    lp = rollout_loop(np.random.default_rng(1), [[0.0, 0.0]], [1.0], [0.0], two_components, n_steps=T,
                      samples=n * P * S, dt=1.0, beta=1.0, radius_sq=1e6)
    for c in ("x", "y"):
        a = np.concatenate([o[c][:, :, -1].ravel() for o in jx])
        b = lp[c][0, :, -1]
        se = math.hypot(a.std(), b.std()) / math.sqrt(len(b))
        assert abs(a.mean() - b.mean()) < 4 * se, c
        assert abs(a.std() / b.std() - 1) < 0.2, c


def test_grid_index_equals_brute_force():
    rng = np.random.default_rng(0)
    centres = rng.uniform(-20, 30, (300, 2))
    queries = rng.uniform(-25, 35, (2000, 2))
    query = jax.jit(GridIndex.query)
    for r in (0.7, 1.0, 3.0):
        idx = GridIndex.build(centres, r)
        cand, valid, _ = query(idx, jnp.asarray(centres, jnp.float32), jnp.asarray(queries, jnp.float32), r * r)
        got = np.zeros((len(queries), len(centres) + 1), bool)
        np.put_along_axis(got, np.asarray(cand), np.asarray(valid), axis=1)
        np.testing.assert_array_equal(got[:, :-1], neighbours_dense(centres, queries, r * r))
        assert idx.max_candidates < len(centres) / 3


def _shapes(jaxpr):
    for eqn in jaxpr.eqns:
        for v in eqn.outvars:
            yield tuple(getattr(v.aval, "shape", ()))
        for p in eqn.params.values():
            for sub in p if isinstance(p, tuple | list) else (p,):
                inner = getattr(sub, "jaxpr", None)
                if inner is not None:
                    yield from _shapes(getattr(inner, "jaxpr", inner))


def test_no_particles_by_locations_array(field):
    # 441 locations (padded to 512), 37 x 3 = 111 particles: no intermediate may have a particle axis and a
    # location axis (a dense distance matrix); the candidates per particle are the index's M columns
    rmap = prepare_map(field, 1.0)
    sizes = {field.n_locations, rmap.centres.shape[0]}
    xy0 = jnp.zeros((37, 2))
    f = lambda k: rollout(k, xy0, jnp.ones(37), jnp.zeros(37), rmap, n_steps=2, samples=3, dt=1.0, beta=1.0)  # noqa: E731
    shapes = list(_shapes(jax.make_jaxpr(f)(jax.random.key(0)).jaxpr))
    assert (111, rmap.index.max_candidates) in shapes
    assert not any(111 in s and sizes & set(s) for s in shapes)


def _lasting(**kw):
    from bayes_cliff.prediction.rollout import Lasting

    par = dict(speed_pull=jnp.float32(0.0), heading_sd=jnp.float32(0.0), speed_sd=jnp.float32(0.0),
               pace_sd=jnp.float32(0.0))
    return Lasting(**{**par, **kw})


def test_default_step_keeps_every_particle_on_the_map(field):
    # the field ends at x = 10: the reference step leaves it after ~6 steps from x = 5; the default step never does
    rmap = prepare_map(field, 1.0)
    xy0, sp, hd = (np.array([[5.0, 0.0]] * P, np.float32), np.ones(P, np.float32), np.zeros(P, np.float32))
    ref = rollout(jax.random.key(0), xy0, sp, hd, rmap, n_steps=T, samples=S, dt=1.0, beta=1.0)
    assert not np.asarray(ref["alive"])[:, :, -1].any()
    out = rollout(jax.random.key(0), xy0, sp, hd, rmap, n_steps=T, samples=S, dt=1.0, beta=1.0,
                  lasting=_lasting(heading_sd=jnp.float32(0.3)))
    assert np.asarray(out["alive"]).all()
    x, y = np.asarray(out["x"]), np.asarray(out["y"])
    d2 = neighbours_dense(field.centres, np.stack([x.ravel(), y.ravel()], -1), 1.0)
    assert d2.any(1).all()  # every recorded position has a map location within r_s


def test_default_step_without_noise_follows_the_field_exactly(field):
    # no noise, tiny map spread, heading already the map's: exactly x0 + k (until the map's edge is near)
    rmap = prepare_map(field, 1.0)
    xy0, sp, hd = (np.array([[-9.0, 0.0]] * P, np.float32), np.ones(P, np.float32), np.zeros(P, np.float32))
    out = rollout(jax.random.key(3), xy0, sp, hd, rmap, n_steps=T, samples=S, dt=1.0, beta=1.0,
                  lasting=_lasting())
    want = np.broadcast_to(-9.0 + np.arange(T), (P, S, T))
    np.testing.assert_allclose(np.asarray(out["x"]), want, atol=1e-4)
    np.testing.assert_allclose(np.asarray(out["y"]), 0.0, atol=1e-4)


def _loop_par(**kw):
    par = dict(speed_pull=0.0, heading_sd=0.0, speed_sd=0.0, pace_sd=0.0, search_sd=0.0, memory=0.0,
               component="responsibility", tries=4, resample=True)
    return {**par, **kw}


def _run_lasting(cmap, xy0, key, par):
    from bayes_cliff.prediction.rollout import Lasting

    static = ("component", "tries", "resample", "keep_speed", "followers")
    fl = {k: jnp.float32(v) for k, v in par.items() if k not in static}
    lasting = Lasting(**fl, **{k: par[k] for k in static if k in par})
    xy0 = np.asarray(xy0, np.float32)
    out = rollout(jax.random.key(key), xy0, np.ones(P, np.float32), np.zeros(P, np.float32), prepare_map(cmap, 1.0),
                  n_steps=T, samples=S, dt=1.0, beta=1.0, lasting=lasting)
    return {k: np.asarray(v) for k, v in out.items()}


def test_default_step_loop_twin_exact_without_noise(field):
    # noise off, tiny map spread: both versions walk +x, wait at the field's edge (x = 10) and never stop
    from bayes_cliff.loops.rollout import rollout_loop_lasting

    xy0 = [[5.0, 0.3], [-3.0, -2.0]]
    jx = _run_lasting(field, xy0, 0, _loop_par())
    lp = rollout_loop_lasting(np.random.default_rng(0), xy0, [1.0] * P, [0.0] * P, field, n_steps=T, samples=S,
                              dt=1.0, beta=1.0, radius_sq=1.0, par=_loop_par())
    for k in ("x", "y"):
        np.testing.assert_allclose(jx[k], lp[k], atol=1e-4)
    dh = jx["heading"] - lp["heading"]
    np.testing.assert_allclose(np.arctan2(np.sin(dh), np.cos(dh)), 0.0, atol=1e-4)  # 0 and 2π - 1e-7 agree
    np.testing.assert_array_equal(jx["alive"], lp["alive"])
    assert lp["alive"].all() and np.isclose(lp["x"][0, :, -1], 10.0).all()  # 5, 6, ..., 10, then waits


@pytest.mark.parametrize("extra", [{}, dict(keep_speed=True, resp_temp=2.0, blend_rate=0.4),
                                   dict(keep_speed=True, speed_pull=0.0, pace_mean=1.2, follow_share=0.5,
                                        follow_beta=0.0, followers=True)])
def test_default_step_loop_twin_same_statistics_with_noise(field, extra):
    # noise on, near the field's edge: tries, the search turn and resampling all act; compare final positions
    # (second case: resampled particles keep their own speed, flattened responsibilities, a per-second blend;
    # third: no speed pull, a pace bias, half the samples map followers resampled within their stratum)
    from bayes_cliff.loops.rollout import rollout_loop_lasting

    par = _loop_par(**{**dict(heading_sd=0.4, speed_sd=0.2, pace_sd=0.2, search_sd=0.8, speed_pull=0.1), **extra})
    n = 120 if "follow_share" in extra else 40  # the third case's lateral spread is heavy-tailed (edge searches)
    jx = [_run_lasting(field, [[6.0, 0.0]] * P, i, par) for i in range(n)]
    lp = rollout_loop_lasting(np.random.default_rng(1), [[6.0, 0.0]] * (n * P), [1.0] * (n * P), [0.0] * (n * P),
                              field, n_steps=T, samples=S, dt=1.0, beta=1.0, radius_sq=1.0, par=par)
    for c in ("x", "y"):
        a = np.concatenate([o[c][:, :, -1].ravel() for o in jx])
        b = lp[c][:, :, -1].ravel()
        se = math.hypot(a.std(), b.std()) / math.sqrt(len(b))
        assert abs(a.mean() - b.mean()) < 4 * se, c
        assert abs(a.std() / b.std() - 1) < 0.2, c


def test_default_step_on_a_one_location_map_waits_there_never_nan(one_location):
    # one location (north at 1 m/s): a person at it walks 1 m north and then has no further step on the map
    # (every try leaves r_s = 1 m), so every particle waits at the last on-map point; nothing is NaN
    par = _loop_par(heading_sd=0.2, speed_sd=0.1)
    out = _run_lasting(one_location, [[0.0, 0.0]] * P, 0, par)
    assert np.asarray(out["alive"]).all()
    for k in ("x", "y", "heading"):
        assert np.isfinite(out[k]).all()
    assert (np.hypot(out["x"], out["y"]) < 1.0).all()


def test_inverse_cdf_categorical_has_the_categorical_distribution_and_skips_zero_weights():
    # the default step's sampler (one uniform per draw instead of Gumbel-max's K): frequencies within 4 standard
    # errors of the probabilities, a weight-0 category (logit -inf, as padded components are) never drawn
    from bayes_cliff.prediction.rollout import InverseCdfCategorical

    p = np.array([0.2, 0.0, 0.5, 0.3])
    logits = jnp.log(jnp.asarray(p, jnp.float32))
    d = InverseCdfCategorical(logits=jnp.stack([logits, logits[::-1]]), validate_args=False)  # batch of 2
    n = 100_000
    x = np.asarray(jax.jit(lambda k: d.sample(k, (n,)))(jax.random.key(0)))
    assert x.shape == (n, 2) and x.dtype == np.int32
    for col, probs in ((0, p), (1, p[::-1])):
        freq = np.bincount(x[:, col], minlength=4) / n
        assert freq[probs == 0].sum() == 0
        np.testing.assert_array_less(np.abs(freq - probs), 4 * np.sqrt(probs * (1 - probs) / n) + 1e-12)
    np.testing.assert_allclose(np.asarray(d.log_prob(jnp.array([2, 1]))), np.log([0.5, 0.5]), rtol=1e-6)


def test_blend_rate_scales_the_blend_per_second_by_hand():
    # theta 0, theta_s pi/2, beta 1: lambda = exp(-(pi/2)^2) = 0.0848050; with rate 0.4 (a 0.4 s step of a blend
    # defined per second) lambda' = 1 - (1 - lambda)^0.4 = 0.0348263 and the heading atan2(l', 1 - l') = 0.0360673;
    # theta_s = 1 rad: lambda = 0.3678794, lambda' = 0.1676232, heading 0.1516528; rate 1 is the plain blend
    from bayes_cliff.prediction.rollout import blend_heading

    th = jnp.zeros(2)
    ts = jnp.array([np.pi / 2, 1.0], jnp.float32)
    h, lam = blend_heading(th, ts, 1.0, jnp.float32(0.4))
    np.testing.assert_allclose(np.asarray(lam), [0.0348263, 0.1676232], atol=1e-6)
    np.testing.assert_allclose(np.asarray(h), [0.0360673, 0.1516528], atol=1e-6)
    np.testing.assert_allclose(np.asarray(blend_heading(th, ts, 1.0, jnp.float32(1.0))[0]),
                               np.asarray(blend_heading(th, ts, 1.0)[0]), atol=1e-6)


def test_blend_rate_is_dt_over_blend_s_and_reference_ignores_it():
    from bayes_cliff.prediction.cliff import lasting_of
    from bayes_cliff.prediction.settings import MODES, resolve_settings

    assert float(lasting_of(resolve_settings("thor"), MODES["default"]).blend_rate) == pytest.approx(0.4)
    assert float(lasting_of(resolve_settings("atc-paper"), MODES["default"]).blend_rate) == pytest.approx(1.0)
    assert float(lasting_of(resolve_settings("thor", blend_s=0.0), MODES["default"]).blend_rate) == 1.0
    assert lasting_of(resolve_settings("thor"), MODES["reference"]) is None


@pytest.mark.parametrize("keep", [True, False])
def test_a_resampled_particle_keeps_its_own_speed_by_hand(field, keep):
    # two siblings heading +x without noise: particle 0 at the field's edge (x = 10) at 2 m/s has no step on the
    # map (x = 12), particle 1 at the origin at 1 m/s steps to x = 1; particle 0 takes particle 1's new position
    # and heading, and with keep_speed its own 2 m/s (else the sibling's 1 m/s)
    from bayes_cliff.prediction.rollout import lasting_step

    rmap = prepare_map(field, 1.0)
    pos = jnp.array([[10.0, 0.0], [0.0, 0.0]], jnp.float32)
    loc, found = select_location(rmap, pos)
    carry = (pos, pos, jnp.zeros(2), jnp.array([2.0, 1.0]), jnp.ones(2, bool), jnp.zeros((2, 2)), loc, found)
    par = _lasting(keep_speed=keep)
    step = lambda c: lasting_step(rmap, par, c, jnp.zeros(2, jnp.int32), dt=1.0, beta=1.0, samples=2)  # noqa: E731
    (nxt, _, heading, speed, alive, *_), _ = jax.jit(handlers.seed(step, 0))(carry)  # traced, as in a rollout
    np.testing.assert_allclose(np.asarray(nxt), [[1.0, 0.0], [1.0, 0.0]], atol=1e-5)
    np.testing.assert_allclose(np.asarray(speed), [2.0 if keep else 1.0, 1.0], atol=1e-5)
    assert np.asarray(alive).all()


def test_pace_mean_scales_the_start_speed_exactly(field):
    # no noise, the heading already the map's: a pace factor 1.25 walks 1.25 m per 1 s step from x = -9
    out = rollout(jax.random.key(0), np.array([[-9.0, 0.0]] * P, np.float32), np.ones(P, np.float32),
                  np.zeros(P, np.float32), prepare_map(field, 1.0), n_steps=T, samples=S, dt=1.0, beta=1.0,
                  lasting=_lasting(pace_mean=jnp.float32(1.25)))
    np.testing.assert_allclose(np.asarray(out["x"]), np.broadcast_to(-9.0 + 1.25 * np.arange(T), (P, S, T)), atol=1e-4)


def test_followers_are_the_last_samples_of_every_person_by_hand():
    # 2 people x 4 samples, follow_share 0.5: samples 2 and 3 of each person blend with follow_beta 0.25
    from bayes_cliff.prediction.rollout import particle_beta

    par = _lasting(follow_share=jnp.float32(0.5), follow_beta=jnp.float32(0.25))
    np.testing.assert_allclose(np.asarray(particle_beta(par, 1.0, 8, 4)), [1, 1, 0.25, 0.25] * 2)
    none = _lasting()  # follow_share 0: every particle uses beta
    np.testing.assert_allclose(np.asarray(particle_beta(none, 1.0, 8, 4)), 1.0)


def test_followers_resample_within_their_stratum_by_hand():
    # one person, 4 samples, samples 2-3 followers. Survivors 0 and 2: failing 1 (non-follower) must take 0 and
    # failing 3 (follower) must take 2; survivors 0 only: the follower 3 falls back to 0; every draw, 200 keys
    from bayes_cliff.prediction.rollout import _ancestors

    stratum = jnp.array([False, False, True, True])

    @jax.jit  # traced, as in a rollout (no eager argument validation of the -inf logits)
    def anc(stays, key):
        return handlers.seed(lambda: _ancestors(stays, 4, stratum), key)()[0]

    for key in range(200):
        a = np.asarray(anc(jnp.array([True, False, True, False]), jax.random.key(key)))
        assert a[1] == 0 and a[3] == 2 and a[0] in (0, 1) and a[2] in (2, 3)
        assert np.asarray(anc(jnp.array([True, False, False, False]), jax.random.key(key)))[3] == 0
