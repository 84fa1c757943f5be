"""SVI (and NUTS) posterior maps: recovery of known SWGMMs, posterior sd shrinking with data, valid draws, ArviZ.

One SVI fit is compiled for the module (fixture ``fitted``); NUTS runs once on one cell (fixture ``nuts``).
"""

from __future__ import annotations

import dataclasses

import arviz as az
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from bayes_cliff.maps.cells import RaggedCells
from bayes_cliff.maps.cliffmap import CliffMap
from bayes_cliff.maps.priors import Priors
from bayes_cliff.maps.svi import centre_angles, fit_nuts, fit_svi, posterior_datatree

TWO_PI = 2 * np.pi
SIZES = np.array([40, 160, 640, 40, 160, 640])
PRIORS = Priors()


def _cov(s_t, s_r, corr):
    return np.array([[s_t**2, corr * s_t * s_r], [corr * s_t * s_r, s_r**2]])


def _truth():
    """Cells 0-2: two components (one across the 0/2π seam); cells 3-5: one component. K = 3 slots."""
    c, k = len(SIZES), PRIORS.n_components
    w = np.zeros((c, k))
    means = np.zeros((c, k, 2))
    covs = np.tile(np.eye(2), (c, k, 1, 1))
    for i in range(3):
        w[i, :2] = [0.65, 0.35]
        means[i, :2] = [[0.05, 1.2], [3.3, 0.9]]
        covs[i, :2] = [_cov(0.25, 0.15, 0.3), _cov(0.4, 0.2, -0.2)]
    for i in range(3, 6):
        w[i, 0] = 1.0
        means[i, 0] = [4.4, 1.4]
        covs[i, 0] = _cov(0.2, 0.1, 0.0)
    return w, means, covs, w > 0


@pytest.fixture(scope="module")
def problem():
    w, means, covs, mask = _truth()
    rng = np.random.default_rng(42)
    vals = []
    for i, n in enumerate(SIZES):  # draw the SWGMM with numpy: component, normal, wrap θ
        comp = rng.choice(len(w[i]), size=n, p=w[i])
        x = np.stack([rng.multivariate_normal(means[i, k], covs[i, k]) for k in comp])
        x[:, 0] = np.mod(x[:, 0], TWO_PI)
        vals.append(x.astype(np.float32))
    cells = RaggedCells(centres=np.stack([np.arange(6.0), np.zeros(6)], -1), values=np.concatenate(vals),
                        offsets=np.r_[0, np.cumsum(SIZES)], counts=SIZES, observation_ratio=SIZES / SIZES.max(),
                        motion_ratio=np.ones(6, np.float32), resolution=1.0, radius=1.0)
    # an "EM" start near (not at) the truth, pruned slots masked out
    f32 = lambda a: jnp.asarray(a, jnp.float32)  # noqa: E731
    init_means = means + np.array([0.06, -0.04])
    init_means[..., 0] = np.mod(init_means[..., 0], TWO_PI)
    init_w = np.where(mask, w + np.array([-0.05, 0.05, 0.0]), 0.0)
    init = CliffMap(centres=f32(cells.centres), weights=f32(init_w / init_w.sum(1, keepdims=True)),
                    means=f32(np.where(mask[..., None], init_means, 0.0)),
                    covs=f32(covs * 1.2), mask=jnp.asarray(mask), observation_ratio=f32(cells.observation_ratio),
                    motion_ratio=f32(cells.motion_ratio), counts=jnp.asarray(SIZES, jnp.int32))
    return cells, init, (w, means, covs, mask), vals


@pytest.fixture(scope="module")
def fitted(problem):
    cells, init, _, _ = problem
    post, info = fit_svi(cells, init, PRIORS, jax.random.key(0), steps=600, num_draws=400, progress=False,
                         return_info=True)
    return post, info


def test_posterior_map_shapes_and_validity(fitted, problem):
    post, info = fitted
    cells = problem[0]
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


def test_true_components_are_kept_and_empty_ones_dropped(fitted, problem):
    post, _ = fitted
    true_mask = problem[2][3]
    np.testing.assert_array_equal(np.asarray(post.mask[0]), true_mask)


def _component_stats(post):
    theta = centre_angles(np.asarray(post.means[..., 0]), sample_axes=(0,))
    rho = np.asarray(post.means[..., 1])
    return theta.mean(0), theta.std(0), rho.mean(0), rho.std(0), np.asarray(post.weights).mean(0)


