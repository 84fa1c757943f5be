"""The KL figure: one coloured square per shared cell, hatched squares for cells one map covers."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from matplotlib.collections import PatchCollection

from bayes_cliff.maps import kl
from bayes_cliff.maps.cliffmap import CliffMap
from bayes_cliff.plot.kl import cell_squares, heatmap
from bayes_cliff.plot.style import save_figure
from tests.plot.conftest import png_pixels


def _single(centres, rho):
    n = len(centres)
    return CliffMap(centres=jnp.asarray(centres, jnp.float32), weights=jnp.ones((n, 1), jnp.float32),
                    means=jnp.asarray([[1.0, r] for r in rho], jnp.float32)[:, None, :],
                    covs=jnp.tile(jnp.asarray([[0.04, 0.01], [0.01, 0.03]], jnp.float32), (n, 1, 1, 1)),
                    mask=jnp.ones((n, 1), bool), observation_ratio=jnp.ones(n, jnp.float32),
                    motion_ratio=jnp.ones(n, jnp.float32), counts=jnp.full(n, 10, jnp.int32))


@pytest.fixture(scope="module")
def divergence():
    p = _single([[0, 0], [1, 0], [2, 0]], [1.0, 1.0, 1.0])
    q = _single([[0, 0], [1, 0], [5, 0]], [1.2, 1.0, 1.0])
    return kl.kl_divergence(p, q, jax.random.key(0), n_samples=200)


def test_heatmap_squares_and_hatches(divergence, background, tmp_path):
    ax = heatmap(divergence, background=background)
    shared, hatched = [c for c in ax.collections if isinstance(c, PatchCollection)]
    assert len(shared.get_paths()) == 2 and len(hatched.get_paths()) == 2  # (2, 0) only in p, (5, 0) only in q
    assert hatched.get_hatch() == "///"
    np.testing.assert_allclose(shared.get_array(), divergence.kl_pq.values[divergence.coverage.values == "both"])
    assert shared.get_clim()[0] == 0 and shared.get_cmap().name == "YlOrRd"
    assert ax.images[0].get_extent() == list(background.extent) and ax.get_xlim() == (-1.0, 4.0)
    assert "over 2 shared cells" in ax.get_title()
    path = tmp_path / "kl.png"
    save_figure(ax.figure, path, dpi=60)
    assert png_pixels(path)[..., :3].std() > 0.05


def test_heatmap_without_background_frames_the_cells(divergence):
    ax = heatmap(divergence, "kl_sym", vmax=1.0, title="t")
    assert ax.get_title() == "t" and ax.get_xlim() == (-1.0, 6.0) and not ax.images
    assert ax.collections[0].get_clim() == (0.0, 1.0)


def test_cell_squares_have_the_resolution():
    import matplotlib.pyplot as plt

    _, ax = plt.subplots()
    pc = cell_squares(ax, [0.0, 2.0], [0.0, 1.0], [0.5, 1.5], 0.5)
    verts = pc.get_paths()[1].vertices
    assert verts[:, 0].min() == pytest.approx(1.75) and verts[:, 0].max() == pytest.approx(2.25)
    np.testing.assert_allclose(pc.get_array(), [0.5, 1.5])
