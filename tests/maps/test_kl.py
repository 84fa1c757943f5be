"""KL divergence between maps: closed-form case, KL(p‖p) = 0, seam invariance, coverage marks."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from bayes_cliff.maps import kl
from bayes_cliff.maps.cliffmap import CliffMap


def _single(centres, means, covs):
    """Map with one component per location."""
    n = len(centres)
    return CliffMap(
        centres=jnp.asarray(centres, jnp.float32),
        weights=jnp.ones((n, 1), jnp.float32),
        means=jnp.asarray(means, jnp.float32)[:, None, :],
        covs=jnp.asarray(covs, jnp.float32)[:, None],
        mask=jnp.ones((n, 1), bool),
        observation_ratio=jnp.ones(n, jnp.float32),
        motion_ratio=jnp.ones(n, jnp.float32),
        counts=jnp.full(n, 10, jnp.int32),
    )


def _gauss_kl(m1, s1, m2, s2):
    s2i = np.linalg.inv(s2)
    d = np.asarray(m2) - np.asarray(m1)
    return 0.5 * (np.trace(s2i @ s1) + d @ s2i @ d - 2 + np.log(np.linalg.det(s2) / np.linalg.det(s1)))


S1 = np.array([[0.04, 0.01], [0.01, 0.03]])
S2 = np.array([[0.09, -0.02], [-0.02, 0.05]])


def test_matches_closed_form_for_single_gaussians_without_wrap_mass():
    # σθ ≤ 0.3 rad around θ = 2 and 2.3: the wrapped tails beyond ±π carry < 1e-20 of the mass
    p = _single([[0, 0], [1, 0]], [[2.0, 1.2], [2.0, 1.2]], [S1, S1])
    q = _single([[0, 0], [1, 0]], [[2.3, 1.0], [2.0, 1.2]], [S2, S1])
    ds = kl.kl_divergence(p, q, jax.random.key(0), n_samples=20000)
    exact = _gauss_kl([2.0, 1.2], S1, [2.3, 1.0], S2)
    est, se = float(ds.kl_pq[0]), float(ds.kl_pq_se[0])
    assert abs(est - exact) < 4 * se + 1e-3, (est, exact, se)
    exact_qp = _gauss_kl([2.3, 1.0], S2, [2.0, 1.2], S1)
    assert abs(float(ds.kl_qp[0]) - exact_qp) < 4 * float(ds.kl_qp_se[0]) + 1e-3
    assert float(ds.kl_pq[1]) == 0.0  # identical cell
    np.testing.assert_allclose(float(ds.kl_sym[0]), float(ds.kl_pq[0] + ds.kl_qp[0]))


def test_kl_of_a_map_with_itself_is_zero_and_nonnegative_otherwise():
    p = _single([[0, 0], [1, 0], [2, 0]], [[0.1, 1.0], [3.0, 1.3], [6.2, 0.8]], [S1, S2, S1])
    ds = kl.kl_divergence(p, p, jax.random.key(1), n_samples=500)
    assert np.all(ds.kl_pq.values == 0.0) and np.all(ds.kl_sym.values == 0.0)
    q = dataclasses.replace(p, means=p.means.at[:, 0, 1].add(0.2))
    ds = kl.kl_divergence(p, q, jax.random.key(1), n_samples=4000)
    assert np.all(ds.kl_pq.values > -3 * ds.kl_pq_se.values)


def test_rotating_both_maps_onto_the_seam_leaves_kl_unchanged():
    p = _single([[0, 0]], [[3.0, 1.2]], [S2])
    q = _single([[0, 0]], [[3.5, 1.1]], [S1])

    def rot(m, a):
        return dataclasses.replace(m, means=m.means.at[..., 0].set(jnp.mod(m.means[..., 0] + a, 2 * np.pi)))

    base = kl.kl_divergence(p, q, jax.random.key(2), n_samples=20000)
    seam = kl.kl_divergence(rot(p, np.pi - 0.1), rot(q, np.pi - 0.1), jax.random.key(3), n_samples=20000)
    se = float(np.hypot(base.kl_pq_se[0], seam.kl_pq_se[0]))
    assert abs(float(base.kl_pq[0]) - float(seam.kl_pq[0])) < 4 * se


def test_cells_covered_by_one_map_are_marked_not_dropped():
    p = _single([[0, 0], [1, 0]], [[1.0, 1.0], [1.0, 1.0]], [S1, S1])
    q = _single([[1, 0], [5, 5]], [[1.0, 1.0], [1.0, 1.0]], [S1, S1])
    ds = kl.kl_divergence(p, q, jax.random.key(0), n_samples=100)
    cov = dict(zip(zip(ds.x.values, ds.y.values, strict=True), ds.coverage.values, strict=True))
    assert cov == {(1.0, 0.0): "both", (0.0, 0.0): "p_only", (5.0, 5.0): "q_only"}
    assert np.isnan(ds.kl_pq.values[ds.coverage.values != "both"]).all()
    assert ds.attrs["cells_both"] == 1


def test_too_few_samples_rejected():
    p = _single([[0, 0]], [[1.0, 1.0]], [S1])
    with pytest.raises(ValueError):
        kl.kl_divergence(p, p, jax.random.key(0), n_samples=1)


def _at(xs, ys=None):
    xs = np.asarray(xs, np.float64)
    ys = np.zeros_like(xs) if ys is None else np.asarray(ys, np.float64)
    n = len(xs)
    return _single(np.stack([xs, ys], -1), np.tile([1.0, 1.0], (n, 1)), np.tile(S1, (n, 1, 1)))


@pytest.mark.parametrize("a, b, tol, paired", [
    (0.4, 0.7, 0.5, True),  # 0.3 apart: within the tolerance (grid keys put them apart)
    (0.1, 0.4, 0.5, True),
    (0.5, 0.500001, 0.5, True),  # a rounding boundary between them (grid keys put them apart)
    (0.0, 0.6, 0.5, False),
    (0.0, 0.5, 0.5, True),  # exactly at the tolerance
])
def test_cells_pair_by_distance(a, b, tol, paired):
    both_p, both_q, only_p, only_q = kl.match_cells(_at([a]), _at([b]), tol=tol)
    assert (len(both_p) == 1) == paired and len(only_p) == len(only_q) == (0 if paired else 1)


def test_a_wide_tolerance_pairs_nearest_first_and_never_one_cell_twice():
    p = _at([0.0, 1.0, 2.0, 3.0])
    q = _at([0.9, 2.05, 5.0])
    both_p, both_q, only_p, only_q = kl.match_cells(p, q, tol=1.5)
    assert len(set(both_p)) == len(both_p) and len(set(both_q)) == len(both_q)
    assert dict(zip(both_p.tolist(), both_q.tolist(), strict=True)) == {1: 0, 2: 1}  # nearest first
    assert only_p.tolist() == [0, 3] and only_q.tolist() == [2]
    # a grid against itself shifted by a tenth: every cell pairs with its own neighbour, one-to-one
    xs, ys = np.meshgrid(np.arange(6.0), np.arange(5.0))
    g = _at(xs.ravel(), ys.ravel())
    h = _at(xs.ravel() + 0.1, ys.ravel() - 0.1)
    bp, bq, op, oq = kl.match_cells(g, h, tol=1.5)
    assert (bp == bq).all() and len(bp) == 30 and len(op) == len(oq) == 0


def test_prior_only_slots_are_left_out_of_the_kl():
    """KL compares the fitted flows (posterior means of the fitted components): a posterior map with prior-only
    slots gives the same KL as the map without them, and KL(p‖p) stays 0."""
    from tests.maps.test_posterior import prior_only_map

    post = prior_only_map()
    q = _single([[0.0, 0.0], [1.0, 0.0]], [[0.6, 1.1], [3.2, 1.2]], [S1, S2])
    key = jax.random.key(4)
    a, b = kl.kl_divergence(post, q, key, n_samples=500), kl.kl_divergence(post.fitted(), q, key, n_samples=500)
    np.testing.assert_allclose(a["kl_sym"].values, b["kl_sym"].values, rtol=1e-6)
    assert np.isfinite(a["kl_sym"].values).all()
    np.testing.assert_allclose(kl.kl_divergence(post, post, key, n_samples=200)["kl_sym"].values, 0.0, atol=1e-6)
