"""Relabelling posterior draws to reference components: label-switched chains, the seam, exact optimum, NaN."""

from __future__ import annotations

import itertools

import arviz as az
import numpy as np
import xarray as xr

from bayes_cliff.maps.relabel import apply_permutation, assignment_cost, relabel_permutation

REF_THETA = np.array([[0.02, 3.3, 1.6]])  # one cell, three components; the first on the 0/2π seam
REF_RHO = np.array([[1.2, 0.9, 1.5]])
REF_VAR = np.array([[[0.01, 0.004], [0.02, 0.004], [0.02, 0.004]]])


def _chains(rng, n_chains=2, n_draws=400):
    """(chain, draw, cell=1, K=3) draws around the reference components."""
    th = REF_THETA + 0.1 * rng.standard_normal((n_chains, n_draws, 1, 3))
    rho = REF_RHO + 0.06 * rng.standard_normal((n_chains, n_draws, 1, 3))
    return np.mod(th, 2 * np.pi), rho


def test_label_switched_chain_relabels_to_one_mode():
    rng = np.random.default_rng(0)
    th, rho = _chains(rng)
    # chain 1 switches components 0 and 1 for its second half, chain 0 sits in another labelling throughout
    sw = np.array([1, 0, 2])
    th[1, 200:], rho[1, 200:] = th[1, 200:][..., sw], rho[1, 200:][..., sw]
    th[0], rho[0] = th[0][..., [2, 0, 1]], rho[0][..., [2, 0, 1]]
    before = az.rhat(xr.Dataset({"rho": (("chain", "draw", "cell", "component"), rho)}))["rho"].values
    assert before.max() > 1.5
    perm, info = relabel_permutation(th, rho, REF_THETA, REF_RHO, REF_VAR)
    th2, rho2 = apply_permutation(th, perm, 3), apply_permutation(rho, perm, 3)
    after = az.rhat(xr.Dataset({"rho": (("chain", "draw", "cell", "component"), rho2)}))["rho"].values
    assert after.max() < 1.01
    np.testing.assert_allclose(rho2.mean((0, 1)), REF_RHO, atol=0.02)
    d = np.angle(np.exp(1j * (th2 - REF_THETA))).mean((0, 1))  # seam component: circular, not linear
    np.testing.assert_allclose(d, 0.0, atol=0.02)
    assert info.n_changed == 400 + 200 and info.n_nonfinite == 0


def test_enumeration_equals_hungarian_and_brute_force():
    rng = np.random.default_rng(1)
    th = rng.uniform(0, 2 * np.pi, (50, 4, 4))
    rho = rng.uniform(0.5, 2, (50, 4, 4))
    ref_t, ref_r = rng.uniform(0, 2 * np.pi, (4, 4)), rng.uniform(0.5, 2, (4, 4))
    var = rng.uniform(0.01, 0.2, (4, 4, 2))
    p1, _ = relabel_permutation(th, rho, ref_t, ref_r, var, method="enumerate")
    p2, _ = relabel_permutation(th, rho, ref_t, ref_r, var, method="hungarian")
    cost = assignment_cost(th, rho, ref_t, ref_r, var)
    total = lambda p: np.take_along_axis(cost, p[..., None, :], -2)[..., 0, :].sum(-1)  # noqa: E731
    np.testing.assert_allclose(total(p1), total(p2))
    best = min(cost[3, 2][list(p), range(4)].sum() for p in itertools.permutations(range(4)))
    np.testing.assert_allclose(total(p1)[3, 2], best)


def test_inactive_slots_stay_and_nonfinite_draws_are_counted():
    rng = np.random.default_rng(2)
    th, rho = _chains(rng, 1, 10)
    active = np.array([[True, True, False]])
    th[0, 3, 0, 0] = np.nan
    perm, info = relabel_permutation(th[..., [1, 0, 2]], rho[..., [1, 0, 2]], REF_THETA, REF_RHO, REF_VAR, active)
    assert (perm[..., 2] == 2).all()
    assert info.n_nonfinite == 1
    np.testing.assert_array_equal(perm[0, 3, 0], [0, 1, 2])  # left as it was
    np.testing.assert_array_equal(perm[0, 0, 0], [1, 0, 2])


# two overlapping components of one cell that differ in shape: a narrow one (σθ 0.1 rad, σρ 0.05 m/s) and a
# broad one (σθ 1 rad, σρ 0.2 m/s), means 0.1 rad apart
SWAP_REF_THETA, SWAP_REF_RHO = np.array([[1.0, 1.1]]), np.array([[1.2, 1.2]])
SWAP_REF_COV = np.array([[np.diag([0.01, 0.0025]), np.diag([1.0, 0.04])]])