def test_parameter_recovery_within_sampling_error(fitted, problem):
    """Posterior means sit within 4 standard errors (σ/√(w·n)) of the true parameters."""
    post, _ = fitted
    w, means, covs, mask = problem[2]
    th_mean, _, rho_mean, _, w_mean = _component_stats(post)
    n_k = w * SIZES[:, None]
    se_t = np.sqrt(covs[..., 0, 0] / np.maximum(n_k, 1))
    se_r = np.sqrt(covs[..., 1, 1] / np.maximum(n_k, 1))
    d_theta = np.abs(np.angle(np.exp(1j * (th_mean - means[..., 0]))))
    assert (d_theta[mask] < 4 * se_t[mask] + 0.01).all(), (d_theta[mask], se_t[mask])
    assert (np.abs(rho_mean - means[..., 1])[mask] < 4 * se_r[mask] + 0.01).all()
    se_w = np.sqrt(w * (1 - w) / SIZES[:, None])
    assert (np.abs(w_mean - w)[mask] < 4 * se_w[mask] + 0.03).all(), (w_mean, w)


def test_posterior_sd_matches_sample_size(fitted, problem):
    """Posterior sd ≈ σ/√n_k and shrinks as 1/√n: 16× the data, a quarter of the sd."""
    post, _ = fitted
    w, means, covs, mask = problem[2]
    _, th_sd, _, rho_sd, _ = _component_stats(post)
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


def test_posterior_datatree_for_arviz(fitted, problem):
    post, _ = fitted
    dt = posterior_datatree(post)
    p = dt["posterior"]
    assert dict(p.sizes) == {"chain": 1, "draw": 400, "cell": 6, "component": 3, "var": 2, "var2": 2}
    summary = az.summary(dt, var_names=["theta", "rho", "weight"], kind="stats")
    assert len(summary) == 3 * 6 * 3 and np.isfinite(summary["mean"].astype(float)).all()
    # the seam: cell 0's first component sits at 0.05 rad; a linear mean of wrapped draws would be near π
    theta0 = float(p["theta"].sel(cell=0, component=0).mean())
    assert abs(np.angle(np.exp(1j * (theta0 - 0.05)))) < 0.1 and abs(theta0 - 0.05) < 0.1
    assert "active" in dt["constant_data"]


def test_posterior_mean_map_is_a_point_map(fitted):
    post, _ = fitted
    pm = post.posterior_mean()
    assert pm.n_draws is None
    lp = pm.log_prob(jnp.array([0.05, 4.4]), jnp.array([1.2, 1.4]), jnp.array([2, 5]))
    assert np.isfinite(np.asarray(lp)).all()
    one = post.draw(3)
    assert one.n_draws is None and one.weights.shape == (6, 3)


@pytest.fixture(scope="module")
def nuts(problem):  # about 15 s with a warm compilation cache, 40 s cold
    cells, init, _, _ = problem
    return fit_nuts(cells, [1], PRIORS, jax.random.key(3), num_warmup=200, num_samples=200, num_chains=2, init=init,
                    chain_method="vectorized")


@pytest.mark.slow
def test_nuts_datatree_and_diagnostics(nuts, fitted):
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
    svi_post, _ = fitted
    th_mean, th_sd, rho_mean, rho_sd, _ = _component_stats(svi_post)
    nuts_theta = post["mu_theta"].isel(cell=0, component=active).values.reshape(-1, 2)
    nuts_rho = post["mu_rho"].isel(cell=0, component=active).values.reshape(-1, 2)
    assert (np.abs(np.angle(np.exp(1j * (nuts_theta.mean(0) - th_mean[1, :2])))) < 3 * th_sd[1, :2]).all()
    assert (np.abs(nuts_rho.mean(0) - rho_mean[1, :2]) < 3 * rho_sd[1, :2]).all()
    sd_ratio = np.r_[nuts_rho.std(0) / rho_sd[1, :2], nuts_theta.std(0) / th_sd[1, :2]]
    assert ((sd_ratio > 0.6) & (sd_ratio < 1.6)).all(), sd_ratio


def test_fit_svi_rejects_mismatched_init(problem):
    from bayes_cliff.errors import SettingsError

    cells, init, _, _ = problem
    short = dataclasses.replace(init, centres=init.centres[:3], weights=init.weights[:3], means=init.means[:3],
                                covs=init.covs[:3], mask=init.mask[:3], observation_ratio=init.observation_ratio[:3],
                                motion_ratio=init.motion_ratio[:3], counts=init.counts[:3])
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
