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
