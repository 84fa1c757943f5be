"""analysis.spread_bound: the widening around the cloud's centroid, worked by hand."""

from __future__ import annotations

import numpy as np

from analysis.spread_bound import widened
from bayes_cliff.prediction.predictions import Predictions


def _pred(x, y):
    x, y = np.asarray(x, np.float32)[None], np.asarray(y, np.float32)[None]  # (1 person, S, T)
    return Predictions.from_arrays([7], np.zeros((1, x.shape[2])), x, y, np.ones(x.shape, bool), "default")


def test_widening_scales_along_and_across_the_start_to_centroid_direction():
    """Start at the origin, two samples at step 1: (4, 1) and (4, -1), centroid (4, 0), so along = x, across = y.
    k_along 2 leaves them (they differ only across); k_across 3 moves them to (4, ±3); a third sample pair along the
    track, (3, 0) and (5, 0), goes to (2, 0) and (6, 0) with k_along 2 and stays with k_across 3."""
    p = _pred([[0, 4], [0, 4]], [[0, 1], [0, -1]])
    a = widened(p, 2.0, 1.0).ds
    np.testing.assert_allclose(a.x.values[0, :, 1], [4, 4], atol=1e-6)
    np.testing.assert_allclose(a.y.values[0, :, 1], [1, -1], atol=1e-6)
    b = widened(p, 1.0, 3.0).ds
    np.testing.assert_allclose(b.y.values[0, :, 1], [3, -3], atol=1e-6)
    np.testing.assert_allclose(b.x.values[0, :, 1], [4, 4], atol=1e-6)
    q = _pred([[0, 3], [0, 5]], [[0, 0], [0, 0]])
    np.testing.assert_allclose(widened(q, 2.0, 1.0).ds.x.values[0, :, 1], [2, 6], atol=1e-6)
    np.testing.assert_allclose(widened(q, 1.0, 3.0).ds.x.values[0, :, 1], [3, 5], atol=1e-6)


def test_no_widening_is_the_identity_and_the_centroid_stays():
    rng = np.random.default_rng(0)
    x, y = rng.normal(size=(5, 4)).cumsum(1), rng.normal(size=(5, 4)).cumsum(1)
    x[:, 0], y[:, 0] = 1.0, 2.0  # every sample starts at the person's start
    p = _pred(x, y)
    same = widened(p, 1.0, 1.0).ds
    np.testing.assert_allclose(same.x.values, p.ds.x.values, atol=1e-5)
    np.testing.assert_allclose(same.y.values, p.ds.y.values, atol=1e-5)
    wide = widened(p, 1.7, 0.6).ds
    np.testing.assert_allclose(wide.x.values.mean(1), p.ds.x.values.mean(1), atol=1e-5)
    np.testing.assert_allclose(wide.y.values.mean(1), p.ds.y.values.mean(1), atol=1e-5)
