"""NUTS on one cell: ArviZ DataTree layout, R-hat / ESS, no divergences, agreement with SVI; the tempered
likelihood (exact potential; sd × 1/√s); size buckets; input checks."""

from __future__ import annotations

from typing import NamedTuple

import arviz as az
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from bayes_cliff.errors import SettingsError
from bayes_cliff.maps.nuts import fit_nuts, size_buckets, tempered_model
from tests.maps.conftest import PRIORS, component_stats


@pytest.fixture(scope="module")
def nuts(svi_problem):  # about 15 s with a warm compilation cache, 40 s cold
    cells, init, _, _ = svi_problem
    return fit_nuts(cells, [1], PRIORS, jax.random.key(3), num_warmup=200, num_samples=200, num_chains=2, init=init)


@pytest.mark.slow
def test_nuts_datatree_and_diagnostics(nuts, svi_fitted):
    dt = nuts
    post = dt["posterior"]
    assert post.sizes["chain"] == 2 and post.sizes["draw"] == 200 and post.sizes["cell"] == 1
    assert post["mu_theta"].dims[:4] == ("chain", "draw", "cell", "component")
    np.testing.assert_array_equal(dt["constant_data"]["active"].values, [[True, True, False]])
    rhat = az.rhat(dt, var_names=["mu_theta", "mu_rho", "weights"])
    ess = az.ess(dt, var_names=["mu_theta", "mu_rho"])
    active = [0, 1]
    assert float(rhat["mu_rho"].isel(component=active).max()) < 1.1
    assert float(rhat["mu_theta"].isel(component=active).max()) < 1.1
    assert float(ess["mu_rho"].isel(component=active).min()) > 50
    assert int(dt["sample_stats"]["diverging"].sum()) == 0
    # NUTS and SVI agree on the active components of that cell
    svi_post, _ = svi_fitted
    th_mean, th_sd, rho_mean, rho_sd, _ = component_stats(svi_post)
    nuts_theta = post["mu_theta"].isel(cell=0, component=active).values.reshape(-1, 2)
    nuts_rho = post["mu_rho"].isel(cell=0, component=active).values.reshape(-1, 2)
    assert (np.abs(np.angle(np.exp(1j * (nuts_theta.mean(0) - th_mean[1, :2])))) < 3 * th_sd[1, :2]).all()
    assert (np.abs(nuts_rho.mean(0) - rho_mean[1, :2]) < 3 * rho_sd[1, :2]).all()
    sd_ratio = np.r_[nuts_rho.std(0) / rho_sd[1, :2], nuts_theta.std(0) / th_sd[1, :2]]
    assert ((sd_ratio > 0.6) & (sd_ratio < 1.6)).all(), sd_ratio


def test_fit_nuts_checks_its_inputs(svi_problem):
    cells, init, _, _ = svi_problem
    with pytest.raises(SettingsError, match="key"):
        fit_nuts(cells, [1], PRIORS, None, init=init)
    with pytest.raises(SettingsError, match="slots"):
        fit_nuts(cells, [1], PRIORS, jax.random.key(0), init=init, slots="some")
    with pytest.raises(SettingsError, match="scale"):
        fit_nuts(cells, [1], PRIORS, jax.random.key(0), init=init, scale=[0.0])
    with pytest.raises(SettingsError, match="CellObservations or RaggedCells"):
        fit_nuts({"x": [0.0]}, [0], PRIORS, jax.random.key(0), init=init)


def test_tempered_potential_is_prior_plus_scaled_loglik(svi_problem):
    from numpyro.infer.util import log_density

    cells, init, _, _ = svi_problem
    from bayes_cliff.maps.posterior import init_values

    sub = cells.take([0, 3])
    padded = sub.padded()
    sites, ref, act = init_values(init.take([0, 3]), sub.counts, PRIORS)
    args = (padded.values, padded.mask, PRIORS)

    def parts(scale):
        lp, tr = log_density(tempered_model, args, {"theta_ref": ref, "slots": act, "scale": scale}, sites)
        return float(lp), np.asarray(tr["obs_loglik"]["fn"].log_factor)

    lp1, ll1 = parts(None)
    lp_s, ll_s = parts(np.array([0.25, 0.5], np.float32))
    np.testing.assert_allclose(ll_s, ll1 * [0.25, 0.5], rtol=1e-6)
    np.testing.assert_allclose(lp1 - lp_s, 0.75 * ll1[0] + 0.5 * ll1[1], rtol=1e-5)


def test_size_buckets():
    np.testing.assert_array_equal(size_buckets([1, 16, 17, 32, 33, 300, 1228]), [16, 16, 32, 32, 64, 512, 2048])


