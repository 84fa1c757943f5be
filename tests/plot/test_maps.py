"""The map figure: one arrow per drawn component, coloured by heading, over the background."""

from __future__ import annotations

import warnings

import matplotlib
import matplotlib.pyplot as plt
import numpy as np
import pytest

from bayes_cliff.errors import DataWarning
from bayes_cliff.plot import maps as plot
from bayes_cliff.plot import save_figure, style
from tests.conftest import need
from tests.plot.conftest import has_colour, png_pixels

TWO_PI = 2 * np.pi


def test_one_arrow_per_component_over_the_background(small_map, background, tmp_path):
    cmap, _ = small_map
    ax = plot.map(cmap, background=background)
    assert isinstance(ax, matplotlib.axes.Axes)
    assert len(ax.images) == 1 and ax.images[0].get_extent() == list(background.extent)
    quiver = ax.collections[0]
    assert len(quiver.get_offsets()) == 24  # 12 locations × 2 components
    assert "24 components" in ax.get_title()
    # colour = heading on the heading colour map; opacity grows with the weight (0.7 > 0.3)
    rgba = quiver.get_facecolors()
    heavy, light = rgba[:, 3] > 0.6, rgba[:, 3] < 0.6
    assert heavy.sum() == 12 and light.sum() == 12
    seam = style.heading_colormap()(0.05 / TWO_PI)  # every light component points at θ = 0.05 rad
    np.testing.assert_allclose(rgba[light, :3], np.tile(seam[:3], (12, 1)), atol=1e-6)
    path = tmp_path / "map.png"
    save_figure(ax.figure, path, dpi=60)
    pixels = png_pixels(path)
    assert pixels[..., :3].std() > 0.05 and has_colour(pixels, matplotlib.colors.to_hex(seam), tol=0.12)


def test_posterior_map_and_min_weight(small_map):
    _, post = small_map
    ax = plot.map(post, min_weight=0.5, key=False, title="posterior")
    assert len(ax.collections[0].get_offsets()) == 12 and ax.get_title() == "posterior"
    assert not ax.child_axes  # no heading key
    ax = plot.map(post)
    assert "posterior mean" in ax.get_title() and len(ax.child_axes) == 1


def test_map_on_given_axes_and_extent(small_map):
    cmap, _ = small_map
    fig, axes = plt.subplots(1, 2)
    ax = plot.map(cmap, ax=axes[1], extent=(0, 2, 0, 1), colormap="twilight")
    assert ax is axes[1] and ax.get_xlim() == (0, 2)
    assert not axes[0].collections


def test_heading_key_is_a_polar_inset(small_map):
    fig, ax = plt.subplots()
    key = plot.heading_key(ax)
    assert key.name == "polar" and [t.get_text() for t in key.get_xticklabels()] == ["E", "N", "W", "S"]


@pytest.mark.realdata
def test_published_atc_map_over_its_background(data_dir):
    from bayes_cliff.data.background import read_background
    from bayes_cliff.maps.io import read_csv

    path = need(data_dir / "atc" / "atc-20121024-cliff.csv")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DataWarning)  # the published map repairs a few covariances
        cmap = read_csv(path)
    bg = read_background(need(data_dir / "atc" / "atc-map.jpg"))
    ax = plot.map(cmap, background=bg)
    assert len(ax.collections[0].get_offsets()) > 2000
    assert ax.images[0].get_array().ndim == 2  # the colour floor plan drawn grey


def test_prior_only_slots_get_no_arrow(small_map):
    """Slots flagged prior-only (a posterior's empty slots) are mass, not flows: no arrow, not counted."""
    import dataclasses

    import jax.numpy as jnp

    _, post = small_map
    n = post.n_locations
    flagged = dataclasses.replace(post, prior_only=jnp.zeros((n, 2), bool).at[:, 1].set(True))
    ax = plot.map(flagged, min_weight=0.0)
    assert len(ax.collections[0].get_offsets()) == n and f"{n} components" in ax.get_title()
    plt.close(ax.figure)
