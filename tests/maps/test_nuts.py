"""NUTS on one cell: ArviZ DataTree layout, R-hat / ESS, no divergences, agreement with SVI; input checks."""

from __future__ import annotations

import arviz as az
import jax
import numpy as np
import pytest

from bayes_cliff.errors import SettingsError
from bayes_cliff.maps.nuts import fit_nuts
from tests.maps.conftest import PRIORS, component_stats


@pytest.fixture(scope="module")
def nuts(svi_problem):  # about 15 s with a warm compilation cache, 40 s cold
    cells, init, _, _ = svi_problem
    return fit_nuts(cells, [1], PRIORS, jax.random.key(3), num_warmup=200, num_samples=200, num_chains=2, init=init,
                    chain_method="vectorized")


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
    with pytest.raises(SettingsError, match="CellObservations or RaggedCells"):
        fit_nuts({"x": [0.0]}, [0], PRIORS, jax.random.key(0), init=init)
