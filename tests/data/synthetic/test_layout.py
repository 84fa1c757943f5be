"""The floor plan: the built-in mall, convex-polygon helpers, the geometry key, the occupancy image."""

from __future__ import annotations

import numpy as np
import pytest

from bayes_cliff.data.background import Background
from bayes_cliff.data.synthetic import layout as lo
from bayes_cliff.errors import SettingsError

SQUARE = np.array([[0.0, 0.0], [2.0, 0.0], [2.0, 2.0], [0.0, 2.0]])  # counter-clockwise


def test_default_layout_points_are_inside_the_hall():
    plan = lo.default_layout()
    xmin, xmax, ymin, ymax = plan.bounds
    pts = lo.special_points(plan)
    assert pts.shape == (4 + 4 + 6, 2) and pts.dtype == np.float64
    assert ((pts[:, 0] > xmin) & (pts[:, 0] < xmax) & (pts[:, 1] > ymin) & (pts[:, 1] < ymax)).all()
    for i, poly in enumerate(plan.obstacles):
        assert not lo.inside(pts, lo.convex_ccw(poly, i)).any()


def test_convex_polygons():
    np.testing.assert_array_equal(lo.convex_ccw(SQUARE[::-1], 0), SQUARE[::-1][::-1])  # clockwise is reversed
    with pytest.raises(SettingsError, match="obstacle 3: polygon must be convex"):
        lo.convex_ccw(np.array([[0.0, 0.0], [2.0, 0.0], [1.0, 0.5], [2.0, 2.0], [0.0, 2.0]]), 3)
    with pytest.raises(SettingsError, match=r"obstacle 1: expected an \(n >= 3, 2\) array"):
        lo.convex_ccw(np.zeros((2, 2)), 1)
    np.testing.assert_allclose(lo.inflate(SQUARE, 0.5), SQUARE + np.array([[-0.5, -0.5], [0.5, -0.5], [0.5, 0.5],
                                                                            [-0.5, 0.5]]))
    pts = np.array([[1.0, 1.0], [2.0, 1.0], [3.0, 1.0], [1.9, 1.0]])
    np.testing.assert_array_equal(lo.inside(pts, SQUARE), [True, False, False, True])
    np.testing.assert_array_equal(lo.inside(pts, SQUARE, tol=0.2), [True, False, False, False])
    a = np.array([[-1.0, 1.0], [-1.0, 2.0], [-1.0, -1.0]])
    b = np.array([[3.0, 1.0], [3.0, 2.0], [3.0, 3.0]])  # through, along the top edge, diagonally through
    np.testing.assert_array_equal(lo.segments_hit(a, b, SQUARE), [True, False, True])
    d = lo.distance_to_walls(np.array([[1.0, 1.0], [3.0, 1.0], [1.0, 9.5]]), (SQUARE,), (-5.0, 5.0, -5.0, 10.0))
    np.testing.assert_allclose(d, [-1.0, 1.0, 0.5])  # negative inside an obstacle; the outer wall counts too


def test_layout_key_is_the_geometry():
    plan = lo.default_layout()
    same = plan._replace(name="copy", goals=plan.goals.copy())
    moved = plan._replace(goals=plan.goals + 0.5)
    assert lo.LayoutKey.of(plan) == lo.LayoutKey.of(same) and hash(lo.LayoutKey.of(plan)) == hash(lo.LayoutKey.of(same))
    assert lo.LayoutKey.of(plan) != lo.LayoutKey.of(moved)
    assert lo.LayoutKey.of(plan) != lo.LayoutKey.of(plan._replace(door_width=3.0))


def test_occupancy_image(scene):
    img, extent = scene.background
    assert isinstance(scene.background, Background)
    assert img.dtype == np.uint8 and img.shape == (300, 600) and extent == scene.layout.bounds

    def pixel(x, y):
        return img[int((extent[3] - y) / 0.1), int((x - extent[0]) / 0.1)]  # row 0 is the highest y

    assert pixel(30.0, 14.5) == 0  # kiosk
    assert pixel(10.0, 25.0) == 0  # a north shop
    assert pixel(18.5, 25.0) == 0 and pixel(18.5, 5.0) == 255  # the NW shop is wider than the SW one: not flipped
    assert pixel(10.0, 3.0) == 0  # a south shop
    assert pixel(30.0, 11.0) == 255 and pixel(12.0, 19.0) == 255  # concourse, a goal
    assert pixel(0.1, 15.0) == 255 and pixel(0.1, 20.0) == 0  # west door opening in the wall


def test_occupancy_is_cached_but_every_caller_gets_its_own_copy():
    first = lo.occupancy(pixel=0.5)
    hits = lo._rasterise.cache_info().hits
    first.image[:] = 7  # writable, and writing into it changes nothing else
    second = lo.occupancy(lo.default_layout(), pixel=0.5)
    assert lo._rasterise.cache_info().hits == hits + 1
    assert second.image.flags.writeable and second.image.shape == (60, 120)
    assert set(np.unique(second.image)) == {0, 255}
