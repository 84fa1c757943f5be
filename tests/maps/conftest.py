"""Fixtures shared by the posterior-map tests (SVI, NUTS, posterior): one known problem, one SVI fit per session."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from bayes_cliff.maps.cells import RaggedCells
from bayes_cliff.maps.cliffmap import CliffMap
from bayes_cliff.maps.posterior import centre_angles
from bayes_cliff.maps.priors import Priors
from bayes_cliff.maps.svi import fit_svi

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


@pytest.fixture(scope="package")
def svi_problem():
    """Six cells drawn from known SWGMMs (:func:`_truth`): (cells, EM-like start map, truth, observations)."""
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


@pytest.fixture(scope="package")
def svi_fitted(svi_problem):
    """One SVI fit of :func:`svi_problem`, compiled once for the package: (posterior map, SVIInfo)."""
    cells, init, _, _ = svi_problem
    post, info = fit_svi(cells, init, PRIORS, jax.random.key(0), steps=600, num_draws=400, progress=False,
                         return_info=True)
    return post, info


def component_stats(post):
    """Per (cell, component) over the draws: heading mean and sd (centred), speed mean and sd, mean weight."""
    theta = centre_angles(np.asarray(post.means[..., 0]), sample_axes=(0,))
    rho = np.asarray(post.means[..., 1])
    return theta.mean(0), theta.std(0), rho.mean(0), rho.std(0), np.asarray(post.weights).mean(0)
