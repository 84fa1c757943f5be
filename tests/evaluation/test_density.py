"""density: the energy score by hand (unbiased pairwise term), the KDE NLL of a one-sample forecast."""

from __future__ import annotations

import math

import numpy as np
import pytest

from bayes_cliff.evaluation.density import energy_score, kde_nll


def test_energy_score_of_two_points_by_hand():
    # samples at (0, 0) and (2, 0), truth at (0, 1): E|X - y| = (1 + sqrt(5)) / 2; E|X - X'| over the 2 ordered
    # pairs of distinct samples = 2 (the V-statistic would give 2 * 2 / 4 = 1)
    pts = np.array([[[0.0, 0.0], [2.0, 0.0]]])
    es = energy_score(pts, np.ones((1, 2), bool), np.array([[0.0, 1.0]]))
    assert es[0] == pytest.approx((1 + math.sqrt(5)) / 2 - 0.5 * 2.0)


def test_energy_score_masks_and_single_sample():
    pts = np.array([[[0.0, 0.0], [2.0, 0.0], [50.0, 50.0]]])
    q = np.array([[True, True, False]])  # the third sample does not count
    assert energy_score(pts, q, np.array([[0.0, 1.0]]))[0] == pytest.approx((1 + math.sqrt(5)) / 2 - 1.0)
    one = energy_score(pts, np.array([[False, True, False]]), np.array([[0.0, 1.0]]))
    assert one[0] == pytest.approx(math.sqrt(5))  # a point forecast: its error
    assert np.isnan(energy_score(pts, np.zeros((1, 3), bool), np.array([[0.0, 1.0]]))[0])


def test_nll_needs_two_samples():
    pts = np.array([[[0.0, 0.0], [1.0, 0.0]]])
    assert np.isnan(kde_nll(pts, np.array([[True, False]]), np.array([[0.0, 0.0]]))[0])
    assert np.isfinite(kde_nll(pts, np.array([[True, True]]), np.array([[0.0, 0.0]]))[0])
