"""SVI posterior maps: recovery of known SWGMMs, posterior sd shrinking with data, valid draws, the guides.

One SVI fit is compiled for the package (fixture ``svi_fitted`` in ``tests/maps/conftest.py``).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from bayes_cliff.errors import SettingsError
from bayes_cliff.maps.svi import fit_svi
from tests.maps.conftest import PRIORS, SIZES, component_stats

TWO_PI = 2 * np.pi


def test_posterior_map_shapes_and_validity(svi_fitted, svi_problem):
    post, info = svi_fitted
    cells = svi_problem[0]
    d, c, k = 400, len(SIZES), PRIORS.n_components
    assert post.n_draws == d and post.weights.shape == (d, c, k) and post.covs.shape == (d, c, k, 2, 2)
    w, mask = np.asarray(post.weights), np.asarray(post.mask)
    assert (mask == mask[:1]).all(), "the active slots are the same in every draw"
    assert (w[~mask] == 0).all() and (w >= 0).all()
    np.testing.assert_allclose(w.sum(-1), 1.0, atol=1e-5)
    theta = np.asarray(post.means[..., 0])
    assert (theta >= 0).all() and (theta < TWO_PI).all()
    covs = np.asarray(post.covs, np.float64)
    np.testing.assert_allclose(covs, np.swapaxes(covs, -1, -2), atol=1e-7)
    assert (np.linalg.eigvalsh(covs) > 0).all()
    assert np.isfinite(np.asarray(post.means)).all()
    np.testing.assert_array_equal(np.asarray(post.counts), SIZES)
    np.testing.assert_allclose(np.asarray(post.centres), cells.centres)
    assert np.isfinite(info.losses).all() and info.losses[-50:].mean() < info.losses[:50].mean()


def test_true_components_are_kept_and_empty_ones_dropped(svi_fitted, svi_problem):
    post, _ = svi_fitted
    true_mask = svi_problem[2][3]
    np.testing.assert_array_equal(np.asarray(post.mask[0]), true_mask)


def test_parameter_recovery_within_sampling_error(svi_fitted, svi_problem):
    """Posterior means sit within 4 standard errors (σ/√(w·n)) of the true parameters."""
    post, _ = svi_fitted
    w, means, covs, mask = svi_problem[2]
    th_mean, _, rho_mean, _, w_mean = component_stats(post)
    n_k = w * SIZES[:, None]
    se_t = np.sqrt(covs[..., 0, 0] / np.maximum(n_k, 1))
    se_r = np.sqrt(covs[..., 1, 1] / np.maximum(n_k, 1))
    d_theta = np.abs(np.angle(np.exp(1j * (th_mean - means[..., 0]))))
    assert (d_theta[mask] < 4 * se_t[mask] + 0.01).all(), (d_theta[mask], se_t[mask])
    assert (np.abs(rho_mean - means[..., 1])[mask] < 4 * se_r[mask] + 0.01).all()
    se_w = np.sqrt(w * (1 - w) / SIZES[:, None])
    assert (np.abs(w_mean - w)[mask] < 4 * se_w[mask] + 0.03).all(), (w_mean, w)


def test_posterior_sd_matches_sample_size(svi_fitted, svi_problem):
    """Posterior sd ≈ σ/√n_k and shrinks as 1/√n: 16× the data, a quarter of the sd."""
    post, _ = svi_fitted
    w, means, covs, mask = svi_problem[2]
    _, th_sd, _, rho_sd, _ = component_stats(post)
    n_k = w * SIZES[:, None]
    expect_t = np.sqrt(covs[..., 0, 0] / np.maximum(n_k, 1))
    expect_r = np.sqrt(covs[..., 1, 1] / np.maximum(n_k, 1))
    ratio = np.stack([th_sd / expect_t, rho_sd / expect_r])
    big = mask & (n_k >= 50)  # few observations: the sample's own spread may differ from σ by a lot
    assert ((ratio[:, big] > 0.7) & (ratio[:, big] < 1.4)).all(), ratio[:, big]
    assert ((ratio[:, mask] > 0.4) & (ratio[:, mask] < 2.0)).all(), ratio[:, mask]
    for small, big in ((0, 2), (3, 5)):
        shrink = th_sd[big, 0] / th_sd[small, 0]
        assert 0.15 < shrink < 0.4, shrink
        shrink = rho_sd[big, 0] / rho_sd[small, 0]
        assert 0.15 < shrink < 0.4, shrink


def test_posterior_mean_map_is_a_point_map(svi_fitted):
    post, _ = svi_fitted
    assert post.is_posterior and post.n_draws == 400
    pm = post.posterior_mean()
    assert pm.n_draws is None and not pm.is_posterior
    lp = pm.log_prob(jnp.array([0.05, 4.4]), jnp.array([1.2, 1.4]), jnp.array([2, 5]))
    assert np.isfinite(np.asarray(lp)).all()
    one = post.draw(3)
    assert one.n_draws is None and one.weights.shape == (6, 3)


def test_fit_svi_rejects_mismatched_init(svi_problem):
    cells, init, _, _ = svi_problem
    short = init.take(np.arange(3))
    with pytest.raises(SettingsError, match="locations"):
        fit_svi(cells, short, PRIORS, jax.random.key(0), steps=1)
    with pytest.raises(SettingsError, match="guide"):
        fit_svi(cells, init, PRIORS, jax.random.key(0), steps=1, guide="flow")


def test_cell_lowrank_guide_groups_each_cells_latents():
    """The per-cell low-rank guide's batch row c holds exactly cell c's unconstrained values (all sites)."""
    from functools import partial

    import numpyro
    from numpyro.infer import init_to_value

    from bayes_cliff.maps.model import sample_parameters
    from bayes_cliff.maps.svi import AutoCellLowRankNormal

    n_cells, k = 5, PRIORS.n_components

    def latent(theta_ref):
        sample_parameters(n_cells, PRIORS, theta_ref)

    w = np.tile([0.5, 0.3, 0.2], (n_cells, 1))
    cells_code = np.arange(n_cells, dtype=np.float32)
    values = {
        "weights": jnp.asarray(w, jnp.float32),
        "mu_theta_offset": jnp.tile(cells_code / 10, (k, 1)),  # offset = cell/10: unconstrained is monotone in it
        "mu_rho": jnp.tile(1.0 + cells_code, (k, 1)),
        "precision_tril": jnp.tile(jnp.eye(2), (k, n_cells, 1, 1)) * (1.0 + jnp.asarray(cells_code))[None, :, None,
                                                                                                     None],
    }
    guide = AutoCellLowRankNormal(partial(latent), init_loc_fn=init_to_value(values=values), rank=2)

    @jax.jit  # the prototype trace runs the model: compiled once beats op by op
    def setup(theta_ref):
        with numpyro.handlers.seed(rng_seed=0):
            guide._setup_prototype(theta_ref)
        return guide._init_latent

    init_latent = np.asarray(setup(jnp.zeros((n_cells, k))))
    assert guide._batch_event == (n_cells, (k - 1) + k + k + 3 * k)
    grouped = np.zeros(guide.latent_dim)
    grouped[guide._perm] = init_latent
    grouped = grouped.reshape(guide._batch_event)
    blocks, start = {}, 0
    for name, v in guide._init_locs.items():  # a row holds the sites one after another, each for its own cell
        size = int(np.prod(v.shape)) // n_cells
        blocks[name] = grouped[:, start:start + size]
        start += size
    assert np.allclose(blocks["weights"], blocks["weights"][:1])  # the same weights in every cell
    np.testing.assert_allclose(blocks["mu_rho"], np.log(1 + cells_code)[:, None].repeat(k, 1), rtol=1e-5)
    assert (np.diff(blocks["mu_theta_offset"], axis=0) > 0).all()
    tril = blocks["precision_tril"].reshape(n_cells, k, 3)  # (off-diagonal, log diagonal × 2)
    np.testing.assert_allclose(tril[..., 1:], np.log(1 + cells_code)[:, None, None].repeat(k, 1).repeat(2, 2),
                               rtol=1e-5, atol=1e-6)
    flat_back = grouped.reshape(-1)[guide._perm]
    np.testing.assert_allclose(flat_back, init_latent)
