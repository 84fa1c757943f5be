"""The single-cell figure: the density image (or cylinder), the components and the observations drawn."""

from __future__ import annotations

import numpy as np
import pytest
from matplotlib.collections import PathCollection, QuadMesh
from matplotlib.colors import to_rgb

from bayes_cliff.plot import cells as plot
from bayes_cliff.plot import save_figure, style
from tests.plot.conftest import png_pixels

TWO_PI = 2 * np.pi


@pytest.fixture(scope="module")
def data():
    rng = np.random.default_rng(0)
    return np.stack([np.mod(rng.normal(0.05, 0.3, 200), TWO_PI), rng.normal(0.8, 0.15, 200)], -1)


def test_heat_image_components_and_observations(small_map, data, tmp_path):
    cmap, _ = small_map
    ax = plot.cell(cmap, 3, data=data, resolution=(61, 41))
    assert "location 3 at (3.0, 0.0) m, 200 observations" in ax.get_title()
    mesh = [c for c in ax.collections if isinstance(c, QuadMesh)]
    assert len(mesh) == 1 and mesh[0].get_array().shape == (41, 61)
    points = [c for c in ax.collections if isinstance(c, PathCollection)][0]
    shown = (data[:, 1] <= ax.get_ylim()[1]).sum()
    assert len(points.get_offsets()) == shown
    np.testing.assert_allclose(points.get_facecolors()[0, :3], to_rgb(style.COLORS["observations_on_dark"]))
    crosses = [line for line in ax.lines if line.get_marker() == "+"]
    assert len(crosses) == 2 and sorted(t.get_text() for t in ax.texts) == ["w = 0.30", "w = 0.70"]
    path = tmp_path / "cell.png"
    save_figure(ax.figure, path, dpi=60)
    assert png_pixels(path)[..., :3].std() > 0.05


def test_posterior_cell_is_the_mean_density(small_map):
    cmap, post = small_map
    ax = plot.cell(post, 3, resolution=(61, 41), rho_max=2.0)
    dens = ax.collections[0].get_array().reshape(41, 61)
    tt, rr = np.meshgrid(np.linspace(0, TWO_PI, 61), np.linspace(0, 2.0, 41))
    np.testing.assert_allclose(dens, plot.cell_density(post, 3, tt, rr), rtol=1e-6)
    assert ax.get_ylim() == (0, 2.0) and "observations" not in ax.get_title()


def test_cylinder(small_map, data):
    cmap, _ = small_map
    ax = plot.cell(cmap, 3, data=data, kind="cylinder", resolution=(61, 41))
    assert ax.name == "3d" and "cylinder" in ax.get_title()
    points = [c for c in ax.collections if isinstance(c, PathCollection)]
    assert len(points) == 1 and 0 < len(points[0].get_offsets()) < 200  # only the front side
    assert {t.get_text() for t in ax.texts} <= {"E", "N", "W", "S"} and len(ax.texts) >= 2


def test_cell_density_integrates_to_one(small_map):
    cmap, post = small_map
    theta = np.linspace(0, TWO_PI, 241, endpoint=False) + np.pi / 241
    rho = np.linspace(-1.0, 3.5, 301)
    tt, rr = np.meshgrid(theta, rho)
    for m in (cmap, post):
        dens = plot.cell_density(m, 5, tt, rr)
        assert dens.sum() * (theta[1] - theta[0]) * (rho[1] - rho[0]) == pytest.approx(1.0, abs=0.01)


def test_cell_rejects_unknown_kind_and_bad_data(small_map):
    with pytest.raises(ValueError, match="kind"):
        plot.cell(small_map[0], 0, kind="polar")
    with pytest.raises(ValueError, match=r"\(N, 2\)"):
        plot.cell(small_map[0], 0, data=np.zeros((3, 3)))


def test_prior_only_slots_are_density_without_a_cross(small_map):
    """A prior-only slot's mass is in the cell's predictive density (and its share in the title), but only the
    fitted components get a cross."""
    import dataclasses

    import jax.numpy as jnp

    _, post = small_map
    flagged = dataclasses.replace(post, prior_only=jnp.zeros((post.n_locations, 2), bool).at[:, 1].set(True))
    ax = plot.cell(flagged, 3, resolution=(61, 41), rho_max=2.0)
    tt, rr = np.meshgrid(np.linspace(0, TWO_PI, 61), np.linspace(0, 2.0, 41))
    np.testing.assert_allclose(ax.collections[0].get_array().reshape(41, 61), plot.cell_density(post, 3, tt, rr),
                               rtol=1e-6)
    crosses = [line for line in ax.lines if line.get_marker() == "+"]
    assert len(crosses) == 1 and [t.get_text() for t in ax.texts] == ["w = 1.00"]
    assert "prior-only mass 0.30" in ax.get_title()
    assert plot.prior_only_share(post, 3) == 0.0
