"""Fixtures of the figure tests: a small point map and its 5-draw posterior, a checkerboard background."""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np
import pytest

from bayes_cliff.data.background import Background
from bayes_cliff.maps.cliffmap import CliffMap

TWO_PI = 2 * np.pi


@pytest.fixture(scope="session")
def small_map():
    """A 4 × 3 grid, two components per location (one across the 0/2π seam), and a 5-draw posterior of it."""
    xs, ys = np.meshgrid(np.arange(4.0), np.arange(3.0))
    centres = np.stack([xs.ravel(), ys.ravel()], -1)
    n = len(centres)
    weights = np.tile([0.7, 0.3], (n, 1))
    theta = np.stack([np.linspace(0, TWO_PI, n, endpoint=False), np.full(n, 0.05)], -1)
    means = np.stack([theta, np.tile([1.2, 0.8], (n, 1))], -1)
    covs = np.tile(np.diag([0.1, 0.02]), (n, 2, 1, 1))
    f32 = lambda a: jnp.asarray(a, jnp.float32)  # noqa: E731
    cmap = CliffMap(centres=f32(centres), weights=f32(weights), means=f32(means), covs=f32(covs),
                    mask=jnp.ones((n, 2), bool), observation_ratio=jnp.ones(n), motion_ratio=jnp.ones(n),
                    counts=jnp.full(n, 50, jnp.int32))
    d = 5
    shift = jnp.linspace(-0.05, 0.05, d)[:, None, None]
    post = CliffMap(centres=cmap.centres, weights=jnp.tile(cmap.weights, (d, 1, 1)),
                    means=jnp.tile(cmap.means, (d, 1, 1, 1)).at[..., 1].add(shift),
                    covs=jnp.tile(cmap.covs, (d, 1, 1, 1, 1)), mask=jnp.ones((d, n, 2), bool),
                    observation_ratio=cmap.observation_ratio, motion_ratio=cmap.motion_ratio, counts=cmap.counts,
                    n_draws=d)
    return cmap, post


@pytest.fixture(scope="session")
def background():
    """A 60 × 80 grey checkerboard (values 150 and 230) over x in [-1, 4] m, y in [-1, 3] m."""
    yy, xx = np.mgrid[0:60, 0:80]
    image = ((xx // 10 + yy // 10) % 2 * 80 + 150).astype(np.uint8)
    return Background(image, (-1.0, 4.0, -1.0, 3.0))


@pytest.fixture(scope="session")
def rgb_background(background):
    """The checkerboard as a red-tinted RGB image (the drawer must show it grey)."""
    image = np.stack([background.image, background.image // 2, background.image // 3], -1).astype(np.uint8)
    return Background(image, background.extent)


def png_pixels(path):
    """RGBA pixels (floats in [0, 1]) of a saved PNG."""
    import matplotlib.image as mpimg

    return mpimg.imread(path)


def has_colour(pixels, hex_colour: str, tol: float = 0.06) -> bool:
    """Whether some pixel of ``pixels`` is within ``tol`` (per channel) of ``hex_colour``."""
    from matplotlib.colors import to_rgb

    rgb = np.asarray(to_rgb(hex_colour))
    return bool((np.abs(pixels[..., :3] - rgb).max(-1) < tol).any())


@pytest.fixture(autouse=True)
def _close_figures():
    import matplotlib.pyplot as plt

    yield
    plt.close("all")
