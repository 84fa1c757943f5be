"""SBC of the Laplace posterior on a small case: ranks of the true heading (across the 0/2π seam) and speed."""

from __future__ import annotations

import pytest

from analysis import sbc


@pytest.mark.slow
def test_ranks_of_true_parameters_are_uniform():
    table = sbc.run(replicates=80, draws=39, seed=3, bins=5, scenarios=("seam",))
    assert set(table["parameter"]) == {"mu_theta", "mu_rho"}
    assert (table["n"] >= 75).all()
    assert (table["chi2_p"] > 1e-3).all() and (table["ks_p"] > 1e-3).all()
