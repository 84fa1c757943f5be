"""The one background drawer: grey, row 0 at the top, the extent in metres."""

from __future__ import annotations

import matplotlib.pyplot as plt
import numpy as np

from bayes_cliff.plot.background import ALPHA, draw_background, grey


def test_grey_background_keeps_its_values_and_extent(background):
    fig, ax = plt.subplots()
    image = draw_background(ax, background)
    assert list(ax.images) == [image] and image.get_extent() == [-1.0, 4.0, -1.0, 3.0]
    assert image.origin == "upper" and image.get_cmap().name == "gray" and image.get_alpha() == ALPHA
    np.testing.assert_array_equal(image.get_array(), background.image)
    assert image.get_zorder() < 1  # under the data


def test_colour_background_is_drawn_grey(rgb_background):
    fig, ax = plt.subplots()
    image = draw_background(ax, rgb_background, alpha=0.3)
    data = np.asarray(image.get_array())
    assert data.ndim == 2 and image.get_alpha() == 0.3
    np.testing.assert_allclose(data, grey(rgb_background.image))
    np.testing.assert_allclose(grey(np.full((1, 1, 4), 200)), [[200.0]])  # RGBA: alpha ignored, luma of grey


def test_fit_sets_the_limits_and_no_background_draws_nothing(background):
    fig, ax = plt.subplots()
    assert draw_background(ax, None) is None and not ax.images
    draw_background(ax, background, fit=True)
    assert ax.get_xlim() == (-1.0, 4.0) and ax.get_ylim() == (-1.0, 3.0) and ax.get_aspect() == 1.0
