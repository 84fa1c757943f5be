"""CliffMap: reference CSV I/O, repairs, NetCDF round trip, posterior helpers."""

from __future__ import annotations

import dataclasses
import warnings

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from bayes_cliff.errors import DataWarning, InputError
from bayes_cliff.maps import cliffmap as cm
from tests.conftest import FIXTURES, need

MAPS = FIXTURES / "maps"


def test_two_locations_table_parsed_by_hand():
    m = cm.read_csv(MAPS / "two_locations.csv")
    assert m.n_locations == 2 and m.n_components == 2 and m.n_active_components() == 3
    np.testing.assert_allclose(np.asarray(m.centres), [[0, 0], [1, 0]])
    np.testing.assert_allclose(np.asarray(m.weights), [[0.6, 0.4], [1.0, 0.0]], atol=1e-7)
    np.testing.assert_array_equal(np.asarray(m.mask), [[True, True], [True, False]])
    np.testing.assert_allclose(np.asarray(m.means[0, 1]), [3.2, 1.0], rtol=1e-6)
    np.testing.assert_allclose(np.asarray(m.covs[0, 1]), [[0.05, 0.01], [0.01, 0.02]], rtol=1e-6)
    np.testing.assert_allclose(np.asarray(m.observation_ratio), [1.0, 0.5])
    assert m.resolution == 1.0 and m.radius == 1.0


def test_csv_round_trip_exact_to_printed_precision(tmp_path):
    m = cm.read_csv(MAPS / "two_locations.csv")
    cm.write(m, tmp_path / "m.csv")
    again = cm.read_csv(tmp_path / "m.csv")
    for f in ("centres", "weights", "means", "covs", "mask", "observation_ratio", "motion_ratio"):
        np.testing.assert_array_equal(np.asarray(getattr(m, f)), np.asarray(getattr(again, f)), err_msg=f)
    assert not list(tmp_path.glob(".*part")), "temporary file left behind"


def test_netcdf_round_trip_point_and_posterior(tmp_path):
    m = cm.read_csv(MAPS / "two_locations.csv")
    cm.write(m, tmp_path / "m.nc")
    again = cm.read(tmp_path / "m.nc")
    np.testing.assert_array_equal(np.asarray(again.covs), np.asarray(m.covs))
    assert again.n_draws is None
    post = dataclasses.replace(
        m,
        weights=jnp.stack([m.weights] * 3),
        means=jnp.stack([m.means, m.means + 0.01, m.means - 0.01]),
        covs=jnp.stack([m.covs] * 3),
        mask=jnp.stack([m.mask] * 3),
    )
    assert post.n_draws == 3
    ds = cm.to_dataset(post)
    assert set(ds["theta"].dims) == {"chain", "draw", "cell", "component"}
    cm.write(post, tmp_path / "p.nc")
    back = cm.read(tmp_path / "p.nc")
    assert back.n_draws == 3
    np.testing.assert_allclose(np.asarray(back.posterior_mean().means), np.asarray(m.means), atol=1e-5)
    np.testing.assert_array_equal(np.asarray(back.draw(1).means), np.asarray(post.means[1]))


def test_posterior_map_to_arviz_datatree():
    import arviz as az

    m = cm.read_csv(MAPS / "two_locations.csv")
    rng = np.random.default_rng(0)
    means = jnp.stack([m.means.at[..., 1].add(0.01 * rng.normal()) for _ in range(6)])
    post = dataclasses.replace(m, weights=jnp.stack([m.weights] * 6), means=means,
                               covs=jnp.stack([m.covs] * 6), mask=jnp.stack([m.mask] * 6))
    dt = post.to_datatree()
    assert {"chain", "draw", "cell", "component"} <= set(dt["posterior"].dims)
    assert dt["posterior"].sizes["draw"] * dt["posterior"].sizes["chain"] == 6
    assert len(az.summary(dt, kind="stats")) > 0
    with pytest.raises(ValueError):
        m.to_datatree()


def test_posterior_mean_is_circular_across_the_seam():
    m = cm.read_csv(MAPS / "two_locations.csv")
    means = jnp.stack([m.means.at[0, 0, 0].set(0.1), m.means.at[0, 0, 0].set(2 * np.pi - 0.1)])
    post = dataclasses.replace(m, weights=jnp.stack([m.weights] * 2), means=means,
                               covs=jnp.stack([m.covs] * 2), mask=jnp.stack([m.mask] * 2))
    theta = float(post.posterior_mean().means[0, 0, 0])
    assert min(theta, 2 * np.pi - theta) < 1e-5  # the mean of 0.1 and -0.1 is 0, not π


def test_non_psd_and_singular_covariances_repaired_and_counted():
    with pytest.warns(DataWarning, match="2 covariance"):
        m = cm.read_csv(MAPS / "non_psd.csv")
    eig = np.linalg.eigvalsh(np.asarray(m.covs[0], np.float64))
    assert (eig >= cm.COV_FLOOR * 0.99).all()


def test_zero_weight_location_gets_equal_weights():
    with pytest.warns(DataWarning, match="summing to 0"):
        m = cm.read_csv(MAPS / "zero_weights.csv")
    np.testing.assert_allclose(np.asarray(m.weights), [[0.5, 0.5]])


@pytest.mark.parametrize(
    ("name", "row", "column"),
    [("short_row.csv", 2, None), ("text_cell.csv", 2, "theta (3)"), ("nan_cell.csv", 2, "rho (4)")],
)
def test_bad_map_files_name_file_row_column(name, row, column):
    with pytest.raises(InputError) as info:
        cm.read_csv(MAPS / name)
    err = info.value
    assert err.row == row and err.column == column
    msg = str(err)
    assert name in msg and f"row {row}" in msg and "\n" not in msg


def test_empty_and_missing_map_files():
    with pytest.raises(InputError, match="empty"):
        cm.read_csv(MAPS / "empty.csv")
    with pytest.raises(InputError, match="not found"):
        cm.read(MAPS / "nope.nc")


def test_pytree_passes_through_jit():
    m = cm.read_csv(MAPS / "two_locations.csv")
    total = jax.jit(lambda c: c.weights.sum())(m)
    np.testing.assert_allclose(float(total), 2.0, rtol=1e-6)
    leaves = jax.tree_util.tree_leaves(m)
    assert len(leaves) == 8  # resolution and radius are static


def test_empty_map():
    e = cm.CliffMap.empty(0.5)
    assert e.n_locations == 0 and e.to_table().empty


def test_published_maps_load_with_counted_repairs(data_dir):
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        atc = cm.read_csv(need(data_dir / "atc" / "atc-20121024-cliff.csv"))
        thor = cm.read_csv(need(data_dir / "thor1" / "thor1_cliff.csv"))
    assert (atc.n_locations, atc.n_active_components()) == (1368, 2423)
    assert (thor.n_locations, thor.n_active_components()) == (309, 527)
    assert atc.resolution == 1.0 and thor.resolution == 0.5
    assert any("thor1_cliff.csv" in str(w.message) and "positive definite" in str(w.message) for w in caught)
    for m in (atc, thor):
        np.testing.assert_allclose(np.asarray(m.weights).sum(1), 1.0, rtol=1e-5)
        assert (np.linalg.eigvalsh(np.asarray(m.covs, np.float64)[np.asarray(m.mask)]) > 0).all()
