"""Map files: the reference 11-column CSV (parsing, bad cells, round trip) and NetCDF (point and posterior maps)."""

from __future__ import annotations

import dataclasses
import warnings

import jax.numpy as jnp
import numpy as np
import pytest

from bayes_cliff.errors import DataWarning, InputError
from bayes_cliff.maps import io
from bayes_cliff.maps.cliffmap import COV_FLOOR
from tests.conftest import FIXTURES, need

MAPS = FIXTURES / "maps"


def test_two_locations_table_parsed_by_hand():
    m = io.read_csv(MAPS / "two_locations.csv")
    assert m.n_locations == 2 and m.n_components == 2 and m.n_active_components() == 3
    assert not m.is_posterior
    np.testing.assert_allclose(np.asarray(m.centres), [[0, 0], [1, 0]])
    np.testing.assert_allclose(np.asarray(m.weights), [[0.6, 0.4], [1.0, 0.0]], atol=1e-7)
    np.testing.assert_array_equal(np.asarray(m.mask), [[True, True], [True, False]])
    np.testing.assert_allclose(np.asarray(m.means[0, 1]), [3.2, 1.0], rtol=1e-6)
    np.testing.assert_allclose(np.asarray(m.covs[0, 1]), [[0.05, 0.01], [0.01, 0.02]], rtol=1e-6)
    np.testing.assert_allclose(np.asarray(m.observation_ratio), [1.0, 0.5])
    assert m.resolution == 1.0 and m.radius == 1.0


def test_csv_round_trip_exact_to_printed_precision(tmp_path):
    m = io.read_csv(MAPS / "two_locations.csv")
    io.write(m, tmp_path / "m.csv")
    again = io.read_csv(tmp_path / "m.csv")
    for f in ("centres", "weights", "means", "covs", "mask", "observation_ratio", "motion_ratio"):
        np.testing.assert_array_equal(np.asarray(getattr(m, f)), np.asarray(getattr(again, f)), err_msg=f)
    assert not list(tmp_path.glob(".*part")), "temporary file left behind"


def _posterior(m, d=3):
    means = jnp.stack([m.means + 0.01 * (i - 1) for i in range(d)])
    return dataclasses.replace(m, weights=jnp.stack([m.weights] * d), means=means, covs=jnp.stack([m.covs] * d),
                               mask=jnp.stack([m.mask] * d), n_draws=d)


def test_netcdf_round_trip_point_and_posterior(tmp_path):
    m = io.read_csv(MAPS / "two_locations.csv")
    io.write(m, tmp_path / "m.nc")
    again = io.read(tmp_path / "m.nc")
    np.testing.assert_array_equal(np.asarray(again.covs), np.asarray(m.covs))
    assert again.n_draws is None and not again.is_posterior
    post = _posterior(m)
    assert post.n_draws == 3 and post.is_posterior
    ds = io.to_dataset(post)
    assert set(ds["theta"].dims) == {"chain", "draw", "cell", "component"}
    assert set(io.to_dataset(m)["theta"].dims) == {"cell", "component"}
    io.write(post, tmp_path / "p.nc")
    back = io.read(tmp_path / "p.nc")
    assert back.n_draws == 3 and back.weights.shape == (3, 2, 2)
    np.testing.assert_allclose(np.asarray(back.posterior_mean().means), np.asarray(m.means), atol=1e-5)
    np.testing.assert_array_equal(np.asarray(back.draw(1).means), np.asarray(post.means[1]))


def test_a_posterior_map_is_written_to_csv_as_its_mean(tmp_path):
    m = io.read_csv(MAPS / "two_locations.csv")
    io.write(_posterior(m), tmp_path / "p.csv")
    back = io.read_csv(tmp_path / "p.csv")
    assert not back.is_posterior
    np.testing.assert_allclose(np.asarray(back.means), np.asarray(m.means), atol=1e-6)


def test_non_psd_and_singular_covariances_repaired_and_counted():
    with pytest.warns(DataWarning, match="2 covariance"):
        m = io.read_csv(MAPS / "non_psd.csv")
    eig = np.linalg.eigvalsh(np.asarray(m.covs[0], np.float64))
    assert (eig >= COV_FLOOR * 0.99).all()


def test_zero_weight_location_gets_equal_weights():
    with pytest.warns(DataWarning, match="summing to 0"):
        m = io.read_csv(MAPS / "zero_weights.csv")
    np.testing.assert_allclose(np.asarray(m.weights), [[0.5, 0.5]])


@pytest.mark.parametrize(
    ("name", "row", "column"),
    [("short_row.csv", 2, None), ("text_cell.csv", 2, "theta (3)"), ("nan_cell.csv", 2, "rho (4)")],
)
def test_bad_map_files_name_file_row_column(name, row, column):
    with pytest.raises(InputError) as info:
        io.read_csv(MAPS / name)
    err = info.value
    assert err.row == row and err.column == column
    msg = str(err)
    assert name in msg and f"row {row}" in msg and "\n" not in msg


def test_empty_and_missing_map_files_and_unknown_suffix(tmp_path):
    with pytest.raises(InputError, match="empty"):
        io.read_csv(MAPS / "empty.csv")
    with pytest.raises(InputError, match="not found"):
        io.read(MAPS / "nope.nc")
    with pytest.raises(InputError, match=r"\.csv .* or \.nc"):
        io.write(io.read_csv(MAPS / "two_locations.csv"), tmp_path / "m.json")


def test_published_maps_load_with_counted_repairs(data_dir):
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        atc = io.read_csv(need(data_dir / "atc" / "atc-20121024-cliff.csv"))
        thor = io.read_csv(need(data_dir / "thor1" / "thor1_cliff.csv"))
    assert (atc.n_locations, atc.n_active_components()) == (1368, 2423)
    assert (thor.n_locations, thor.n_active_components()) == (309, 527)
    assert atc.resolution == 1.0 and thor.resolution == 0.5
    assert any("thor1_cliff.csv" in str(w.message) and "positive definite" in str(w.message) for w in caught)
    for m in (atc, thor):
        np.testing.assert_allclose(np.asarray(m.weights).sum(1), 1.0, rtol=1e-5)
        assert (np.linalg.eigvalsh(np.asarray(m.covs, np.float64)[np.asarray(m.mask)]) > 0).all()