def test_whole_component_cost_undoes_a_swap_of_shapes_that_means_cannot_see():
    # the draw holds the broad component in slot 0 and the narrow one in slot 1, each mean 0.02 rad from the
    # *other* reference component's mean
    th, rho = np.array([[1.02, 1.08]]), np.array([[1.2, 1.2]])
    covs = SWAP_REF_COV[:, ::-1]
    var = np.stack([SWAP_REF_COV[..., 0, 0], SWAP_REF_COV[..., 1, 1]], -1)
    # means only, by hand: identity 0.02²/0.01 + 0.02²/1 = 0.0404, swap 0.08²/0.01 + 0.08²/1 = 0.6464
    means = assignment_cost(th, rho, SWAP_REF_THETA, SWAP_REF_RHO, var)
    np.testing.assert_allclose(np.trace(means[0]), 0.0404)
    np.testing.assert_allclose(means[0, 1, 0] + means[0, 0, 1], 0.6464)
    perm, _ = relabel_permutation(th, rho, SWAP_REF_THETA, SWAP_REF_RHO, var, cost="means")
    np.testing.assert_array_equal(perm, [[0, 1]])  # the old cost keeps the swapped shapes
    # KL(N*_k ‖ N_j) by hand: identity 0.5 (0.01 + 0.0625 + 0.0004 − 2 + ln 1600) + 0.5 (100 + 16 + 0.04 − 2
    # − ln 1600); swap 0.5 (1 + 1 + 0.64 − 2) + 0.5 (1 + 1 + 0.0064 − 2) = 0.3232
    kl = assignment_cost(th, rho, SWAP_REF_THETA, SWAP_REF_RHO, var, covs=covs, ref_covs=SWAP_REF_COV)
    np.testing.assert_allclose(np.trace(kl[0]), 0.5 * (0.0729 - 2 + 116.04 - 2), rtol=1e-12)
    np.testing.assert_allclose(kl[0, 1, 0] + kl[0, 0, 1], 0.3232, rtol=1e-12)
    perm, info = relabel_permutation(th, rho, SWAP_REF_THETA, SWAP_REF_RHO, var, covs=covs, ref_covs=SWAP_REF_COV)
    np.testing.assert_array_equal(perm, [[1, 0]])  # the new cost puts the broad one back in slot 1
    assert info.n_changed == 1
    # with equal weights the weighted cost is half the KL plus a constant: the same choice
    w = np.full((1, 2), 0.5)
    wk = assignment_cost(th, rho, SWAP_REF_THETA, SWAP_REF_RHO, var, covs=covs, ref_covs=SWAP_REF_COV, weights=w,
                         ref_weights=w)
    np.testing.assert_allclose(wk, 0.5 * kl)


def test_weights_decide_between_components_of_equal_shape_and_mean():
    cov = np.array([[np.diag([0.04, 0.01])] * 2])
    th, rho, var = np.array([[2.0, 2.0]]), np.array([[1.0, 1.0]]), np.full((1, 2, 2), 0.02)
    kw = {"covs": cov, "ref_covs": cov, "ref_weights": np.array([[0.8, 0.2]])}
    perm, _ = relabel_permutation(th, rho, th, rho, var, weights=np.array([[0.25, 0.75]]), **kw)
    np.testing.assert_array_equal(perm, [[1, 0]])  # the 0.75 slot is the reference's 0.8 component
    perm, _ = relabel_permutation(th, rho, th, rho, var, weights=np.array([[0.75, 0.25]]), **kw)
    np.testing.assert_array_equal(perm, [[0, 1]])


def test_gaussian_kl_wraps_headings_and_matches_a_monte_carlo_estimate():
    from scipy.stats import multivariate_normal

    from bayes_cliff.maps.relabel import gaussian_kl

    m0, c0 = np.array([0.05, 1.0]), np.array([[0.02, 0.003], [0.003, 0.01]])
    m1, c1 = np.array([6.2, 1.1]), np.array([[0.05, -0.004], [-0.004, 0.02]])  # 6.2 rad is −0.083 across the seam
    x = np.random.default_rng(3).multivariate_normal(m0, c0, 200_000)
    unwrapped = m1 - np.array([2 * np.pi, 0.0])
    mc = (multivariate_normal(m0, c0).logpdf(x) - multivariate_normal(unwrapped, c1).logpdf(x)).mean()
    np.testing.assert_allclose(gaussian_kl(m0, c0, m1, c1), mc, rtol=0.02)
    np.testing.assert_allclose(gaussian_kl(m0, c0, m0, c0), 0.0, atol=1e-12)
