"""Components chosen by the data (maps.select): BIC over EM's nested mixtures, then a refit."""

from __future__ import annotations

import jax
import numpy as np
import pytest

from bayes_cliff.maps.cells import RaggedCells
from bayes_cliff.maps.priors import Priors
from bayes_cliff.maps.select import choose_components, fit_selected, subsample_cells

TWO_PI = 2 * np.pi


def _cells(groups):
    """RaggedCells, one per entry of ``groups`` (arrays (n, 2) of θ [rad], ρ [m/s])."""
    counts = np.array([len(g) for g in groups])
    return RaggedCells(centres=np.stack([np.arange(len(groups), dtype=float), np.zeros(len(groups))], -1),
                       values=np.concatenate(groups).astype(np.float32), offsets=np.r_[0, np.cumsum(counts)],
                       counts=counts, observation_ratio=counts / counts.max(), motion_ratio=np.ones(len(groups)),
                       resolution=1.0, radius=1.0)


def _flow(rng, n, theta, rho, s_t=0.2, s_r=0.1):
    return np.stack([np.mod(rng.normal(theta, s_t, n), TWO_PI), rng.normal(rho, s_r, n)], -1)


@pytest.fixture(scope="module")
def selected():
    rng = np.random.default_rng(0)
    groups = [
        _flow(rng, 600, 0.05, 1.2),  # one flow across the 0/2π seam
        np.concatenate([_flow(rng, 300, 1.0, 1.2), _flow(rng, 300, 4.2, 0.9)]),  # two opposite flows
        np.concatenate([_flow(rng, 200, 0.5, 1.0), _flow(rng, 200, 2.5, 1.3), _flow(rng, 200, 4.5, 0.8)]),
        _flow(rng, 10, 2.0, 1.0, 0.5, 0.3),  # sparse
        np.tile([[1.0, 1.1]], (20, 1)),  # identical observations: every K equally good
        np.stack([np.full(40, 3.0), rng.uniform(0.5, 2.0, 40)], -1),  # one heading, speeds spread
    ]
    cells = _cells(groups)
    return fit_selected(cells, Priors(n_components=4), jax.random.key(0), progress=False, return_info=True)


def test_bic_picks_the_true_number_of_flows(selected):
    cmap, info = selected
    k = np.asarray(cmap.mask).sum(1)
    assert k[0] == 1 and k[1] == 2 and k[2] == 3
    assert k[3] <= 2 and k[3] < k[2]  # a sparse cell ends with fewer components than the dense ones
    assert list(info["k"]) == list(k)


def test_degenerate_cells_get_one_component_and_no_nan(selected):
    cmap, _ = selected
    k = np.asarray(cmap.mask).sum(1)
    assert k[4] == 1 and k[5] == 1
    for a in (cmap.weights, cmap.means, cmap.covs):
        assert np.isfinite(np.asarray(a)).all()


def test_choose_components_by_hand():
    # 100 observations: BIC_j = -2 ll_j + (6j - 1) log 100; a second component must gain > 3 log 100 = 13.8 nats
    ll = np.array([[-100.0, -90.0, -89.0], [-100.0, -80.0, -np.inf], [np.nan, np.nan, np.nan]])
    assert list(choose_components(ll, [100, 100, 100])) == [1, 2, 1]


def test_subsample_cells_caps_each_cell_without_replacement():
    rng = np.random.default_rng(1)
    groups = [np.stack([np.arange(n) * 1e-3, np.full(n, 1.0 + i)], -1) for i, n in enumerate((5, 30, 12))]
    cells = _cells(groups)
    sub = subsample_cells(cells, 10, rng)
    assert list(sub.counts) == [5, 10, 10] and list(sub.offsets) == [0, 5, 15, 25]
    for i in range(3):
        got, full = sub.cell(i), cells.cell(i)
        assert np.all(got[:, 1] == 1.0 + i)  # each cell keeps its own observations
        assert len(np.unique(got[:, 0])) == len(got)  # without replacement
        assert np.isin(got[:, 0], full[:, 0]).all()
    assert subsample_cells(cells, 0, rng) is cells and subsample_cells(cells, 30, rng) is cells


def test_first_pass_options_keep_the_choice():
    # the cheap first pass (W = 1, a cap per cell) must choose the same K on well-separated flows as W = 2
    rng = np.random.default_rng(0)
    groups = [_flow(rng, 600, 0.05, 1.2),
              np.concatenate([_flow(rng, 300, 1.0, 1.2), _flow(rng, 300, 4.2, 0.9)])]
    cells = _cells(groups)
    ks = [fit_selected(cells, Priors(n_components=4), jax.random.key(0), progress=False, return_info=True,
                       **kw)[1]["k"] for kw in ({"first_windings": 2}, {"first_windings": 1, "first_cap": 256})]
    assert list(ks[0]) == list(ks[1]) == [1, 2]