@pytest.mark.slow
def test_each_cell_is_its_own_chain_and_power_s_widens_by_one_over_sqrt_s(svi_problem):
    """The same one-component cell twice, likelihood powers 1 and 1/4: the same posterior mean, sd × 2."""
    cells, init, _, _ = svi_problem
    dt = fit_nuts(cells.take([4, 4]), [0, 1], PRIORS, jax.random.key(5), num_warmup=300, num_samples=400,
                  num_chains=2, init=init.take([4, 4]), scale=np.array([1.0, 0.25]))
    post = dt["posterior"]
    rho = post["mu_rho"].isel(component=0).values.reshape(-1, 2)
    theta = post["mu_theta"].isel(component=0).values.reshape(-1, 2)
    ratio = np.r_[rho.std(0)[1] / rho.std(0)[0], theta.std(0)[1] / theta.std(0)[0]]
    assert ((ratio > 1.7) & (ratio < 2.3)).all(), ratio
    assert abs(rho.mean(0)[1] - rho.mean(0)[0]) < 3 * rho.std(0)[1] / np.sqrt(200)
    np.testing.assert_allclose(dt["constant_data"]["scale"].values, [1.0, 0.25])
    assert float(az.rhat(dt, var_names=["mu_rho"])["mu_rho"].isel(component=0).max()) < 1.02


class _FakeState(NamedTuple):
    z: dict
    z_grad: dict
    potential_energy: jax.Array


def test_replica_swap_accepts_by_the_exchange_ratio():
    """Two groups × temperatures (1, 0.5) on U_β(x) = β x²/2: a pair swaps with probability
    min(1, exp((β0 − β1)(U(x0) − U(x1)))), and a swapped lane carries the partner's position, potential and
    gradient at its own temperature."""
    from bayes_cliff.maps.nuts import _Lanes, _swap

    def gen(values, mask, theta_ref, slots, scale):
        return lambda z: scale * 0.5 * jnp.sum(z["x"] ** 2)

    beta = jnp.array([1.0, 0.5, 1.0, 0.5])
    lanes = _Lanes(jnp.zeros((4, 1, 2)), jnp.zeros((4, 1), bool), jnp.zeros((4, 1)), jnp.ones((4, 1), bool), beta)
    x = jnp.array([[3.0], [0.0], [1.0], [2.0]])  # group 0: the cold lane sits higher: always swaps
    state = _FakeState({"x": x}, {"x": beta[:, None] * x}, 0.5 * beta * x[:, 0] ** 2)
    new, led = _swap(state, lanes, gen, 2, 0, jax.random.key(0))
    np.testing.assert_allclose(new.z["x"][:2, 0], [0.0, 3.0])
    np.testing.assert_allclose(new.potential_energy[:2], [0.0, 0.5 * 0.5 * 9.0])
    np.testing.assert_allclose(new.z_grad["x"][:2, 0], [0.0, 1.5])
    assert bool(led[0]) and not bool(led[1])  # lane 0 leads the pair (0, 1)
    # group 1: exp(0.5 (U(1) − U(2))) = exp(−0.75) = 0.472; the frequency over many keys
    keys = jax.random.split(jax.random.key(1), 4000)
    swaps = jax.vmap(lambda k: _swap(state, lanes, gen, 2, 0, k)[1][2])(keys)
    assert abs(float(swaps.mean()) - np.exp(-0.75)) < 0.03
    # parity 1 with two temperatures: no pair, nothing moves
    same, led = _swap(state, lanes, gen, 2, 1, jax.random.key(0))
    np.testing.assert_array_equal(same.z["x"], x)
    assert not bool(led.any())


@pytest.mark.slow
def test_replica_exchange_keeps_the_cold_posterior_thins_and_replaces_only_rerun_cells(svi_problem):
    from bayes_cliff.maps.nuts import _merge_cells

    cells, init, _, _ = svi_problem
    plain = fit_nuts(cells.take([4, 4]), [0, 1], PRIORS, jax.random.key(5), num_warmup=300, num_samples=400,
                     num_chains=2, init=init.take([4, 4]), scale=np.array([1.0, 0.25]))
    hot = fit_nuts(cells.take([4, 4]), [1], PRIORS, jax.random.key(6), num_warmup=300, num_samples=800,
                   num_chains=2, init=init.take([4, 4]), scale=np.array([0.25]), temperatures=(1.0, 0.5), thin=2)
    assert hot["posterior"].sizes["chain"] == 2 and hot["posterior"].attrs["temperatures"] == [1.0, 0.5]
    assert hot["posterior"].sizes["draw"] == 400 and hot["sample_stats"].sizes["draw"] == 400  # thinned by 2
    assert 0.2 < hot["posterior"].attrs["swap_accept"][0] <= 1.0
    sd = lambda dt, c: dt["posterior"]["mu_rho"].sel(cell=c).isel(component=0).values.std()  # noqa: E731
    assert 0.8 < sd(hot, 1) / sd(plain, 1) < 1.25  # β = 1 replica: the same (s = 1/4) posterior
    merged = _merge_cells(plain, hot, np.array([0, 1]))
    np.testing.assert_array_equal(merged["posterior"]["cell"].values, [0, 1])
    for group, var in (("posterior", "mu_rho"), ("sample_stats", "n_steps"), ("constant_data", "scale")):
        np.testing.assert_array_equal(merged[group][var].sel(cell=1).values, hot[group][var].sel(cell=1).values)
        np.testing.assert_array_equal(merged[group][var].sel(cell=0).values, plain[group][var].sel(cell=0).values)
